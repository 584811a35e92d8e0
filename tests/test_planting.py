"""ground.planting: stance feet brought onto the ground by the legs alone."""

from __future__ import annotations

import numpy as np
import pytest

from usd_retarget.ground.planting import _Legs, best_offset, leg_corrections, plant


def test_best_offset_meets_the_deepest_and_the_highest_halfway():
    low, stance = np.array([-0.022, 0.023, 0.005, 0.0, 0.06]), np.array([True, True, True, True, False])
    assert best_offset(low, stance, 0.011) == pytest.approx(0.005)
    assert best_offset(np.array([-0.003, 0.004]), np.ones(2, bool), 0.011) == pytest.approx(0.003)


def test_leg_corrections_raise_sunk_legs_and_lower_the_lowest_floating_one():
    c = leg_corrections(np.array([[-0.01, 0.3], [0.02, 0.3], [0.02, -0.005]]), 0.0, np.array([True, True, False]), 0.004)
    np.testing.assert_allclose(c, [[0.01, 0.0], [-0.016, 0.0], [0.0, 0.005]])


def test_only_a_standing_leg_is_lowered_when_the_stance_is_given():
    """leg_corrections(standing=...): the lowest standing leg is lowered, never a swinging one, and
    a frame with no standing leg is lowered nowhere; sunk legs are raised either way."""
    lows = np.array([[0.02, 0.03], [0.02, 0.03], [-0.01, 0.02]])
    standing = np.array([[False, True], [False, False], [False, False]])
    c = leg_corrections(lows, 0.0, np.ones(3, bool), 0.004, standing)
    np.testing.assert_allclose(c, [[0.0, -0.026], [0.0, 0.0], [0.01, 0.0]])


def _columns(frames_low, height=1.0, rings=41, width=0.1, leg_share=0.7):
    """Two closed square columns (a stack of rings, capped), the right one's foot 0.3 m higher,
    translated per frame so that the left foot is at frames_low[t]: (points (F, V, 3),
    triangles (T, 3), the legs' vertex sets (each column's rings below leg_share of its height))."""
    square = np.array([[0.0, 0.0], [width, 0.0], [width, width], [0.0, width]])
    points, tris, legs, start = [], [], [], 0
    for k, x0 in enumerate((0.0, 0.5)):
        y = np.linspace(0.3 * k, height, rings)
        ring = np.stack([np.repeat(x0 + square[None, :, 0], rings, 0), np.repeat(y[:, None], 4, 1),
                         np.repeat(square[None, :, 1], rings, 0)], axis=-1).reshape(-1, 3)
        idx = start + np.arange(rings * 4).reshape(rings, 4)
        a, b = idx[:-1], np.roll(idx[:-1], -1, axis=1)
        c, d = idx[1:], np.roll(idx[1:], -1, axis=1)
        tris += [np.stack([a, c, b], -1).reshape(-1, 3), np.stack([b, c, d], -1).reshape(-1, 3),
                 idx[0][[0, 1, 2]][None], idx[0][[0, 2, 3]][None], idx[-1][[0, 2, 1]][None], idx[-1][[0, 3, 2]][None]]
        points.append(ring)
        legs.append(idx[y < 0.3 * k + leg_share * (height - 0.3 * k)].ravel())
        start += rings * 4
    low = np.asarray(frames_low, dtype=np.float64)
    out = np.repeat(np.concatenate(points)[None], low.size, axis=0)
    out[:, :, 1] += low[:, None]
    return out, np.concatenate(tris), legs


def test_plant_puts_every_stance_frame_on_the_ground_with_the_com_held():
    """The left foot sinks 30 mm in one frame and floats 25 mm in another. After the plant every
    frame's lowest vertex is on the ground within the cap, only the two frames that need more
    than the constant offset have corrections, and every frame's COM (the divergence theorem's)
    is the input's plus that offset: the planting changes no momentum. The hold did work: the
    body above the legs moved back by a different amount in each corrected frame. The input is
    not modified."""
    from usd_retarget.geometry.com import body_moments

    low = np.array([-0.003, -0.03, 0.025, -0.002])
    points, tri, legs = _columns(low)
    before = points.copy()
    floor, cap, up = 0.0, 0.004, 1
    volume, com = body_moments(points, tri)
    assert volume == pytest.approx(0.01 * (1.0 + 0.7), rel=1e-9)        # closed and consistently wound
    out, info = plant(points, tri, tri, legs, up, floor, np.ones(low.size, bool), cap)
    shift = body_moments(out, tri)[1] - com
    np.testing.assert_allclose(shift, np.broadcast_to(info.offset * np.eye(3)[up], shift.shape), atol=1e-12)
    lowest = out[:, :, up].min(axis=1) - floor
    assert (lowest >= -1e-4).all() and (lowest <= cap + 1e-4).all(), lowest
    assert info.frames_solved == 2 and np.flatnonzero(np.abs(info.corrections).max(axis=1) > 0).tolist() == [1, 2]
    top = np.setdiff1d(np.arange(points.shape[1]), np.concatenate(legs))
    body_moved = (out - points)[:, top, up].mean(axis=1) - info.offset
    assert abs(body_moved[1] - body_moved[2]) > 1e-3
    assert info.max_strain < 0.06 and not info.limited
    np.testing.assert_array_equal(points, before)


def test_a_legs_ramp_strains_no_edge_by_more_than_its_correction_over_its_length():
    """_Legs.ramp: 0 where the leg meets the body, 1 on its foot, and along any edge it changes by
    at most the edge's length over the leg's top-to-foot path, the first-order strain bound
    plant's budget rests on; on a straight column the vertical edges meet it exactly."""
    points, tri, legs = _columns(np.zeros(1))
    system = _Legs.of(points[0], tri, legs, 1)
    length = system.lengths(points)[0]
    r = system.ramp(length)
    assert np.allclose(r[system.foot >= 0], 1.0) and np.allclose(r[system.fixed & (system.foot < 0)], 0.0)
    y = points[0, system.idx, 1]
    leg = (system.idx >= len(points[0]) // 2).astype(int)               # the second column's vertices
    top, foot = system.fixed & (system.foot < 0), system.foot >= 0
    path = np.array([y[top & (leg == k)].min() - y[foot & (leg == k)].max() for k in (0, 1)])   # straight up
    strain = np.abs(r[system.b] - r[system.a]) / length
    assert (strain <= 1.0 / path[leg[system.a]] + 1e-9).all()
    assert strain.max() == pytest.approx(1.0 / path.min(), rel=1e-9)


def test_plant_lifts_a_leg_only_as_far_as_the_edge_budget_allows():
    """With half the strain the 25 mm float needs as the budget, no leg ends under the ground
    (the offset rises as far as the budget leaves one sunk), the floating frame's leg stops short
    of the cap, both frames are reported as held back, and the COM is still held."""
    from usd_retarget.geometry.com import body_moments

    low = np.array([0.0, 0.025])
    points, tri, legs = _columns(low)
    free = plant(points, tri, tri, legs, 1, 0.0, np.ones(2, bool), 0.004)[1]
    budget = 0.5 * free.max_strain
    out, info = plant(points, tri, tri, legs, 1, 0.0, np.ones(2, bool), 0.004, budget=budget)
    assert not free.limited and info.limited == (0, 1)
    assert info.max_strain == pytest.approx(budget)
    lowest = out[:, :, 1].min(axis=1)
    assert (lowest >= -1e-9).all() and lowest[1] > 0.004 + 1e-3         # none sunk; the float short of the cap
    np.testing.assert_allclose(body_moments(out, tri)[1] - body_moments(points, tri)[1],
                               np.broadcast_to(info.offset * np.eye(3)[1], (2, 3)), atol=1e-12)


def test_run_plants_the_stance_feet_with_the_body_momentum_kept(tmp_path, capsys):
    """--plant on the sample walk transferred to the camel (the known-contact shot), from the
    CLI: against the same run without it, measured outside on the written mesh, every stance
    frame's lowest vertex ends within the cap (it floated more before), none goes under the
    ground, and the body's momentum error is the same (the COM is held); the report and the
    summary say what was planted, and the optimiser and the mesh still agree."""
    import json

    from conftest import SAMPLES
    from usd_retarget import pipeline
    from usd_retarget.errors import OptionError

    source = str(SAMPLES / "quadruped_walk.usdc")
    target = tmp_path / "target.usdc"
    from usd_retarget.cli import main as cli

    cli(["transfer", source, "--source-rest", str(SAMPLES / "quadruped_rest.usdc"), "--target-rest",
         str(SAMPLES / "camel_rest.usdc"), "--markers", str(SAMPLES / "quadruped_camel_markers.json"), "--quiet",
         "-o", str(target)])
    cap = 0.004
    runs = [pipeline.retarget(source, str(target), str(tmp_path / "stance.usdc"),
                              pipeline.RetargetOptions(model="articulated", contacts="stance"), progress=False).report]
    capsys.readouterr()
    assert cli(["run", source, str(target), "-o", str(tmp_path / "planted.usdc"), "--model", "articulated",
                "--contacts", "stance", "--plant", str(cap), "--report", str(tmp_path / "planted.json")]) == 0
    assert "planted by the legs: offset" in capsys.readouterr().err           # the summary goes to stderr
    runs.append(json.loads((tmp_path / "planted.json").read_text()))
    before, after = (r["ground"]["outside"]["after"] for r in runs)
    assert before["stance_float_p95_mm"] > 2 * cap * 1e3                 # there was something to plant
    assert after["stance_float_p95_mm"] <= cap * 1e3 + 0.1
    assert after["penetration_p95_mm"] <= 0.05
    p = [r["momentum"]["after"]["total_rms"] for r in runs]
    assert p[1] == pytest.approx(p[0], rel=0.02), p
    planting = runs[1]["contacts"]["planting"]
    assert planting["cap_m"] == cap and len(planting["legs"]) == 4 and planting["frames_solved"] > 0
    assert max(leg["max_correction_m"] for leg in planting["legs"].values()) > 1e-3
    assert runs[1]["momentum"]["agreement"]["agree"] and runs[1]["objective"]["success"]
    assert runs[1]["deformation"]["max_edge_change"] <= runs[0]["deformation"]["max_edge_change"] + 0.05
    with pytest.raises(OptionError, match="--plant needs --contacts stance"):
        pipeline.RetargetOptions(model="articulated", contacts="penetration", plant=cap)


def test_the_budget_counts_from_the_reference_mesh():
    """Against a reference whose left column is 2 % shorter (an edge change the skinning already
    made), a 3 % budget leaves its leg 1 % to take: it is planted less far than against itself,
    and no edge of the result is more than the budget (to first order) from the reference's."""
    from usd_retarget.geometry.mesh import unique_edges

    low = np.array([0.0, 0.025])
    points, tri, legs = _columns(low)
    reference = points.copy()
    left = np.arange(points.shape[1] // 2)                              # the first column, leg and body
    base = points[:, left, 1].min(axis=1, keepdims=True)
    reference[:, left, 1] = base + (points[:, left, 1] - base) / 1.02
    own = plant(points, tri, tri, legs, 1, 0.0, np.ones(2, bool), 0.004, budget=0.03)[1]
    out, info = plant(points, tri, tri, legs, 1, 0.0, np.ones(2, bool), 0.004, budget=0.03, reference=reference)
    assert np.abs(info.corrections[:, 0]).max() < 0.6 * np.abs(own.corrections[:, 0]).max()
    edges, _ = unique_edges(tri)

    def lengths(p):
        return np.linalg.norm(p[:, edges[:, 1]] - p[:, edges[:, 0]], axis=-1)

    assert np.abs(lengths(out) / lengths(reference) - 1).max() <= 0.03 + 1e-3
    assert np.abs(lengths(plant(points, tri, tri, legs, 1, 0.0, np.ones(2, bool), 0.004, budget=0.03)[0])
                  / lengths(reference) - 1).max() > 0.03 + 1e-3          # counted from itself, it would not hold

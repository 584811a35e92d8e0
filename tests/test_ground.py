"""The ground (issue 11): contacts, flight, support polygons and planting, on cases with known
answers (a dropped box, a biped on a treadmill of known belt speed) and on the shared gallop."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import scipy.sparse as sp
from conftest import SAMPLES, box
from numpy.testing import assert_allclose
from pxr import Usd, UsdGeom

from usd_retarget.ground import analysis as G
from usd_retarget.models import ground_terms
from usd_retarget.cli import main as cli_main
from usd_retarget.geometry.mesh import Topology
from usd_retarget.usd.reading import read_animation
from usd_retarget.usd.writing import validate

FPS = 24.0
GRAVITY = 9.80665


def _cube(center, size):
    pts, counts, idx = box(center, size)
    return pts, Topology.from_faces(counts, idx, len(pts)).triangles


def dropped_box(frames=36, height=1.0, size=0.5):
    """A box falling from rest (its bottom `height` above y = 0) under gravity, then lying on the
    ground. Returns points (F, 8, 3), seconds, and the index of the first frame on the ground."""
    seconds = np.arange(frames) / FPS
    bottom = np.maximum(height - 0.5 * GRAVITY * seconds ** 2, 0.0)
    pts, _ = _cube((0.0, size / 2, 0.0), (size, size, size))
    anim = pts[None] + np.stack([np.zeros(frames), bottom, np.zeros(frames)], axis=1)[:, None, :]
    return anim, seconds, int(np.flatnonzero(bottom == 0)[0])


def biped(frames=48, belt=1.2, stance=0.6, lift=0.2):
    """Two box feet under a box body on a treadmill moving at `belt` m/s toward −X: each foot
    slides back with the belt for `stance` of the 1 s cycle, then swings forward through the air
    (the feet half a cycle apart, so both are down at the hand-overs). The body stays put.

    Returns points (F, 24, 3), seconds, vertex labels (body 0, left 1, right 2), and each foot's
    stance mask (F, 2)."""
    seconds = np.arange(frames) / FPS
    stride = belt * stance                        # how far a stance foot travels back
    body, _ = _cube((0.0, 0.8, 0.0), (0.3, 0.5, 0.3))
    points, labels, down = [np.broadcast_to(body, (frames, 8, 3))], [np.zeros(8, int)], []
    for side, (z, phase) in enumerate(((0.12, 0.0), (-0.12, 0.5))):
        foot, _ = _cube((0.0, 0.03, z), (0.2, 0.06, 0.1))
        u = (seconds / 1.0 + phase) % 1.0                         # cycle phase
        on = u < stance
        x = np.where(on, stride / 2 - belt * u,
                     -stride / 2 + stride * (u - stance) / (1 - stance))
        y = np.where(on, 0.0, lift * np.sin(np.pi * (u - stance) / (1 - stance)))
        points.append(foot[None] + np.stack([x, y, np.zeros(frames)], axis=1)[:, None, :])
        labels.append(np.full(8, side + 1))
        down.append(on)
    return np.concatenate(points, axis=1), seconds, np.concatenate(labels), np.stack(down, axis=1)


def test_dropped_box_falls_ballistically_then_rests_on_the_ground():
    points, seconds, landing = dropped_box()
    g = G.analyse_ground(points, seconds, 1, np.zeros(8, int), 1)
    assert abs(g.height) <= 1e-9                                   # it ends lying on y = 0
    assert_allclose(g.belt, 0.0, atol=1e-9)
    # in flight until it is within the contact band (3 % of its 0.5 m height) of the ground
    bottom = points[:, :, 1].min(axis=1)
    assert np.array_equal(g.flight, bottom > G.HEIGHT_TOLERANCE * g.body_height)
    assert g.flight[:landing - 1].all() and not g.flight[landing:].any()
    assert g.contact[landing:, 0].all()
    # its four bottom corners are the contact points once it lies still
    assert (g.points[landing + 1:].sum(axis=1) == 4).all()
    assert len(g.support[landing + 1]) == 4 and np.allclose(g.support[landing + 1][:, 1], 0.0)
    # free fall: the COM accelerates at g, away from the impact the spline has not seen yet
    com = points.mean(axis=1)
    r = G.ballistic_residual(com, seconds, g, periodic=False, meters_per_unit=1.0)
    assert r["frames"] == int(g.flight.sum())
    assert max(r["per_frame"][: landing - 4]) <= 0.02
    # a box held still in the air is not in free fall
    held = np.broadcast_to(points[:1], points.shape)
    still = dataclasses.replace(g, flight=np.ones(len(seconds), bool))
    assert G.ballistic_residual(held.mean(axis=1), seconds, still, periodic=False,
                                meters_per_unit=1.0)["mean"] == pytest.approx(1.0)


def test_ballistic_residual_of_a_travelling_loop_is_its_co_moving_loops():
    """A cycle that closes only in its co-moving frame (a travelling gallop): measured with
    drifting=True it reads as the same cycle in place (its first and last frames neighbours, as
    the COM model's flight bound has them), not as a clip with two ends."""
    f = 48                                                   # one 24-frame cycle played twice, as the gallop
    seconds = np.arange(f) / 24.0
    phase = 2 * np.pi * np.arange(f) / 24
    in_place = np.stack([0.05 * np.sin(phase), 0.1 * np.sin(2 * phase), 0.02 * np.cos(phase)], axis=1)
    travelling = in_place + np.outer(seconds, [3.0, 0.0, 0.0])
    flight = np.zeros(f, bool)
    flight[[0, 1, 11, 12, 35, f - 1]] = True
    g = G.Ground(1, (0, 2), 0.0, np.zeros(3), np.zeros((f, 1), bool), sp.csr_matrix((f, 1), dtype=bool), flight,
                 tuple(np.zeros((0, 3)) for _ in range(f)), 1.0, {"height": 0.05, "speed": 0.5, "min_points": 3})
    loop = G.ballistic_residual(in_place, seconds, g, periodic=True, meters_per_unit=1.0)
    moving = G.ballistic_residual(travelling, seconds, g, periodic=True, meters_per_unit=1.0, drifting=True)
    assert_allclose(moving["per_frame"], loop["per_frame"], rtol=1e-6)
    ends = G.ballistic_residual(travelling, seconds, g, periodic=False, meters_per_unit=1.0)
    assert abs(ends["per_frame"][0] - loop["per_frame"][0]) > 0.05          # the clip's ends read otherwise


def test_biped_on_a_treadmill_known_belt_contacts_and_planting():
    belt = 1.2
    points, seconds, labels, down = biped(belt=belt)
    g = G.analyse_ground(points, seconds, 1, labels, 3, loops=True)
    assert abs(g.height) <= 1e-9
    assert_allclose(g.belt, [-belt, 0.0, 0.0], atol=1e-6)          # the belt speed, estimated
    # each foot is in contact exactly in its stance frames (the body never is); a walk has no flight
    assert not g.contact[:, 0].any()
    assert np.array_equal(g.contact[:, 1:], down)
    assert not g.flight.any()
    # in place, the stance feet slide at the belt speed; planted, they stand still
    before = G.figures(points, g, 1.0)
    assert before["skate_p95"] == pytest.approx(belt / FPS, rel=1e-6)
    plan = G.plant(points, seconds, g)
    after = G.figures(points + plan.offsets[:, None, :], g, 1.0)
    assert after["skate_max"] <= 1e-9 and after["penetration"] <= 1e-9
    assert_allclose(plan.velocity, [belt, 0.0, 0.0], rtol=1e-2)     # it walks forward at the belt speed
    # support: one foot's sole (4 corners) or, at a hand-over, the hull of both (8 corners, a box)
    sizes = {len(s) for s in g.support}
    assert sizes <= {4, 6, 8} and 4 in sizes


def test_plant_keeps_a_travelling_walk_as_it_is():
    """A clip that already travels on planted feet has belt 0 and needs no planting."""
    belt = 1.2
    points, seconds, labels, _ = biped(belt=belt, frames=48)
    travel = (belt * seconds)[:, None] * np.array([1.0, 0.0, 0.0])
    walking = points + travel[:, None, :]
    g = G.analyse_ground(walking, seconds, 1, labels, 3, loops=True, drift=[belt, 0.0, 0.0])
    assert_allclose(g.belt, 0.0, atol=1e-6)
    assert G.figures(walking, g, 1.0)["skate_max"] <= 1e-9
    plan = G.plant(walking, seconds, g)
    assert np.abs(plan.offsets).max() <= 1e-9


def test_point_in_polygon_and_support_inside():
    square = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    assert G.point_in_polygon([0.5, 0.5], square) and G.point_in_polygon([0.5, 0.5], square[::-1])
    assert not G.point_in_polygon([1.5, 0.5], square)
    poly = G.support_polygon(np.array([[0, 5, 0], [1, 7, 0], [1, 3, 1], [0, 9, 1], [0.5, 2, 0.5]], float), 1, 0.0)
    assert len(poly) == 4 and np.allclose(poly[:, 1], 0.0)           # the inner point is not a corner
    line = G.support_polygon(np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0]], float), 1, 0.0)
    assert len(line) == 2 and sorted(line[:, 0]) == [0.0, 2.0]


# ------------------------------------------------------------------ the shared gallop

def test_ground_plant_on_the_shared_gallop(tmp_path, shared_stages):
    """`ground --plant` on the treadmill gallop: it travels at the belt speed with planted hooves."""
    out, report = tmp_path / "planted.usda", tmp_path / "ground.json"
    assert cli_main(["ground", str(shared_stages / "horse_gallop.usdc"), "-o", str(out), "--plant",
                     "--segments", "14", "--report", str(report), "--quiet"]) == 0
    g = json.loads(report.read_text())["ground"]
    assert 3.0 <= g["belt_speed"] <= 3.9                             # the treadmill's, estimated
    assert g["before"]["skate_p95"] >= 0.12                          # in place: about 14 cm per frame
    assert g["after"]["skate_p95"] <= 0.01                           # planted: within 1 cm per frame
    assert g["travel_speed"] == pytest.approx(g["belt_speed"], rel=0.05)
    assert g["travel_velocity"][2] > 0                               # forward, toward the head (+Z)
    assert g["after"]["penetration"] <= 1e-6 and g["after"]["stance_float"] <= 1e-6
    assert 0 < g["flight_frames"] < g["contact_frames"] / 2          # a suspension phase, but short
    # the footfall sequence: four hooves, each down twice per 24-frame cycle, not all at once
    assert len(g["timeline"]) == 4
    lanes = np.array([[c == "#" for c in lane] for lane in g["timeline"].values()])
    assert (np.diff(lanes.astype(int), axis=1) == 1).sum(axis=1).min() >= 3
    assert not lanes.all(axis=0).any()
    # the layer: travelling points, contact on the subsets, flight on the body, guides to look at
    anim = read_animation(out)
    assert anim.points[:, :, 2].mean(axis=1)[-1] - anim.points[:, :, 2].mean(axis=1)[0] > 5.0
    stage = Usd.Stage.Open(str(out))
    assert validate(stage) == []
    mesh = stage.GetPrimAtPath("/Horse/Mesh")
    assert mesh.GetAttribute("retarget:groundHeight").Get() == pytest.approx(g["height"])
    flight = [bool(mesh.GetAttribute("retarget:flight").Get(t)) for t in anim.time_codes]
    assert sum(flight) == g["flight_frames"]
    subsets = UsdGeom.Subset.GetGeomSubsets(UsdGeom.Mesh(mesh), "face", "retargetSegments")
    lanes_written = {s.GetPrim().GetName(): "".join("#" if s.GetPrim().GetAttribute("retarget:contact").Get(t)
                                                    else "." for t in anim.time_codes) for s in subsets}
    assert {k: v for k, v in lanes_written.items() if "#" in v} == g["timeline"]
    scope = stage.GetPrimAtPath("/Horse/Mesh_ground")
    assert UsdGeom.Imageable(scope).GetPurposeAttr().Get() == UsdGeom.Tokens.guide
    dots = UsdGeom.Points(stage.GetPrimAtPath("/Horse/Mesh_ground/contactPoints"))
    counts = [len(dots.GetPointsAttr().Get(t)) for t in anim.time_codes]
    assert sum(counts) == g["contact_points"]
    heights = np.concatenate([np.asarray(dots.GetPointsAttr().Get(t))[:, 1] for t in anim.time_codes if
                              len(dots.GetPointsAttr().Get(t))])
    assert heights.min() >= g["height"] - 1e-4                      # planted contacts are not under it
    curves = UsdGeom.BasisCurves(stage.GetPrimAtPath("/Horse/Mesh_ground/supportPolygon"))
    assert curves.GetTypeAttr().Get() == "linear" and curves.GetWrapAttr().Get() == "periodic"


def test_ground_command_on_the_sample_and_its_errors(tmp_path, capsys):
    """Without --plant the layer keeps the motion; bad input is one line and exit 2."""
    out = tmp_path / "ground.usda"
    assert cli_main(["ground", str(SAMPLES / "quadruped_gallop.usdc"), "-o", str(out), "--quiet"]) == 0
    assert_allclose(read_animation(out).points, read_animation(SAMPLES / "quadruped_gallop.usdc").points)
    stage = Usd.Stage.Open(str(out))
    assert stage.GetPrimAtPath("/Quadruped/Mesh").GetAttribute("retarget:flight").GetNumTimeSamples() == 48
    assert cli_main(["ground", str(SAMPLES / "quadruped_gallop.usdc"), "-o", str(out), "--quiet"]) == 2
    assert "exists already" in capsys.readouterr().err
    assert cli_main(["ground", str(SAMPLES / "quadruped_rest.usdc"), "-o", str(tmp_path / "x.usda")]) == 2
    err = capsys.readouterr().err
    assert "quadruped_rest.usdc" in err and len(err.strip().splitlines()) == 1


# ------------------------------------------------------------------ grounded transfer

@pytest.fixture(scope="module")
def correspondence_cache(tmp_path_factory):
    """One horse -> camel correspondence for the transfers below (it is keyed by its inputs)."""
    return tmp_path_factory.mktemp("corr") / "horse_camel.npz"


def _transfer(shared, source, out, cache, ground=True):
    from usd_retarget import pipeline

    return pipeline.transfer_stage(str(source), str(shared / "horse_reference.usdc"),
                                   str(shared / "camel_reference.usdc"), str(out),
                                   markers_path=str(shared / "horse_camel_markers.json"), cache=str(cache),
                                   progress=False, ground=ground)


def test_grounded_transfer_puts_the_camel_on_the_ground_by_one_offset(tmp_path, shared_stages, correspondence_cache):
    """The gallop with its lowest point exactly on y = 0 in every frame, transferred onto the
    camel: one constant offset for the clip puts the camel's lowest point on the ground (median
    over the frames; issue 11: it wandered −50..+17 mm), and it never moves the body per frame
    (issue 25, item 1: that gave the in-place camel a bobbing and a travel the horse has not)."""
    from conftest import write_mesh_stage

    horse = read_animation(shared_stages / "horse_gallop.usdc")
    pts = horse.points - horse.points[:, :, 1].min(axis=1)[:, None, None] * np.array([0.0, 1.0, 0.0])
    tri = horse.topology.triangles
    source = write_mesh_stage(tmp_path / "grounded.usdc", pts, np.full(len(tri), 3), tri.reshape(-1),
                              times=horse.time_codes, prim="/Horse/Mesh")
    plain = _transfer(shared_stages, source, tmp_path / "plain.usdc", correspondence_cache, ground=False)
    grounded = _transfer(shared_stages, source, tmp_path / "grounded_camel.usdc", correspondence_cache)
    plain_pts = read_animation(tmp_path / "plain.usdc").points
    grounded_pts = read_animation(tmp_path / "grounded_camel.usdc").points
    before, after = plain_pts[:, :, 1].min(axis=1), grounded_pts[:, :, 1].min(axis=1)
    assert abs(np.median(before)) > 0.005                             # the centre-of-volume placement
    assert abs(np.median(after)) <= 0.001                             # on the ground (no flight: all frames)
    assert plain.report["ground"] is None
    offset = np.asarray(grounded.report["ground"]["offset"])
    assert abs(offset[1]) > 0.005 and np.allclose(offset[[0, 2]], 0.0)  # up only
    diff = grounded_pts.astype(np.float64) - plain_pts                # one translation for every vertex and frame
    assert np.abs(diff - offset).max() <= 1e-5
    com = grounded_pts.mean(axis=1)                                   # in place: no travel, no bobbing added
    assert np.abs(com - plain_pts.mean(axis=1) - offset).max() <= 1e-5


def test_travelling_horse_transfers_to_a_camel_travelling_at_the_scaled_speed(tmp_path, shared_stages,
                                                                              correspondence_cache):
    """A travelling source gives a target travelling at its speed times the placement's scale
    (issue 25, item 1: the grounding adds no travel of its own; contacts are the model's job)."""
    from usd_retarget.motion.loops import loop_velocity

    planted = tmp_path / "planted.usda"
    assert cli_main(["ground", str(shared_stages / "horse_gallop.usdc"), "-o", str(planted), "--plant",
                     "--segments", "14", "--quiet"]) == 0
    result = _transfer(shared_stages, planted, tmp_path / "camel.usdc", correspondence_cache)
    horse, camel = read_animation(planted), read_animation(tmp_path / "camel.usdc")
    v_h = loop_velocity(horse.points.mean(axis=1, dtype=np.float64), horse.seconds)
    v_c = loop_velocity(camel.points.mean(axis=1, dtype=np.float64), camel.seconds)
    assert v_h[2] > 1.0                                                # the planted horse travels forward
    assert np.linalg.norm(v_c - result.report["placement_scale"] * v_h) <= 0.02 * np.linalg.norm(v_h)


# ------------------------------------------------------------------ the ground in the optimisation

def test_balance_moves_the_com_over_the_support_polygon():
    """Two segments whose body COM stands 0.5 m beside a square support polygon: with the balance
    constraint the optimum puts it inside in every frame (and only as far as it must)."""
    from usd_retarget.motion.splines import SplineBasis
    from usd_retarget.models.momentum import MomentumProblem
    from usd_retarget.solvers.backends import optimise

    frames, seconds = 24, np.arange(24) / FPS
    x0 = np.zeros((frames, 2, 3))
    x0[:, 0] = [0.5, 1.0, 0.0]
    x0[:, 1] = [0.5, 0.4, 0.0]
    masses = np.array([30.0, 10.0])
    still = np.zeros((frames, 2, 3))
    problem = MomentumProblem.build(SplineBasis.of(seconds, True), masses, still, still.sum(axis=1), x0,
                                    np.array([[0, 1]]), seconds=seconds, speed_factors=(0.0, np.inf))
    square = np.array([[-0.2, 0.0, -0.2], [0.2, 0.0, -0.2], [0.2, 0.0, 0.2], [-0.2, 0.0, 0.2]])
    g = G.Ground(up=1, along=(0, 2), height=0.0, belt=np.zeros(3), contact=np.zeros((frames, 2), bool),
                 points=sp.csr_matrix((frames, 4), dtype=bool),
                 flight=np.zeros(frames, bool), support=tuple(square for _ in range(frames)), body_height=1.0,
                 tolerances={"height": 0.03, "speed": 0.5, "min_points": 3})
    points = np.zeros((frames, 4, 3))
    points[:, :, 1] = [0.0, 1.0, 0.0, 1.0]                          # a body 1 m tall, for the units
    cons = ground_terms.constraints(problem, g, points, np.array([0, 0, 1, 1]), path_before=np.zeros((frames, 3)),
                         path_after=np.zeros((frames, 3)), skate=False, penetration=False, balance=True)
    assert [c.name for c in cons] == ["balance"]
    body = lambda x: (x * masses[None, :, None]).sum(axis=1) / masses.sum()   # noqa: E731
    assert G.support_inside(body(x0), g) == 0.0                     # it starts outside
    res = optimise(dataclasses.replace(problem, extra=tuple(cons)), "socp")
    assert res.success
    com = body(res.x)
    assert G.support_inside(com, g) == 1.0                          # and ends inside, every frame
    assert np.allclose(com[:, 0], 0.2, atol=2e-3)                   # on the nearest edge: no further than it must
    rel = (res.x[:, 0] - res.x[:, 1]) - (x0[:, 0] - x0[:, 1])       # the body moves as one, within the
    assert np.linalg.norm(rel, axis=1).max() <= 0.01 * 0.6 + 1e-4   # 1 % offset bound on their 0.6 m


def test_chain_planted_horse_transfer_run(tmp_path, shared_stages):
    """Planted gallop -> transfer onto the camel (one constant offset) -> run (issue 11's chain),
    measured on the files."""
    from physics_check import angular_momentum_error, momentum_error

    from usd_retarget import pipeline

    planted = tmp_path / "planted.usda"
    assert cli_main(["ground", str(shared_stages / "horse_gallop.usdc"), "-o", str(planted), "--plant",
                     "--segments", "14", "--quiet"]) == 0
    out = tmp_path / "camel.usda"
    # at the default ballistic weight (at 100 the flight is within 0.1 g, but the momentum error
    # rises to 4.5 kg·m/s against the transfer's 0.31: the free fall fights the source's goal;
    # tests/benchmarks/bench_ballistic.py)
    res = pipeline.retarget(str(planted), None, str(out), target_rest=str(shared_stages / "camel_reference.usdc"),
                            source_rest=str(shared_stages / "horse_reference.usdc"),
                            markers=str(shared_stages / "horse_camel_markers.json"), progress=False,
                            options=pipeline.RetargetOptions(segments=14))
    r = res.report
    assert res.output and r["objective"]["success"], r["objective"]["message"]
    g = r["ground"]
    assert {"skate", "floor", "stance_low"} <= set(g["enforced"])    # named by the solver
    assert g["flight_frames"] > 0 and g["contact_frames"] > g["flight_frames"]
    # measured outside, every vertex near the initial target's ground: never worse than the input on
    # any figure, the penetration lower (the sink term lifts sunk frames; 15.4 -> 6.7 mm in session 12,
    # 12.4 mm since the angular rows turn segments in session 14: method.md, the ground in run)
    ini, aft = g["outside"]["initial"], g["outside"]["after"]
    print({k: (ini[k], aft[k]) for k in ("penetration_p95_mm", "stance_float_p95_mm", "slide_p50_mm",
                                         "slide_p90_mm", "flight_residual_mean_g")})
    assert aft["penetration_p95_mm"] <= 0.9 * ini["penetration_p95_mm"]
    for key in ("stance_float_p95_mm", "slide_p50_mm", "slide_p90_mm", "flight_residual_mean_g"):
        assert aft[key] <= ini[key], key
    assert ini["flight_residual_mean_g"] >= 1.0                      # the transfer's flight is far from free fall
    assert r["deformation"]["max_edge_change"] <= 0.10
    before = momentum_error(str(planted), str(out.with_suffix(".target.usdc")), True)
    after = momentum_error(str(planted), str(out), True)
    # the angular momentum about the body COM, measured on the files: never worse than the input's
    # (the COM model's angular bound and term, models.com_model.angular_rows)
    l_before = angular_momentum_error(str(planted), str(out.with_suffix(".target.usdc")), True)["error_rms"]
    l_after = angular_momentum_error(str(planted), str(out), True)["error_rms"]
    print({"L": (l_before, l_after)})
    assert l_after <= l_before
    # the transfer is placed by one offset (issue 25, item 1), so it starts near the goal (0.31 kg·m/s
    # against the source's 6.2 about its travel; with the old per-frame grounding: 14.5, and the run
    # ended at 4.6); the run improves on it (0.28)
    assert before["error_rms"] <= 0.06 * before["source_rms"]
    assert after["error_rms"] <= before["error_rms"]

"""Outside figures (issue 25, item 8: measure without pre-selecting): every vertex near a given
ground, on synthetic meshes with known answers (ground.outside)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import box

from usd_retarget.geometry.mesh import Topology
from usd_retarget.ground import analysis as G
from usd_retarget.ground.outside import outside_figures

FPS = 24.0
SIZE = 0.5                     # the box's edge (m): body height 0.5, tolerance 2 % = 10 mm


def _box(center=(0.0, SIZE / 2, 0.0), size=(SIZE, SIZE, SIZE)):
    pts, counts, idx = box(center, size)
    return pts, Topology.from_faces(counts, idx, len(pts)).triangles


def moving_box(velocity, frames=24, lift=0.0):
    """A box on y = lift (its bottom) moving at velocity (3,) m/s: points (F, 8, 3), seconds, triangles."""
    pts, tri = _box((0.0, SIZE / 2 + lift, 0.0))
    seconds = np.arange(frames) / FPS
    return pts[None] + seconds[:, None, None] * np.asarray(velocity, float)[None, None, :], seconds, tri


def figures(points, seconds, belt=(0.0, 0.0, 0.0), **kw):
    return outside_figures(points, seconds, 1, 0.0, np.asarray(belt, float), SIZE, **kw)


def test_a_box_sliding_on_a_belt_at_rest_slides_at_its_speed():
    points, seconds, tri = moving_box((0.6, 0.0, 0.0))
    f = figures(points, seconds, closed_triangles=tri)
    step_mm = 0.6 / FPS * 1e3                                   # 25 mm per frame
    assert f["tolerance_m"] == pytest.approx(0.01)
    assert f["slide_pairs"] == 4 * 23                          # its four bottom corners, every step
    assert f["slide_p50_mm"] == pytest.approx(step_mm) and f["slide_p90_mm"] == pytest.approx(step_mm)
    assert f["penetration_p95_mm"] == 0.0 and f["stance_float_p95_mm"] == 0.0


def test_a_box_moving_with_the_belt_does_not_slide():
    for v in ((0.6, 0.0, 0.0), (-0.4, 0.0, 0.3)):
        points, seconds, _ = moving_box(v)
        f = figures(points, seconds, belt=v)
        assert f["slide_pairs"] == 92
        assert f["slide_p50_mm"] == pytest.approx(0.0, abs=1e-9) and f["slide_p90_mm"] == pytest.approx(0.0, abs=1e-9)
    # a box at rest on a moving belt slides against it at the belt's speed
    points, seconds, _ = moving_box((0.0, 0.0, 0.0))
    assert figures(points, seconds, belt=(-0.6, 0.0, 0.0))["slide_p90_mm"] == pytest.approx(25.0)
    # the belt's part along up is not a slide
    assert figures(points, seconds, belt=(0.0, 0.6, 0.0))["slide_p90_mm"] == pytest.approx(0.0, abs=1e-9)


def test_a_sliding_foot_beside_planted_ones_counts():
    """Three feet near the ground, two still and one sliding at 0.6 m/s: every near vertex counts,
    so a third of the pairs slide 25 mm (p50 0, p90 the slide). The analysis's skate, over contact
    points chosen because they do not slide, sees nothing."""
    still, seconds, _ = moving_box((0.0, 0.0, 0.0))
    sliding, _, _ = moving_box((0.6, 0.0, 0.0))
    points = np.concatenate([still, still + [0.0, 0.0, 1.0], sliding + [0.0, 0.0, 2.0]], axis=1)
    f = figures(points, seconds)
    assert f["slide_pairs"] == 12 * 23
    assert f["slide_p50_mm"] == pytest.approx(0.0, abs=1e-9) and f["slide_p90_mm"] == pytest.approx(25.0)
    assert f["slide_max_mm"] == pytest.approx(25.0)
    g = G.analyse_ground(points, seconds, 1, np.repeat(np.arange(3), 8), 3)
    assert np.allclose(g.belt, 0.0) and G.figures(points, g, 1.0)["skate_max"] == pytest.approx(0.0, abs=1e-12)
    # two sliding, one still: p50 the slide
    points = np.concatenate([still, sliding + [0.0, 0.0, 1.0], sliding + [0.0, 0.0, 2.0]], axis=1)
    assert figures(points, seconds)["slide_p50_mm"] == pytest.approx(25.0)


def test_a_sunk_box_penetrates_by_its_depth():
    points, seconds, tri = moving_box((0.0, 0.0, 0.0), lift=-0.010)
    f = figures(points, seconds, closed_triangles=tri)
    assert f["penetration_p95_mm"] == pytest.approx(10.0) and f["penetration_max_mm"] == pytest.approx(10.0)
    assert f["stance_float_p95_mm"] == 0.0 and f["slide_pairs"] == 92   # sunk is near the ground
    # sinking 0, 1, ..., 19 mm over 20 frames: p95 over frames by linear interpolation, max the deepest
    depth = np.arange(20) * 1e-3
    points = points[:20] - depth[:, None, None] * [0.0, 1.0, 0.0] + [0.0, 0.010, 0.0]
    f = figures(points, seconds[:20])
    assert f["penetration_p95_mm"] == pytest.approx(np.percentile(np.arange(20.0), 95))
    assert f["penetration_max_mm"] == pytest.approx(19.0)


def test_a_box_hovering_in_stance_floats_by_its_gap():
    points, seconds, tri = moving_box((0.0, 0.0, 0.0), lift=0.005)
    f = figures(points, seconds, closed_triangles=tri)
    assert f["stance_frames"] == 24 and f["stance_float_p95_mm"] == pytest.approx(5.0)
    assert f["penetration_p95_mm"] == 0.0
    # the given flight frames are not stance: a flight frame high above does not float
    points[:4] += [0.0, 0.3, 0.0]
    flight = np.zeros(24, bool)
    flight[:4] = True
    f = figures(points, seconds, flight=flight, closed_triangles=tri)
    assert f["stance_frames"] == 20 and f["stance_float_p95_mm"] == pytest.approx(5.0)
    assert f["stance_float_max_mm"] == pytest.approx(5.0)
    # without a flight mask, stance is a vertex near the ground: the raised frames are not stance either
    assert figures(points, seconds)["stance_frames"] == 20
    # ... but with a mask saying stance, they float 305 mm
    assert figures(points, seconds, flight=np.zeros(24, bool))["stance_float_max_mm"] == pytest.approx(305.0)


def _footprint_and_mass(above):
    """Four points on the ground (a 0.1 m square at the origin) and 20 points at 0.5 m over `above`
    (x, z): the vertex mean is 5/6 of the way to `above`."""
    foot = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.1, 0.0, 0.1], [0.0, 0.0, 0.1]])
    mass = np.tile([above[0], 0.5, above[1]], (20, 1))
    return np.broadcast_to(np.concatenate([foot, mass]), (12, 24, 3)).copy(), np.arange(12) / FPS


def test_support_inside_share_of_a_point_set():
    points, seconds = _footprint_and_mass((1.0, 1.0))
    f = figures(points, seconds)
    assert f["support_frames"] == 12 and f["support_inside"] == 0.0
    points, seconds = _footprint_and_mass((0.05, 0.05))
    assert figures(points, seconds)["support_inside"] == 1.0
    # on a line (or fewer than three near points) a frame does not count
    points[:, 2] = [0.05, 0.0, 0.0]
    points[:, 3] = [0.02, 0.0, 0.0]
    f = figures(points, seconds)
    assert f["support_inside"] is None and f["support_frames"] == 0
    # a box on the ground: its solid COM over its bottom face
    points, seconds, tri = moving_box((0.0, 0.0, 0.0))
    assert figures(points, seconds, closed_triangles=tri)["support_inside"] == 1.0


def test_flight_residual_of_the_body_com():
    """Free fall in the flight frames is 0 g from it; a box held still in "flight" is 1 g off."""
    seconds = np.arange(24) / FPS
    pts, tri = _box((0.0, SIZE / 2 + 0.5, 0.0))
    fall = pts[None] + (2.0 * seconds - 0.5 * 9.80665 * seconds ** 2)[:, None, None] * [0.0, 1.0, 0.0]
    flight = np.ones(24, bool)
    f = outside_figures(fall, seconds, 1, -10.0, np.zeros(3), SIZE, flight=flight, closed_triangles=tri)
    assert f["flight_frames"] == 24 and f["flight_residual_max_g"] == pytest.approx(0.0, abs=1e-6)
    still = np.broadcast_to(pts, (24, 8, 3))
    f = outside_figures(still, seconds, 1, -10.0, np.zeros(3), SIZE, flight=flight, closed_triangles=tri)
    assert f["flight_residual_mean_g"] == pytest.approx(1.0)
    # no flight mask: no flight residual
    f = outside_figures(still, seconds, 1, -10.0, np.zeros(3), SIZE, closed_triangles=tri)
    assert f["flight_frames"] == 0 and f["flight_residual_max_g"] is None


def test_the_slide_over_blocks_of_frames_is_the_same():
    """The slide over blocks of frames is the slide in one block."""
    from usd_retarget.ground.outside import slides

    rng = np.random.default_rng(0)
    points = rng.normal(scale=0.01, size=(30, 50, 3))
    seconds = np.arange(30) / FPS
    one = slides(points, seconds, 1, 0.0, [0.1, 0.0, 0.0], 0.005)
    blocks = slides(points, seconds, 1, 0.0, [0.1, 0.0, 0.0], 0.005, block_elements=150)
    assert one.size > 0 and np.allclose(np.sort(one), np.sort(blocks))


def test_planting_correction_is_the_least_after_one_constant_offset():
    """physics_check.planting_of_lows: the one constant offset that leaves the least per-frame
    correction for every frame at or above the ground and every stance frame at most the cap
    above it. Lows −22 and 23 mm against a cap of 11 mm: the offset meets them halfway, and no
    offset on a fine grid leaves less; lows that fit take the smallest lift that clears, and
    nothing is left."""
    from physics_check import planting_of_lows

    low = np.array([-22.0, 23.0, 5.0, 0.0, 60.0])
    stance = np.array([True, True, True, True, False])           # the last frame is in flight
    got = planting_of_lows(low, stance, 11.0)
    assert got["offset_mm"] == pytest.approx(5.0) and got["largest_mm"] == pytest.approx(17.0)
    grid = np.linspace(-40.0, 40.0, 8001)
    need = [np.where(stance, np.maximum(np.maximum(0, -(low + d)), low + d - 11.0), np.maximum(0, -(low + d))).max()
            for d in grid]
    assert min(need) == pytest.approx(got["largest_mm"], abs=1e-2)
    assert got["frames_over_5mm"] == 2 and got["frames"] == 5
    fits = planting_of_lows(np.array([-3.0, 4.0, 6.0]), np.ones(3, bool), 11.0)
    assert fits["offset_mm"] == pytest.approx(3.0) and fits["largest_mm"] == 0.0

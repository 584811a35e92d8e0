"""Tests of usd_retarget.com: the physical-truth rule (the mesh's own body COM, carried segment cubes)."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy.spatial.transform import Rotation

from usd_retarget.geometry import mass
from usd_retarget.geometry.com import body_moments, voxel_segment_coms
from usd_retarget.motion.curves import com_curves


def tube(length=2.0, radius=0.1, rings=81, sides=16):
    """A closed tube along X (0..length) with fan caps: points (V, 3), triangles (T, 3), and
    face labels 0 for x < length/2, 1 beyond (by triangle centre)."""
    xs = np.linspace(0.0, length, rings)
    ang = 2 * np.pi * np.arange(sides) / sides
    ring = np.stack([np.zeros(sides), radius * np.cos(ang), radius * np.sin(ang)], axis=1)
    pts = (ring[None] + xs[:, None, None] * [1.0, 0.0, 0.0]).reshape(-1, 3)
    tri = []
    r, k = np.meshgrid(np.arange(rings - 1), np.arange(sides), indexing="ij")
    a = r * sides + k
    b = r * sides + (k + 1) % sides
    tri = np.concatenate([np.stack([a, b, b + sides], -1).reshape(-1, 3),
                          np.stack([a, b + sides, a + sides], -1).reshape(-1, 3)])
    start, end = len(pts), len(pts) + 1
    pts = np.vstack([pts, [[0.0, 0.0, 0.0], [length, 0.0, 0.0]]])
    k = np.arange(sides)
    caps = np.concatenate([np.stack([np.full(sides, start), (k + 1) % sides, k], 1),
                           np.stack([np.full(sides, end), (rings - 1) * sides + k,
                                     (rings - 1) * sides + (k + 1) % sides], 1)])
    tri = np.concatenate([tri, caps])
    labels = (pts[tri].mean(axis=1)[:, 0] > length / 2).astype(np.int64)
    return pts, tri, labels


def bend(points, angle, start=0.6, stop=1.4):
    """Bend a tube along X into an arc over [start, stop] (total turn `angle` about Z), the rest
    straight: an isometric bend of the centre line, cross-sections kept normal to it."""
    x, y = points[:, 0], points[:, 1]
    span = stop - start
    radius = span / angle
    s = np.clip(x - start, 0.0, span)
    theta = s / span * angle
    cx = np.where(x < start, x, start + radius * np.sin(theta))       # centre line
    cy = radius * (1.0 - np.cos(theta))
    out = points.copy()
    out[:, 0] = cx - y * np.sin(theta)
    out[:, 1] = cy + y * np.cos(theta)
    beyond = x > stop
    d = x[beyond] - stop
    out[beyond, 0] += d * np.cos(angle)
    out[beyond, 1] += d * np.sin(angle)
    return out


def _model(p, tri, lab, h=0.02):
    return mass.segment_masses(p, tri, lab, voxel_size=h)


def test_rigid_motion_model_equals_mesh_exactly():
    p, tri, lab = tube(rings=21)
    model = _model(p, tri, lab)
    t = np.arange(10) / 24.0
    rot = Rotation.from_rotvec(np.outer(np.sin(3 * t), [0.3, 1.0, -0.5])).as_matrix()
    shift = np.outer(t, [0.7, -0.2, 1.5])
    frames = np.einsum("fij,vj->fvi", rot, p) + shift[:, None]
    for method in ("carried", "rigid"):
        c = com_curves(frames, tri, lab, model, t, periodic=False, method=method)
        want = np.einsum("fij,sj->fsi", rot, model.coms) + shift[:, None]
        assert_allclose(c.com, want, atol=1e-9)
    _, exact = body_moments(frames, tri)
    c = com_curves(frames, tri, lab, model, t, periodic=False)
    assert_allclose(c.body_com, exact, atol=1e-12)                   # the solid's, exactly
    assert_allclose(np.einsum("fij,j->fi", rot, model.body_com) + shift, exact, atol=1e-9)


def test_bending_bar_carried_cubes_match_fine_voxels_where_rigid_carry_does_not():
    p, tri, lab = tube()
    model = _model(p, tri, lab)
    angles = np.linspace(0.05, 1.6, 6)                              # up to about 90 degrees
    frames = np.stack([bend(p, a) for a in angles])
    t = np.arange(len(angles)) / 24.0
    fine, _ = voxel_segment_coms(frames, tri, lab, 2, 0.005)
    # the mass model is the straight tube's: that pose is the reference of both rules
    carried = com_curves(frames, tri, lab, model, t, periodic=False, reference=p).com
    rigid = com_curves(frames, tri, lab, model, t, periodic=False, method="rigid", reference=p).com
    length = 2.0
    err_carried = np.linalg.norm(carried - fine, axis=-1).max() / length
    err_rigid = np.linalg.norm(rigid - fine, axis=-1).max() / length
    assert err_carried <= 0.005                                      # 0.5 % of the bar
    assert err_rigid >= 1.5 * err_carried                            # measured: 0.17 % against 0.074 %
    # the body COM is the solid's in every frame; the rigid model's is not
    _, exact = body_moments(frames, tri)
    body = com_curves(frames, tri, lab, model, t, periodic=False, reference=p).body_com
    assert_allclose(body, exact, atol=1e-12)
    rigid_body = com_curves(frames, tri, lab, model, t, periodic=False, method="rigid", reference=p).body_com
    assert np.linalg.norm(rigid_body - exact, axis=1).max() / length >= 5e-4   # measured: 0.10 %


def test_deformation_hits_prescribed_volume_coms():
    from usd_retarget.geometry.com import body_triangles, carried_cubes, vertex_weights
    from usd_retarget.geometry.deformation import deform_to_coms, max_edge_change
    from usd_retarget.geometry.rigid import vertex_labels_from_triangles

    p, tri, lab = tube()
    model = _model(p, tri, lab)
    frames = np.stack([bend(p, a) for a in np.linspace(0.2, 1.0, 5)])
    t = np.arange(5) / 24.0

    def measure(pts):
        return com_curves(pts, tri, lab, model, t, periodic=False, reference=p)

    start = measure(frames)
    goal = start.com.copy()
    goal[:, 1, 1] += 0.03 * np.sin(np.arange(5))                     # lift the far half, in time
    goal[:, 0, 2] -= 0.01
    vlab = vertex_labels_from_triangles(tri, lab, len(p))
    closed = body_triangles(tri, model.exact, len(p))
    weights = vertex_weights(carried_cubes(model, p, vlab), tri)
    out = deform_to_coms(frames, tri, vlab, 2, goal, model.masses, measure,
                         lambda pts: body_moments(pts, closed)[1], tolerance=1e-6, weights=weights)
    got = measure(out.points)
    assert np.abs(got.com - goal).max() <= 2e-3 * 0.01 * 2.0        # within 0.002 % of the length
    body_goal = np.einsum("s,fsi->fi", model.masses / model.masses.sum(), goal)
    assert_allclose(got.body_com, body_goal, atol=1e-9)              # the solid's COM, exactly
    assert np.isfinite(out.points).all()
    assert max_edge_change(frames, out.points, tri) < 0.10          # a smooth field, not a tear


def test_closure_shift_is_common_to_all_segments():
    p, tri, lab = tube(rings=41)
    model = _model(p, tri, lab)
    frames = np.stack([bend(p, a) for a in (0.3, 0.9, 1.4)])
    c = com_curves(frames, tri, lab, model, np.arange(3) / 24.0, periodic=False)
    assert c.closure.shape == (3, 3)
    w = model.masses / model.masses.sum()
    assert_allclose(np.einsum("s,fsi->fi", w, c.com), c.body_com, atol=1e-12)


@pytest.mark.parametrize("method", ["carried", "voxel", "rigid"])
def test_methods_agree_on_the_first_frame(method):
    p, tri, lab = tube(rings=41)
    model = _model(p, tri, lab)
    frames = np.stack([p, bend(p, 0.4)])
    c = com_curves(frames, tri, lab, model, np.arange(2) / 24.0, periodic=False, method=method)
    assert_allclose(c.com[0], model.coms, atol=0.002 if method != "rigid" else 1e-9)


@pytest.mark.parametrize("periodic", [True, False])
def test_solid_angular_momentum_of_a_spinning_travelling_box(periodic):
    """A box spinning about its centre at ω about a principal axis, and travelling: L = ρ I ω about
    the centre of volume, whatever the travel (a periodic spline through a travelling clip errs by
    the same velocity at every vertex, which adds nothing), with the sign of the surface's winding."""
    from test_skeleton import box_surface

    from usd_retarget.geometry.com import solid_angular_momentum

    a, b, c = 0.8, 0.4, 0.3
    rest, tri = box_surface(n=(4, 2, 2), lo=(-a / 2, -b / 2, -c / 2), hi=(a / 2, b / 2, c / 2))
    corner = rest[tri]
    inward = np.einsum("ti,ti->t", np.cross(corner[:, 1] - corner[:, 0], corner[:, 2] - corner[:, 0]),
                       corner.mean(axis=1)) < 0                          # a convex box: face the centre away
    tri = np.where(inward[:, None], tri[:, ::-1], tri)
    frames, omega = 48, 2 * np.pi                                       # one turn a second at 48 fps
    seconds = np.arange(frames) / 48.0
    spin = Rotation.from_rotvec(np.outer(omega * seconds, [0.0, 0.0, 1.0])).as_matrix()
    travel = np.outer(seconds, [1.5, 0.0, -0.5])
    points = np.einsum("fij,vj->fvi", spin, rest) + travel[:, None, :] + [0.3, 1.0, 2.0]
    density = 1000.0
    expected = density * a * b * c * (a * a + b * b) / 12.0 * omega
    for faces in (tri, tri[:, ::-1]):
        L = solid_angular_momentum(points, faces, seconds, periodic, density=density,
                                   block_elements=1 << 9)                # several frame and vertex blocks
        sign = 1.0 if faces is tri else -1.0                             # the volume's sign follows the winding
        inner = slice(None) if periodic else slice(3, -3)                # a not-a-knot spline's ends are looser
        assert_allclose(sign * L[inner, 2], expected, rtol=2e-4)
        assert np.abs(L[inner, :2]).max() <= 2e-4 * expected


def _swinging_tube(frames=24):
    """The tube's right half swinging about its middle while the whole tube travels back and forth:
    points (F, V, 3), triangles, seconds, and a smooth two-segment field G (V, 2) across the middle."""
    pts0, tri, _ = tube()
    phase = 2 * np.pi * np.arange(frames) / frames
    w = 1.0 / (1.0 + np.exp(-(pts0[:, 0] - 1.0) / 0.1))
    pts = np.empty((frames, len(pts0), 3))
    for t in range(frames):
        turn = Rotation.from_rotvec([0.0, 0.0, 0.6 * np.sin(phase[t])]).as_matrix()
        right = (pts0 - [1.0, 0.0, 0.0]) @ turn.T + [1.0, 0.0, 0.0]
        pts[t] = (1 - w)[:, None] * pts0 + w[:, None] * right + [0.3 * np.sin(phase[t]), 0.0, 0.0]
    return pts, tri, np.arange(frames) / 24.0, np.stack([1 - w, w], axis=1), phase


def test_angular_sensitivity_predicts_the_solids_change():
    """com.angular_sensitivity: L is the solid's as the outside figures measure it (tests/physics_check:
    central differences, its own COM), and δL = Σ δ_j × b_j + a_j × δ̇_j predicts the solid's change
    when each vertex moves by G δ within 12 % (measured 8-9 %); either part alone misses by 20 % or
    more (measured 21-95 %)."""
    from physics_check import solid_angular_momentum

    from usd_retarget.geometry.com import angular_sensitivity, central_differences

    pts, tri, seconds, g, phase = _swinging_tube()
    L, a, b = angular_sensitivity(pts, tri, seconds, True, g, 1000.0)
    L0 = solid_angular_momentum(pts, tri, seconds, True, 1000.0)
    assert_allclose(L, L0, atol=1e-5 * np.abs(L0).max())
    diff = central_differences(seconds, True)
    rng = np.random.default_rng(1)
    for _ in range(3):
        d = 0.05 * rng.standard_normal((3, 2, 3))
        delta = sum(d[k] * f(phase)[:, None, None] for k, f in enumerate(
            (np.sin, np.cos, lambda p: np.sin(2 * p))))
        by_a = np.cross(a, (diff @ delta.reshape(len(seconds), -1)).reshape(delta.shape)).sum(axis=1)
        by_b = np.cross(delta, b).sum(axis=1)
        actual = solid_angular_momentum(pts + np.einsum("vj,fjk->fvk", g, delta), tri, seconds, True, 1000.0) - L0

        def miss(predicted):
            return np.linalg.norm(predicted - actual) / np.linalg.norm(actual)

        assert miss(by_a + by_b) <= 0.12
        assert min(miss(by_a), miss(by_b)) >= 0.2


def test_analysis_surface_is_the_meshs_own_vertices():
    """com.analysis_surface: a small surface as it is; a large one decimated on a subset of its own
    vertices (so it follows every frame), closed, with nearly the same volume."""
    from usd_retarget.geometry.com import analysis_surface

    pts, tri, _ = tube(rings=401, sides=32)
    keep, small = analysis_surface(pts, tri, faces=len(tri))
    assert_allclose(pts[keep][small], pts[tri])
    keep, fewer = analysis_surface(pts, tri, faces=2000)
    assert len(fewer) <= 2000 and np.all(np.diff(keep) > 0) and fewer.max() < keep.size
    edges = np.sort(np.concatenate([fewer[:, [0, 1]], fewer[:, [1, 2]], fewer[:, [2, 0]]]), axis=1)
    assert np.all(np.unique(edges, axis=0, return_counts=True)[1] == 2)        # closed: every edge twice
    volume = body_moments(pts[None], tri)[0][0]
    assert body_moments(pts[keep][None], fewer)[0][0] == pytest.approx(volume, rel=0.02)


def test_partly_moving_centre_is_body_moments_of_the_moved_clip():
    """PartlyMovingCentre: with some vertices moved along one axis by any amounts, the centre is
    body_moments' of the moved clip (the other triangles' sums taken once), and with nothing
    moved it is the clip's own; three blocks of frames, an uneven last one."""
    from conftest import box
    from usd_retarget.geometry.com import PartlyMovingCentre
    from usd_retarget.geometry.mesh import Topology

    pts, counts, idx = box(size=(1.0, 2.0, 0.5))
    tri = Topology.from_faces(counts, idx, len(pts)).triangles
    rng = np.random.default_rng(3)
    clip = pts[None] + 0.05 * rng.standard_normal((7, len(pts), 3))
    moving = np.array([0, 1, 4, 5])                                  # the box's lower four corners
    u = 0.1 * rng.standard_normal((7, moving.size))
    centre = PartlyMovingCentre(clip, tri, moving, 1, block_elements=3 * len(tri))
    moved = clip.copy()
    moved[:, moving, 1] += u
    assert_allclose(centre.com(u), body_moments(moved, tri)[1], atol=1e-12)
    assert_allclose(centre.com(np.zeros_like(u)), body_moments(clip, tri)[1], atol=1e-12)

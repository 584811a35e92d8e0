"""Tests of usd_retarget.deformation: blend weights, applying COM displacements, edge-length change."""

from __future__ import annotations

import pathlib

import numpy as np
import pytest
from numpy.testing import assert_allclose

from usd_retarget.geometry.deformation import apply_com_displacements, blend_weights, max_edge_change
from usd_retarget.geometry.mesh import unique_edges

STAGES = pathlib.Path(__file__).resolve().parents[1].parent / "shared" / "stages"


def strip(n=30, m=6):
    """A flat n × m vertex grid along x, split into segments 0 | 1 | 2 at x = 10 and x = 20."""
    xs, ys = np.meshgrid(np.arange(n, dtype=float), np.arange(m, dtype=float), indexing="ij")
    pts = np.stack([xs.ravel(), ys.ravel(), np.zeros(n * m)], axis=1)
    i, j = np.meshgrid(np.arange(n - 1), np.arange(m - 1), indexing="ij")
    i, j = i.ravel(), j.ravel()
    v = lambda a, b: a * m + b                                               # noqa: E731
    tri = np.concatenate([np.stack([v(i, j), v(i + 1, j), v(i + 1, j + 1)], axis=1),
                          np.stack([v(i, j), v(i + 1, j + 1), v(i, j + 1)], axis=1)])
    labels = (pts[:, 0] >= 10).astype(np.int64) + (pts[:, 0] >= 20)
    return pts, tri, labels


@pytest.mark.parametrize("use_points", [False, True])
def test_weights_are_a_partition_of_unity_and_one_hot_far_from_boundaries(use_points):
    pts, tri, labels = strip()
    w = blend_weights(tri, labels, 3, rings=3, points=pts if use_points else None).toarray()
    assert w.shape == (len(pts), 3)
    assert_allclose(w.sum(axis=1), 1.0, atol=1e-12)
    assert (w >= 0).all()
    far = (np.abs(pts[:, 0] - 9.5) > 4) & (np.abs(pts[:, 0] - 19.5) > 4)
    assert_allclose(w[far], np.eye(3)[labels[far]])
    # across a boundary the weight of the next segment rises monotonically along x
    row = w[pts[:, 1] == 2]
    assert (np.diff(row[:15, 1]) >= -1e-12).all() and 0 < row[9, 1] < 1 and 0 < row[10, 1] < 1


def test_rings_zero_is_one_hot():
    pts, tri, labels = strip()
    assert_allclose(blend_weights(tri, labels, 3, rings=0).toarray(), np.eye(3)[labels])


def test_uniform_displacement_moves_every_vertex_by_it():
    pts, tri, labels = strip()
    w = blend_weights(tri, labels, 3)
    frames = np.stack([pts, pts * 1.1, pts + 1.0])                          # (3, V, 3)
    d = np.random.default_rng(0).normal(size=(3, 1, 3))
    moved = apply_com_displacements(frames, w, np.repeat(d, 3, axis=1))
    assert_allclose(moved, frames + d, atol=1e-12)


def test_displacement_per_segment_and_no_crack():
    pts, tri, labels = strip()
    d = np.zeros((2, 3, 3))
    d[:, 1] = [0.0, 0.0, 1.0]                                                # lift the middle segment
    frames = np.stack([pts, pts])
    hard = apply_com_displacements(frames, blend_weights(tri, labels, 3, rings=0), d)
    soft = apply_com_displacements(frames, blend_weights(tri, labels, 3, rings=3), d)
    # one-hot: the middle vertices move by exactly d, the others not at all
    assert_allclose(hard[:, :, 2], np.where(labels == 1, 1.0, 0.0)[None].repeat(2, 0))
    assert_allclose(soft[:, (labels == 1) & (np.abs(pts[:, 0] - 15) < 1), 2], 1.0)
    edges, _ = unique_edges(tri)
    jump_hard = np.abs(hard[0, edges[:, 0], 2] - hard[0, edges[:, 1], 2]).max()
    jump_soft = np.abs(soft[0, edges[:, 0], 2] - soft[0, edges[:, 1], 2]).max()
    assert jump_hard == pytest.approx(1.0)
    assert jump_soft <= 0.25                                # spread over the band: no crack
    assert max_edge_change(frames, soft, tri) < max_edge_change(frames, hard, tri)


def test_max_edge_change_known_answers():
    pts, tri, _ = strip(6, 3)
    a = np.stack([pts, pts])
    assert max_edge_change(a, a, tri) == 0.0
    assert_allclose(max_edge_change(a, a * 1.1, tri), 0.1, rtol=1e-12)
    b = a.copy()
    b[1, 0, 0] -= 0.5                                       # stretch the edge (0 -> 3) from 1 to 1.5
    assert_allclose(max_edge_change(a, b, tri), 0.5, rtol=1e-12)
    squashed = a.copy()
    squashed[1] *= 0.1                                      # frame 1 shrunk to 10 %: edges of 0.1
    moved = squashed.copy()
    moved[1, 0, 0] -= 0.05                                  # lengthen one edge by 0.05
    assert_allclose(max_edge_change(squashed, moved, tri), 0.5, rtol=1e-9)
    assert_allclose(max_edge_change(squashed, moved, tri, reference=pts), 0.05, rtol=1e-9)


def test_bad_labels_are_refused():
    pts, tri, labels = strip()
    with pytest.raises(ValueError):
        blend_weights(tri, labels, 2)


def test_on_the_horse_reference_mesh():
    path = STAGES / "horse_reference.usdc"
    if not path.exists():
        pytest.skip("shared stages not present")
    from usd_retarget.usd.reading import read_rest
    rest = read_rest(path)
    pts = np.asarray(rest.points, dtype=np.float64)
    tri = rest.triangles
    labels = np.digitize(pts[:, 0], np.quantile(pts[:, 0], [0.25, 0.5, 0.75]))   # 4 slabs along x
    w = blend_weights(tri, labels, 4, rings=3, points=pts)
    assert_allclose(np.asarray(w.sum(axis=1)).ravel(), 1.0, atol=1e-12)
    size = float(np.ptp(pts, axis=0).max())
    d = np.zeros((1, 4, 3))
    d[0, 2] = [0.0, 0.0, 0.01 * size]                       # move one slab by 1 % of the body size
    soft = apply_com_displacements(pts[None], w, d)
    hard = apply_com_displacements(pts[None], blend_weights(tri, labels, 4, rings=0), d)
    assert np.isfinite(soft).all()
    assert max_edge_change(pts[None], soft, tri) < 0.5 * max_edge_change(pts[None], hard, tri)


def test_band_width_by_distance():
    pts, tri, labels = strip()
    narrow = blend_weights(tri, labels, 3, points=pts, width=1.0).toarray()
    wide = blend_weights(tri, labels, 3, points=pts, width=4.0).toarray()
    for w in (narrow, wide):
        assert_allclose(w.sum(axis=1), 1.0, atol=1e-12)
    blended = lambda w: ((w > 1e-9).sum(axis=1) > 1).sum()                   # noqa: E731
    assert blended(wide) > blended(narrow) > 0
    with pytest.raises(ValueError):
        blend_weights(tri, labels, 3, width=1.0)


def _bar_mesh():
    from conftest import hinged_boxes
    from usd_retarget.geometry.mesh import Topology

    pts, counts, idx, truth = hinged_boxes(frames=4)
    topo = Topology.from_faces(counts, idx, pts.shape[1])
    return pts, topo, truth


def test_smooth_moves_each_segment_mean_exactly_and_uniform_shift_rigidly():
    from usd_retarget.geometry.deformation import deform
    from usd_retarget.geometry.rigid import vertex_labels_from_triangles

    pts, topo, truth = _bar_mesh()
    vlab = vertex_labels_from_triangles(topo.triangles, topo.triangle_labels_from_faces(truth), pts.shape[1])
    rng = np.random.default_rng(3)
    disp = rng.normal(size=(pts.shape[0], 2, 3)) * 0.05
    moved = deform(pts, topo.triangles, vlab, 2, disp)
    for s in range(2):
        np.testing.assert_allclose((moved - pts)[:, vlab == s].mean(axis=1), disp[:, s], atol=1e-10)
    same = np.broadcast_to(np.array([0.3, -0.2, 0.1]), (pts.shape[0], 2, 3))
    shift = deform(pts, topo.triangles, vlab, 2, same) - pts
    np.testing.assert_allclose(shift, np.broadcast_to(same[:, :1], shift.shape), atol=1e-10)


def test_smooth_strains_less_than_a_narrow_blend():
    from usd_retarget.geometry.deformation import deform, max_edge_change
    from usd_retarget.geometry.rigid import vertex_labels_from_triangles

    pts, topo, truth = _bar_mesh()
    vlab = vertex_labels_from_triangles(topo.triangles, topo.triangle_labels_from_faces(truth), pts.shape[1])
    disp = np.zeros((pts.shape[0], 2, 3))
    disp[:, 1, 1] = 0.05                       # the far half slides sideways past the near half
    smooth = max_edge_change(pts, deform(pts, topo.triangles, vlab, 2, disp), topo.triangles)
    blend = max_edge_change(pts, deform(pts, topo.triangles, vlab, 2, disp, method="blend", rings=1),
                            topo.triangles)
    assert smooth < blend

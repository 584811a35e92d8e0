"""Mesh helpers: triangulation, adjacency, edges and solid measures."""

from __future__ import annotations

import numpy as np
from numpy.testing import assert_allclose

from conftest import box
from usd_retarget.geometry.mesh import (
    Topology,
    boundary_and_nonmanifold_edges,
    signed_volume,
    solid_centroid,
    triangle_adjacency,
    vertex_adjacency,
)


def _box_topology(center=(0, 0, 0), size=(1, 1, 1)):
    pts, counts, idx = box(center, size)
    return pts, Topology.from_faces(counts, idx, len(pts))


def test_box_volume_and_centre_of_volume_ignore_vertex_density():
    pts, topo = _box_topology((1.0, 2.0, 3.0), (2.0, 1.0, 0.5))
    assert_allclose(signed_volume(pts, topo.triangles), 1.0)
    assert_allclose(solid_centroid(pts, topo.triangles), [1.0, 2.0, 3.0], atol=1e-12)
    # pile extra vertices onto one face: the vertex mean moves, the centre of volume does not
    extra = np.vstack([pts, np.tile(pts[[4, 5, 6, 7]].mean(0), (50, 1))])
    assert not np.allclose(extra.mean(0), [1, 2, 3])
    assert_allclose(solid_centroid(extra, topo.triangles), [1.0, 2.0, 3.0], atol=1e-12)


def test_closed_box_has_no_boundary_and_twelve_triangle_pairs():
    pts, topo = _box_topology()
    boundary, nonmanifold = boundary_and_nonmanifold_edges(topo.triangles)
    assert len(boundary) == 0 and len(nonmanifold) == 0
    assert len(triangle_adjacency(topo.triangles)) == 18        # 18 edges, each shared by 2
    adj = vertex_adjacency(topo.triangles, 8)
    assert adj.nnz == 2 * 18 and (adj != adj.T).nnz == 0


def test_face_labels_round_trip_through_triangles():
    _, topo = _box_topology()
    labels = np.array([0, 1, 1, 2, 0, 2])
    assert_allclose(topo.face_labels_from_triangles(topo.triangle_labels_from_faces(labels)), labels)


def test_unique_edges_are_the_sorted_rows_and_their_inverse():
    """unique_edges (one int64 code per edge) gives np.unique(axis=0)'s edges and inverse, on a
    mesh with shared, boundary and non-manifold edges and an unused high vertex index."""
    from usd_retarget.geometry.mesh import unique_edges

    rng = np.random.default_rng(5)
    tri = np.concatenate([rng.integers(0, 40, size=(200, 3)), [[0, 1, 2], [2, 1, 0], [1, 2, 3], [7, 8, 99]]])
    half = np.stack([tri, np.roll(tri, -1, axis=1)], axis=2).reshape(-1, 2)
    want, inverse = np.unique(np.sort(half, axis=1), axis=0, return_inverse=True)
    edges, of_half = unique_edges(tri)
    np.testing.assert_array_equal(edges, want)
    np.testing.assert_array_equal(of_half, inverse.reshape(-1))
    np.testing.assert_array_equal(edges[of_half], np.sort(half, axis=1))
    assert unique_edges(np.zeros((0, 3), np.int64))[0].shape == (0, 2)

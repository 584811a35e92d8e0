"""One segmentation for both bodies: the source's segments carried onto the target through a triangle correspondence (carry_segmentation), tiny ones merged into neighbours (merge_segments)."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from ..geometry import mesh as _mesh
from ..errors import SegmentationError
from .graph import _face_pairs, _graph, _make_connected
from .partition import Segmentation, from_face_labels


def carry_segmentation(source_seg: Segmentation, target_points: np.ndarray, target_topology: _mesh.Topology,
                       triangle_pairs: np.ndarray) -> tuple[Segmentation, np.ndarray]:
    """The source's segments carried onto the target through a triangle correspondence.

    source_seg: the source's Segmentation; target_points: (F, Vt, 3) float64
    triangle_pairs: (pairs, 2) int [source triangle, target triangle] (transfer.Correspondence.pairs,
        or the identity for two meshes with the same faces)
    Each target triangle takes the label most of its paired source triangles have; triangles with
    no pair take the label most of their labelled neighbours have, ring by ring; every segment is
    then made one edge-connected piece (stray pieces go to the neighbour they share most edges
    with). The segments are the source's, with its names, so each target segment's partner is
    the source segment of the same name by construction. Returns the target Segmentation and
    target_to_source (Kt,) int64 (the identity unless a source segment has no target triangle).
    """
    pairs = np.asarray(triangle_pairs, dtype=np.int64).reshape(-1, 2)
    k = source_seg.count
    n_t = target_topology.triangle_count
    src_lab = np.asarray(source_seg.triangle_labels, dtype=np.int64)
    if pairs.size and (pairs[:, 0].max() >= src_lab.size or pairs[:, 1].max() >= n_t or pairs.min() < 0):
        raise SegmentationError("triangle correspondence does not fit the source and target meshes")
    votes = sp.coo_matrix((np.ones(len(pairs)), (pairs[:, 1], src_lab[pairs[:, 0]])), shape=(n_t, k)).tocsr()
    labelled = np.asarray(votes.sum(axis=1)).ravel() > 0
    tri_lab = np.asarray(votes.argmax(axis=1)).ravel().astype(np.int64)
    if not labelled.any():
        raise SegmentationError("no target triangle has a corresponding source triangle")
    adj = _graph(_mesh.triangle_adjacency(target_topology.triangles), n_t)
    while not labelled.all():                          # rings of unpaired triangles
        onehot = sp.csr_matrix((np.ones(int(labelled.sum())), (np.flatnonzero(labelled), tri_lab[labelled])),
                               shape=(n_t, k))
        near = adj @ onehot
        reach = ~labelled & (np.asarray(near.sum(axis=1)).ravel() > 0)
        if not reach.any():                            # pieces with no labelled neighbour at all
            tri_lab[~labelled] = np.bincount(tri_lab[labelled], minlength=k).argmax()
            break
        tri_lab[reach] = np.asarray(near[reach].argmax(axis=1)).ravel()
        labelled |= reach
    face_lab = target_topology.face_labels_from_triangles(tri_lab)
    face_pairs, _ = _face_pairs(target_topology)
    face_lab = _make_connected(face_lab, face_pairs, k)
    used = np.flatnonzero(np.bincount(face_lab, minlength=k) > 0)
    renumber = np.full(k, -1, np.int64)
    renumber[used] = np.arange(used.size)
    seg = from_face_labels(target_points, target_topology, renumber[face_lab],
                           names=[source_seg.names[i] for i in used], method="carried")
    return seg, used.astype(np.int64)


def merge_segments(seg: Segmentation, points: np.ndarray, topology: _mesh.Topology, merge: np.ndarray
                   ) -> tuple[Segmentation, np.ndarray]:
    """Fold the flagged segments into the unflagged neighbour each shares most face edges with.

    points: (F, V, 3) float64; merge: (K,) bool. A flagged segment with no unflagged neighbour
    is kept. Returns the new Segmentation (the kept segments' names, in order) and the index
    of each new segment in the old one (K',) int64.
    """
    merge = np.asarray(merge, dtype=bool)
    k = seg.count
    pairs, _ = _face_pairs(topology)
    labels = seg.face_labels.copy()
    a, b = labels[pairs[:, 0]], labels[pairs[:, 1]]
    cross = a != b
    src, dst = np.r_[a[cross], b[cross]], np.r_[b[cross], a[cross]]
    votes = sp.coo_matrix((np.ones(src.size), (src, dst)), shape=(k, k)).toarray()
    votes[:, merge] = 0                                # only into segments that stay
    into = np.where(merge & (votes.sum(axis=1) > 0), votes.argmax(axis=1), np.arange(k))
    labels = into[labels]
    kept = np.flatnonzero(np.bincount(labels, minlength=k) > 0)
    renumber = np.full(k, -1, np.int64)
    renumber[kept] = np.arange(kept.size)
    out = from_face_labels(points, topology, renumber[labels], names=[seg.names[i] for i in kept],
                           method=seg.method)
    return out, kept.astype(np.int64)

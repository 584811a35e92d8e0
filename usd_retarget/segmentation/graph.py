"""The face graph of a mesh and labellings on it: adjacent face pairs, each segment's pieces and neighbours, and making every segment one connected piece."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from ..geometry import mesh as _mesh

__all__ = ["pieces_per_segment", "segment_adjacency"]


def _face_pairs(topology: _mesh.Topology, tri_pairs: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Authored faces that share an edge: (pairs, 2) int64 (a < b), and for each the row of one
    triangle pair that produced it (index into tri_pairs)."""
    if tri_pairs is None:
        tri_pairs = _mesh.triangle_adjacency(topology.triangles)
    f = topology.triangle_face[tri_pairs]
    keep = f[:, 0] != f[:, 1]
    f = np.sort(f[keep], axis=1)
    src = np.flatnonzero(keep)
    if len(f) == 0:
        return np.zeros((0, 2), np.int64), np.zeros(0, np.int64)
    pairs, first = np.unique(f, axis=0, return_index=True)
    return pairs.astype(np.int64), src[first]


def _graph(pairs: np.ndarray, n: int, weights: np.ndarray | None = None) -> sp.csr_matrix:
    w = np.ones(len(pairs)) if weights is None else weights
    g = sp.coo_matrix((np.concatenate([w, w]), (np.concatenate([pairs[:, 0], pairs[:, 1]]),
                                                 np.concatenate([pairs[:, 1], pairs[:, 0]]))),
                      shape=(n, n))
    return g.tocsr()


def _components_within_labels(labels: np.ndarray, pairs: np.ndarray) -> tuple[int, np.ndarray]:
    n = len(labels)
    same = pairs[labels[pairs[:, 0]] == labels[pairs[:, 1]]]
    return connected_components(_graph(same, n), directed=False)


def pieces_per_segment(topology: _mesh.Topology, face_labels: np.ndarray) -> np.ndarray:
    """Number of edge-connected pieces of each segment: (K,) int64 (1 everywhere for a good segmentation)."""
    face_labels = np.asarray(face_labels, dtype=np.int64)
    pairs, _ = _face_pairs(topology)
    ncomp, comp = _components_within_labels(face_labels, pairs)
    k = int(face_labels.max()) + 1 if face_labels.size else 0
    comp_label = np.zeros(ncomp, np.int64)
    comp_label[comp] = face_labels
    return np.bincount(comp_label, minlength=k).astype(np.int64)


def segment_adjacency(topology: _mesh.Topology, face_labels: np.ndarray) -> np.ndarray:
    """Label pairs (a < b) of segments sharing at least one edge: (pairs, 2) int64, sorted."""
    pairs, _ = _face_pairs(topology)
    return _label_adjacency(np.asarray(face_labels, dtype=np.int64), pairs)


def _label_adjacency(labels: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    lp = np.sort(labels[pairs], axis=1)
    lp = lp[lp[:, 0] != lp[:, 1]]
    if len(lp) == 0:
        return np.zeros((0, 2), np.int64)
    return np.unique(lp, axis=0).astype(np.int64)


def _make_connected(labels: np.ndarray, pairs: np.ndarray, k: int) -> np.ndarray:
    """Give every stray piece (not the largest piece of its label) to the neighbouring label it shares
    most edges with, until every label is one edge-connected piece."""
    labels = labels.copy()
    for _ in range(1000):
        ncomp, comp = _components_within_labels(labels, pairs)
        comp_label = np.zeros(ncomp, np.int64)
        comp_label[comp] = labels
        size = np.bincount(comp, minlength=ncomp)
        order = np.lexsort((np.arange(ncomp), -size, comp_label))
        keep = np.zeros(ncomp, bool)
        keep[order[np.r_[True, comp_label[order][1:] != comp_label[order][:-1]]]] = True
        if keep.all():
            return labels
        ca, cb = comp[pairs[:, 0]], comp[pairs[:, 1]]
        cross = ca != cb
        src = np.concatenate([ca[cross], cb[cross]])
        dst_lab = np.concatenate([labels[pairs[cross, 1]], labels[pairs[cross, 0]]])
        dst_keep = np.concatenate([keep[cb[cross]], keep[ca[cross]]])
        # prefer neighbours that are kept pieces (weight 1) over other stray pieces (weight 0.25)
        votes = sp.coo_matrix((np.where(dst_keep, 1.0, 0.25), (src, dst_lab)), shape=(ncomp, k)).toarray()
        stray = ~keep & (votes.sum(axis=1) > 0)
        if not stray.any():
            return labels
        new = votes.argmax(axis=1)
        move = stray[comp]
        labels[move] = new[comp[move]]
    return labels

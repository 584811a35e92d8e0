"""The Segmentation result (a partition of the faces into segments): made from face labels, validated, its rigid-fit residuals, and scored against ground truth."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
import scipy.sparse as sp
from scipy.optimize import linear_sum_assignment

from ..geometry import mesh as _mesh
from ..geometry import rigid as _rigid
from ..errors import SegmentationError
from .graph import _face_pairs, _label_adjacency
from .moments import _Stats

__all__ = ["Segmentation", "DEFAULT_METHOD", "from_face_labels", "validate_partition", "label_agreement"]


DEFAULT_METHOD = "lee2006"


@dataclass(frozen=True)
class Segmentation:
    """A partition of the authored faces into connected near-rigid segments.

    face_labels: (faces,) int64 in 0..count-1, constant over each authored face
    triangle_labels: (triangles,) int64, face_labels spread onto the fan triangulation
    count: number of segments K
    names: K readable, stable names ("segment_00", ...), index = label
    adjacency: (pairs, 2) int64 label pairs (a < b) of segments that share an edge
    rigid_residual: the project's rigid-fit residual (rigid.rigid_fit_residual), fraction of the
        bounding-box diagonal over all frames
    segment_residuals: (K,) float64 RMS rigid-fit error of each segment's vertices over all frames,
        fraction of the same diagonal
    face_counts: (K,) int64 authored faces per segment
    method: the method that made it ("lee2006", "given", ...)
    selection: how K was chosen ("explicit", "automatic", "given")
    residual_by_count: (n,) float64 residual of the merge hierarchy (before refinement) for
        K = 1..n segments (NaN where K is below the number of mesh components), the curve the
        automatic choice reads; empty when not computed
    frames_used: (n,) int64 the frames the method saw when the clip was longer than segment()'s
        `frames` (motion_frames); empty when it saw them all. The residuals are over every frame.
    """

    face_labels: np.ndarray
    triangle_labels: np.ndarray
    count: int
    names: tuple
    adjacency: np.ndarray
    rigid_residual: float
    segment_residuals: np.ndarray
    face_counts: np.ndarray
    method: str = DEFAULT_METHOD
    selection: str = "explicit"
    residual_by_count: np.ndarray = field(default_factory=lambda: np.zeros(0))
    frames_used: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))

    def faces_of(self, label: int) -> np.ndarray:
        """Authored face indices of one segment: (n,) int64, ascending."""
        return np.flatnonzero(self.face_labels == int(label)).astype(np.int64)

    def subsets(self) -> dict:
        """Name → ascending authored face indices, one entry per segment (for GeomSubset authoring)."""
        order = np.argsort(self.face_labels, kind="stable")
        bounds = np.searchsorted(self.face_labels[order], np.arange(self.count + 1))
        return {self.names[k]: order[bounds[k]:bounds[k + 1]].astype(np.int64) for k in range(self.count)}


# --------------------------------------------------------------------------------------------------
# residuals


def _diagonal(points: np.ndarray) -> float:
    flat = points.reshape(-1, 3)
    return float(np.linalg.norm(flat.max(axis=0).astype(np.float64) - flat.min(axis=0))) if flat.size else 0.0


def _residuals(points: np.ndarray, topology: _mesh.Topology, triangle_labels: np.ndarray, k: int):
    """(rigid_residual, segment_residuals) of a labelling on every frame (rigid.fit_groups, blocked)."""
    vlab = _rigid.vertex_labels_from_triangles(topology.triangles, triangle_labels, topology.vertex_count)
    err = _rigid.fit_groups(points[0], points, vlab, k).residual_sq.sum(axis=0)       # (K,) over frames
    return _residual_figures(err, vlab, k, points)


def _residual_figures(err: np.ndarray, vlab: np.ndarray, k: int, points: np.ndarray):
    diag = _diagonal(points)
    total = float(np.sqrt(err.sum() / (points.shape[0] * points.shape[1])) / diag) if diag else 0.0
    nvert = np.bincount(vlab, minlength=k)
    return total, np.sqrt(err / np.maximum(nvert * points.shape[0], 1)) / (diag or 1.0)


# --------------------------------------------------------------------------------------------------
# building results, validation


def _segment_errors(stats: _Stats, vlab: np.ndarray, k: int) -> np.ndarray:
    """Summed squared misfit over frames of each segment's vertices under its Kabsch fit: (K,).

    The fits come from the moments (the same fits as rigid.fit_groups); the misfit is then evaluated
    point by point, so it is as exact as rigid.fit_groups' residual (no cancellation)."""
    nv = len(vlab)
    rot, trans, _ = stats.fit(stats.region(sp.csr_matrix((np.ones(nv), (vlab, np.arange(nv))), shape=(k, nv))))
    q = stats.q.reshape(nv, stats.frames, 3)
    err = np.zeros(k)
    order = np.argsort(vlab, kind="stable")
    bounds = np.searchsorted(vlab[order], np.arange(k + 1))
    for j in range(k):                                                     # a loop over segments
        idx = order[bounds[j]:bounds[j + 1]]
        moved = np.einsum("fij,nj->nfi", rot[:, j], stats.p[idx]) + trans[None, :, j]
        err[j] = ((moved - q[idx]) ** 2).sum()
    return err


def _finish(points, topology, face_labels, method, selection, curve, pairs=None, stats=None) -> Segmentation:
    """Residuals (the project's definition, rigid.rigid_fit_residual: vertices take the label of most
    of their triangles, Kabsch from the first frame), adjacency, names."""
    k = int(face_labels.max()) + 1
    tri_labels = topology.triangle_labels_from_faces(face_labels)
    if stats is None:                                      # no moments at hand: blocked fits
        total, seg_res = _residuals(points, topology, tri_labels, k)
    else:
        vlab = _rigid.vertex_labels_from_triangles(topology.triangles, tri_labels, topology.vertex_count)
        total, seg_res = _residual_figures(_segment_errors(stats, vlab, k), vlab, k, points)
    if pairs is None:
        pairs, _ = _face_pairs(topology)
    names = tuple(f"segment_{i:02d}" for i in range(k))
    return Segmentation(face_labels.astype(np.int64), tri_labels.astype(np.int64), k, names,
                        _label_adjacency(face_labels, pairs), total, seg_res,
                        np.bincount(face_labels, minlength=k).astype(np.int64), method, selection,
                        np.asarray(curve, dtype=np.float64))


def from_face_labels(points: np.ndarray, topology: _mesh.Topology, face_labels: np.ndarray,
                     names: Sequence[str] | None = None, method: str = "given") -> Segmentation:
    """Wrap an existing partition (e.g. an authored retargetSegments family) as a Segmentation.

    points: (frames, vertices, 3) float32 or float64; face_labels: (faces,) int in 0..K-1 (every
    label used). The labels are kept as given (no reordering); residuals and adjacency are computed.
    """
    points = np.asarray(points)
    face_labels = validate_partition(np.asarray(face_labels).reshape(-1), topology.face_count)
    seg = _finish(points, topology, face_labels, method, "given", np.zeros(0))
    if names is not None:
        names = tuple(str(n) for n in names)
        if len(names) != seg.count or len(set(names)) != len(names):
            raise SegmentationError(f"need {seg.count} distinct segment names, got {len(names)}")
        seg = Segmentation(**{**seg.__dict__, "names": names})
    return seg


def validate_partition(parts, face_count: int, names: Sequence[str] | None = None,
                       path: str | None = None, prim: str | None = None) -> np.ndarray:
    """Check that parts partition the faces 0..face_count-1 and return face labels (faces,) int64.

    parts: either a (faces,) int ndarray of labels 0..K-1 (every label used, -1 = no segment), or a
    list of K face-index arrays, one per subset (as a GeomSubset family stores them); names label
    the subsets in messages.
    All findings are collected and raised together as one SegmentationError.
    """
    problems: list[str] = []
    if isinstance(parts, np.ndarray) and parts.ndim == 1 and parts.dtype != object:
        labels = parts
        if len(labels) != face_count:
            raise SegmentationError(f"{len(labels)} face labels for {face_count} faces", path, prim)
        if not np.issubdtype(labels.dtype, np.integer):
            if not np.all(np.mod(labels, 1) == 0):
                raise SegmentationError("face labels must be integers", path, prim)
        labels = labels.astype(np.int64)
        if labels.size and labels.min() < 0:
            problems.append(f"{int((labels < 0).sum())} faces have no segment")
        k = int(labels.max()) + 1 if labels.size else 0
        used = np.bincount(labels[labels >= 0], minlength=k)
        if (used == 0).any():
            problems.append(f"segment labels {np.flatnonzero(used == 0).tolist()} are empty")
        if problems:
            raise SegmentationError("not a valid partition: " + "; ".join(problems), path, prim)
        return labels
    subsets = [np.asarray(p).reshape(-1) for p in parts]
    names = [f"subset {i}" for i in range(len(subsets))] if names is None else [str(n) for n in names]
    if len(names) != len(subsets):
        raise SegmentationError(f"{len(names)} names for {len(subsets)} subsets", path, prim)
    if not subsets:
        raise SegmentationError("not a valid partition: no subsets", path, prim)
    labels = np.full(face_count, -1, np.int64)
    hits = np.zeros(face_count, np.int64)
    for i, (name, idx) in enumerate(zip(names, subsets)):
        if idx.size == 0:
            problems.append(f"{name} is empty")
            continue
        if not np.issubdtype(idx.dtype, np.integer):
            problems.append(f"{name} has non-integer indices")
            continue
        bad = (idx < 0) | (idx >= face_count)
        if bad.any():
            problems.append(f"{name} has {int(bad.sum())} indices outside 0..{face_count - 1}")
        idx = idx[~bad]
        if len(np.unique(idx)) != len(idx):
            problems.append(f"{name} lists a face more than once")
        idx = np.unique(idx)
        hits[idx] += 1
        labels[idx] = i
    if (hits > 1).any():
        problems.append(f"{int((hits > 1).sum())} faces are in more than one subset")
    if (hits == 0).any():
        problems.append(f"{int((hits == 0).sum())} faces are in no subset")
    if problems:
        raise SegmentationError("not a valid partition: " + "; ".join(problems), path, prim)
    return labels


# --------------------------------------------------------------------------------------------------
# scoring against ground truth


def label_agreement(pred_face_labels: np.ndarray, truth_face_labels: np.ndarray) -> float:
    """Share of faces whose segment matches their true part after the best one-to-one matching of
    segments to parts (linear_sum_assignment on the confusion matrix). Both (faces,) int >= 0."""
    pred = np.asarray(pred_face_labels, dtype=np.int64).reshape(-1)
    truth = np.asarray(truth_face_labels, dtype=np.int64).reshape(-1)
    if pred.shape != truth.shape:
        raise SegmentationError(f"label arrays differ in length: {pred.size} vs {truth.size}")
    if pred.size == 0:
        return 1.0
    conf = sp.coo_matrix((np.ones(pred.size), (pred, truth))).toarray()
    r, c = linear_sum_assignment(conf, maximize=True)
    return float(conf[r, c].sum() / pred.size)

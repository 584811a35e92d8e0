"""Segmentation of a deforming mesh into connected near-rigid segments, and segment correspondence.

The default method follows Lee, Wang and Chen 2006 ("Segmenting a Deforming Mesh into Near-Rigid
Components"): a deformation measure on every pair of adjacent faces, regions grown from
low-deformation seeds so that their boundaries run through high-deformation zones, merging of
regions (here by the rigid-fit cost of the union), then a refinement that alternates per-segment
rigid fits with reassigning faces to the segment whose motion explains them best, while keeping every
segment connected and its boundary smooth.

Number of segments: explicit, or automatic — the smallest K at which the rigid-fit residual is
within a tolerance (0.01 % of the bounding-box diagonal: the motion is explained) or, failing that,
where extra segments stop paying (each of the next three lowers the residual by less than 5 %).

Segment correspondence (``match_segments``) compares the segments' per-frame rigid rotations.

Everything works on arrays: ``points: (frames, vertices, 3) float64`` plus a ``mesh.Topology``.
Labels are per authored face (the triangulation is only used for geometry).
"""

from __future__ import annotations

import heapq
import warnings
from dataclasses import dataclass, field, replace
from typing import Callable, Sequence

import numpy as np
import scipy.sparse as sp
from scipy.optimize import linear_sum_assignment
from scipy.sparse.csgraph import connected_components, dijkstra

from ..geometry import mesh as _mesh
from ..geometry import rigid as _rigid
from ..errors import SegmentationError

__all__ = [
    "Segmentation", "SegmentMatch", "METHODS", "DEFAULT_METHOD", "segment", "from_face_labels",
    "validate_partition", "label_agreement", "match_segments", "pieces_per_segment",
    "segment_adjacency", "deformation_measure", "motion_frames", "SEGMENT_FRAMES",
]

DEFAULT_METHOD = "lee2006"


# --------------------------------------------------------------------------------------------------
# results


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


@dataclass(frozen=True)
class SegmentMatch:
    """Which source segment each target segment corresponds to.

    target_to_source: (Kt,) int64 index of the matching source segment
    cost: (Kt, Ks) float64 matching cost, mean geodesic angle (radians) between the segments'
        relative rotations R_t R_0^T over the frames, plus position_weight times the distance of
        their normalised first-frame centroids
    rule: "one-to-one" (Kt == Ks), "injective" (Kt < Ks: distinct sources, some source unmatched),
        "one-to-one+cheapest" (Kt > Ks: Ks targets matched one-to-one, the others take their
        cheapest source) or "carried" (carry_segmentation: partners by construction, and cost is
        the distance of the segments' mean COMs in their bodies' boxes, box_positions)
    total_cost: sum of cost[k, target_to_source[k]]
    """

    target_to_source: np.ndarray
    cost: np.ndarray
    rule: str
    total_cost: float


# --------------------------------------------------------------------------------------------------
# registry and entry point

METHODS: dict[str, Callable] = {}

SEGMENT_FRAMES = 32
"""The most frames a segmentation method looks at (segment(frames=...)). A longer clip is segmented
on the frames motion_frames chooses, and its residuals are then measured on every frame. On the
shared gallop (48 frames, one 24-frame cycle played twice) 32 frames hold every distinct pose, and
K = 14 comes out at a residual of 0.600 % of the diagonal against 0.607 % from all 48.
The method's time and memory are then bounded in the clip's length."""


def register_method(name: str):
    """Decorator adding a segmentation method to METHODS (the CLI's --method choices)."""

    def deco(fn):
        METHODS[name] = fn
        return fn

    return deco


def segment(points: np.ndarray, topology: _mesh.Topology, k: int | None = None,
            method: str = DEFAULT_METHOD, *, frames: int | None = SEGMENT_FRAMES, **options) -> Segmentation:
    """Split a deforming mesh into K connected near-rigid segments.

    points: (frames, vertices, 3) float64 or float32, frames >= 2, the first frame is the reference
    topology: the mesh's authored faces and triangulation
    k: number of segments, 1..faces; None chooses it automatically (lee2006: the smallest K whose
        refined residual is within `tolerance`, else the knee of the residual-versus-K curve)
    method: a key of METHODS; options are passed to it, unknown ones are warned about
    frames: the most frames the method sees (default SEGMENT_FRAMES; None: all). A longer clip is
        segmented on motion_frames' choice, and the residuals are measured on every frame.
    Raises SegmentationError when the mesh does not deform or K segments cannot be made.
    """
    if method not in METHODS:
        raise SegmentationError(f"unknown segmentation method {method!r}; choose one of {sorted(METHODS)}")
    points = np.asarray(points)
    if points.ndim != 3 or points.shape[2] != 3 or points.shape[1] != topology.vertex_count:
        raise SegmentationError(f"points must be (frames, {topology.vertex_count}, 3), got {points.shape}")
    if not all(np.isfinite(points[lo:lo + 64]).all() for lo in range(0, points.shape[0], 64)):
        raise SegmentationError("points contain NaN or infinite values")
    diag = _diagonal(points)
    if points.shape[0] < 2 or diag == 0 or _largest_motion(points) <= 1e-12 * diag:
        raise SegmentationError("mesh does not deform; nothing to segment "
                                f"({points.shape[0]} frame(s), all identical)")
    if topology.triangle_count == 0:
        raise SegmentationError("mesh has no faces with at least 3 vertices; nothing to segment")
    if k is not None:
        if int(k) != k or int(k) < 1:
            raise SegmentationError(f"segment count must be a positive integer, got {k!r}")
        k = int(k)
        if k > topology.face_count:
            raise SegmentationError(f"asked for {k} segments but the mesh has only {topology.face_count} faces")
    if frames is not None and int(frames) < 2:
        raise SegmentationError(f"frames must be at least 2 (or None for all), got {frames!r}")
    if frames is None or points.shape[0] <= int(frames):
        return METHODS[method](np.asarray(points, dtype=np.float64), topology, k, **options)
    chosen = motion_frames(points, topology, int(frames))
    seg = METHODS[method](np.asarray(points[chosen], dtype=np.float64), topology, k, **options)
    total, per_segment = _residuals(points, topology, seg.triangle_labels, seg.count)
    return replace(seg, rigid_residual=total, segment_residuals=per_segment, frames_used=chosen)


def _largest_motion(points: np.ndarray, block: int = 64) -> float:
    """max |points[f] - points[0]| over every frame, a block of frames at a time."""
    first = np.asarray(points[0], dtype=np.float64)
    return max(float(np.abs(points[lo:lo + block] - first).max()) for lo in range(0, points.shape[0], block))


def motion_frames(points: np.ndarray, topology: _mesh.Topology, count: int, pairs: int = 4096) -> np.ndarray:
    """`count` frames of a clip chosen by motion: (count,) int64 ascending, frame 0 (the reference) first.

    Each frame's feature is the deformation, against frame 0, of up to `pairs` adjacent-triangle
    pairs spread evenly over the mesh: the dihedral-angle change and the shared edge's length
    change of deformation_measure, with their signs (a bend one way is not the bend the other
    way). After frame 0 comes the frame where the deformation peaks
    (the farthest from frame 0), then repeatedly the frame farthest from every frame chosen so far
    (farthest-point sampling). The extreme poses come first, and a pose the clip repeats (a tiled
    cycle) is taken once before any repeat. Ties go to the earliest frame, so the choice is
    deterministic.
    """
    n_frames = points.shape[0]
    if count >= n_frames:
        return np.arange(n_frames, dtype=np.int64)
    tri = np.asarray(topology.triangles, dtype=np.int64)
    tri_pairs = _mesh.triangle_adjacency(tri)
    if len(tri_pairs) == 0:
        return np.unique(np.linspace(0, n_frames - 1, count).round().astype(np.int64))
    tri_pairs = tri_pairs[np.unique(np.linspace(0, len(tri_pairs) - 1, min(pairs, len(tri_pairs))).astype(np.int64))]
    ta, tb, vi, vj = _pair_corners(tri, tri_pairs)
    used, inverse = np.unique(np.concatenate([ta.ravel(), tb.ravel(), vi, vj]), return_inverse=True)
    n = len(tri_pairs)
    ta, tb = inverse[:3 * n].reshape(n, 3), inverse[3 * n:6 * n].reshape(n, 3)
    vi, vj = inverse[6 * n:7 * n], inverse[7 * n:]
    x, y, z = np.ascontiguousarray(np.asarray(points[:, used], dtype=np.float64).transpose(2, 1, 0))
    feature = np.ascontiguousarray(_pair_deformation_frames(x, y, z, ta, tb, vi, vj, 1.0, signed=True).T)  # (F, 2n)
    chosen = [0]
    distance = np.einsum("fn,fn->f", feature, feature)          # squared, from frame 0 (whose feature is 0)
    for _ in range(count - 1):
        pick = int(np.argmax(distance))
        chosen.append(pick)
        d = feature - feature[pick]
        distance = np.minimum(distance, np.einsum("fn,fn->f", d, d))
    return np.sort(np.asarray(chosen, dtype=np.int64))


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


def _warn_unknown(method: str, options: dict) -> None:
    if options:
        warnings.warn(f"segmentation method {method!r} ignores unknown options: {sorted(options)}",
                      UserWarning, stacklevel=4)


# --------------------------------------------------------------------------------------------------
# graph helpers


def _diagonal(points: np.ndarray) -> float:
    flat = points.reshape(-1, 3)
    return float(np.linalg.norm(flat.max(axis=0).astype(np.float64) - flat.min(axis=0))) if flat.size else 0.0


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


# --------------------------------------------------------------------------------------------------
# deformation measure (Lee, Wang, Chen 2006)


def deformation_measure(points: np.ndarray, triangles: np.ndarray, tri_pairs: np.ndarray,
                        edge_weight: float = 1.0) -> np.ndarray:
    """How much each pair of adjacent triangles deforms over the frames, against the first frame.

    points: (frames, vertices, 3) float64; triangles: (T, 3); tri_pairs: (P, 2) triangles sharing an edge
    Returns (P,) float64: max over frames of |dihedral angle change| (radians) plus edge_weight times
    the max over frames of |shared-edge length ratio - 1|.
    """
    ta, tb, vi, vj = _pair_corners(np.asarray(triangles, dtype=np.int64), tri_pairs)
    x, y, z = np.ascontiguousarray(np.asarray(points, dtype=np.float64).transpose(2, 1, 0))  # (V, F) each
    out = np.empty(len(tri_pairs))
    step = max(1, (1 << 15) // max(x.shape[1], 1))          # blocks of pairs small enough to stay in cache
    for lo in range(0, len(tri_pairs), step):
        sl = slice(lo, lo + step)
        out[sl] = _pair_deformation_frames(x, y, z, ta[sl], tb[sl], vi[sl], vj[sl], edge_weight).max(axis=1)
    return out


def _pair_corners(tri: np.ndarray, tri_pairs: np.ndarray):
    """The two triangles of each pair, (P, 3) each, and the shared edge's ends vi, vj, (P,) each."""
    ta, tb = tri[tri_pairs[:, 0]], tri[tri_pairs[:, 1]]
    shared_a = (ta[:, :, None] == tb[:, None, :]).any(axis=2)              # (P, 3)
    opp_a = np.argmin(shared_a, axis=1)                                    # corner of a not in b
    rows = np.arange(len(ta))
    return ta, tb, ta[rows, (opp_a + 1) % 3], ta[rows, (opp_a + 2) % 3]


def _pair_deformation_frames(x, y, z, ta, tb, vi, vj, edge_weight, signed: bool = False):
    """Per pair and frame, |dihedral change| + edge_weight |edge length ratio - 1| against frame 0:
    (n, F); signed, the two changes with their signs instead, (2n, F)."""
    def normal(t):                                                         # unnormalised, 3 × (n, F)
        ax, ay, az = x[t[:, 0]], y[t[:, 0]], z[t[:, 0]]
        ux, uy, uz = x[t[:, 1]] - ax, y[t[:, 1]] - ay, z[t[:, 1]] - az
        vx, vy, vz = x[t[:, 2]] - ax, y[t[:, 2]] - ay, z[t[:, 2]] - az
        return uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx

    nax, nay, naz = normal(ta)
    nbx, nby, nbz = normal(tb)
    ex, ey, ez = x[vj] - x[vi], y[vj] - y[vi], z[vj] - z[vi]
    length = np.sqrt(ex * ex + ey * ey + ez * ez)
    sin = ((nay * nbz - naz * nby) * ex + (naz * nbx - nax * nbz) * ey + (nax * nby - nay * nbx) * ez)
    sin /= np.maximum(length, 1e-300)
    cos = nax * nbx + nay * nby + naz * nbz
    theta = np.arctan2(sin, cos)
    dtheta = np.remainder(theta - theta[:, :1] + np.pi, 2 * np.pi) - np.pi        # wrapped to [-pi, pi)
    stretch = length / np.maximum(length[:, :1], 1e-300) - 1.0
    if signed:
        return np.concatenate([dtheta, float(edge_weight) * stretch])
    return np.abs(dtheta) + float(edge_weight) * np.abs(stretch)


def _det3(m: np.ndarray) -> np.ndarray:
    """Determinants of (..., 3, 3) matrices, elementwise (cheaper than LAPACK for many tiny ones)."""
    return (m[..., 0, 0] * (m[..., 1, 1] * m[..., 2, 2] - m[..., 1, 2] * m[..., 2, 1])
            - m[..., 0, 1] * (m[..., 1, 0] * m[..., 2, 2] - m[..., 1, 2] * m[..., 2, 0])
            + m[..., 0, 2] * (m[..., 1, 0] * m[..., 2, 1] - m[..., 1, 1] * m[..., 2, 0]))


def _kabsch_error(cov: np.ndarray) -> np.ndarray:
    """s1 + s2 + sign(det) s3 of 3×3 matrices (..., 3, 3) in closed form (trigonometric eigenvalues
    of cov^T cov): the best rigid fit removes twice this from the summed squared deviations."""
    a = np.matmul(np.swapaxes(cov, -1, -2), cov)
    a00, a11, a22 = a[..., 0, 0], a[..., 1, 1], a[..., 2, 2]
    a01, a02, a12 = a[..., 0, 1], a[..., 0, 2], a[..., 1, 2]
    q = (a00 + a11 + a22) / 3.0
    p1 = a01 ** 2 + a02 ** 2 + a12 ** 2
    p2 = (a00 - q) ** 2 + (a11 - q) ** 2 + (a22 - q) ** 2 + 2.0 * p1
    p = np.sqrt(p2 / 6.0)
    safe = np.where(p > 0, p, 1.0)
    b00, b11, b22 = (a00 - q) / safe, (a11 - q) / safe, (a22 - q) / safe
    b01, b02, b12 = a01 / safe, a02 / safe, a12 / safe
    r = (b00 * (b11 * b22 - b12 * b12) - b01 * (b01 * b22 - b12 * b02) + b02 * (b01 * b12 - b11 * b02)) / 2.0
    phi = np.arccos(np.clip(r, -1.0, 1.0)) / 3.0
    l1 = q + 2.0 * p * np.cos(phi)
    l3 = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)
    l2 = 3.0 * q - l1 - l3
    s = np.sqrt(np.maximum(np.stack([l1, l2, l3]), 0.0))
    det = _det3(cov)
    return s[0] + s[1] + np.where(det < 0, -1.0, 1.0) * s[2]


# --------------------------------------------------------------------------------------------------
# rigid fits from additive per-vertex statistics (same fits as rigid.fit_groups, but regions can be
# summed, merged and refitted without revisiting vertices)


class _Stats:
    """Per-vertex moment columns [1, p, |p|^2, q_f, |q_f|^2, p q_f^T] of reference p and frames q."""

    def __init__(self, points: np.ndarray):
        f, v, _ = points.shape
        self.frames = f
        center = points[0].mean(axis=0)
        p = points[0] - center                                             # (V, 3)
        q = (points - center).transpose(1, 0, 2)                           # (V, F, 3)
        self.p = p
        self.q = np.ascontiguousarray(q.reshape(v, f * 3))                 # (V, F*3)
        self.pq = (p[:, None, :, None] * q[:, :, None, :]).reshape(v, f * 9)   # (V, F*9), [f,i,j] = p_i q_j
        self.head = np.concatenate([np.ones((v, 1)), p, (p ** 2).sum(1, keepdims=True)], axis=1)
        self.qq = (q ** 2).sum(2)                                          # (V, F)
        self.vertex_sq = f * (p ** 2).sum(1) + self.qq.sum(axis=1)        # (V,)

    def region(self, member: sp.spmatrix) -> np.ndarray:
        """Sum the columns per region: member (R, V) weights → (R, C)."""
        member = sp.csr_matrix(member)
        return np.concatenate([np.asarray(member @ a) for a in (self.head, self.q, self.qq, self.pq)], axis=1)

    def rows(self, idx: np.ndarray) -> np.ndarray:
        """The moment columns of some vertices: (n, C)."""
        return np.concatenate([a[idx] for a in (self.head, self.q, self.qq, self.pq)], axis=1)

    def unpack(self, s: np.ndarray):
        f = self.frames
        w = s[..., 0]
        sp_ = s[..., 1:4]
        spp = s[..., 4]
        sq = s[..., 5:5 + 3 * f].reshape(s.shape[:-1] + (f, 3))
        sqq = s[..., 5 + 3 * f:5 + 4 * f]
        spq = s[..., 5 + 4 * f:].reshape(s.shape[:-1] + (f, 3, 3))
        return w, sp_, spp, sq, sqq, spq

    def fit(self, s: np.ndarray, want_motion: bool = True):
        """Kabsch from summed moments s (R, C): rotations (F,R,3,3), translations (F,R,3), error (R,)."""
        w, sp_, spp, sq, sqq, spq = self.unpack(s)
        safe = np.where(w > 0, w, 1.0)
        cp = sp_ / safe[:, None]                                           # (R, 3)
        cq = sq / safe[:, None, None]                                      # (R, F, 3)
        cov = spq - w[:, None, None, None] * cp[:, None, :, None] * cq[:, :, None, :]
        var_p = spp - w * (cp ** 2).sum(1)
        var_q = sqq - w[:, None] * (cq ** 2).sum(2)
        if not want_motion:
            err = var_p[:, None] + var_q - 2 * _kabsch_error(cov)
            return None, None, np.maximum(err, 0.0).sum(axis=1)
        u, sv, vt = np.linalg.svd(cov)
        d = np.sign(np.linalg.det(u) * np.linalg.det(vt))
        d = np.where(d == 0, 1.0, d)
        err = var_p[:, None] + var_q - 2 * (sv[..., 0] + sv[..., 1] + d * sv[..., 2])
        err = np.maximum(err, 0.0).sum(axis=1)
        fix = np.ones(cov.shape[:-1])
        fix[..., 2] = d
        rot = np.swapaxes(vt, -1, -2) @ (fix[..., :, None] * np.swapaxes(u, -1, -2))   # (R, F, 3, 3)
        rot[w <= 0] = np.eye(3)
        trans = cq - np.einsum("rfij,rj->rfi", rot, cp)
        return rot.transpose(1, 0, 2, 3), trans.transpose(1, 0, 2), err

    def vertex_costs(self, rot: np.ndarray, trans: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
        """Sum over frames of |R p_v + t - q_v|^2 for every vertex (or the given rows) and region: (V, R)."""
        f, r = rot.shape[:2]
        sel = slice(None) if rows is None else rows
        rt = np.ascontiguousarray(np.swapaxes(rot, -1, -2).transpose(0, 2, 3, 1).reshape(f * 9, r))
        cost = self.vertex_sq[sel, None] + (trans ** 2).sum(axis=(0, 2))[None, :]
        u = np.einsum("frji,frj->ri", rot, trans)                          # sum_f R^T t
        cost += 2 * self.p[sel] @ u.T
        cost -= 2 * (self.pq[sel] @ rt)
        cost -= 2 * (self.q[sel] @ np.ascontiguousarray(trans.transpose(0, 2, 1).reshape(f * 3, r)))
        return np.maximum(cost, 0.0)


# --------------------------------------------------------------------------------------------------
# the Lee-Wang-Chen method


@dataclass(frozen=True)
class _Prepared:
    points: np.ndarray
    topology: _mesh.Topology
    pairs: np.ndarray            # (P, 2) authored face pairs
    deformation: np.ndarray      # (P,) deformation of each face pair
    incidence: sp.csr_matrix     # (faces, V) 1 where a face uses a vertex
    shares: sp.csr_matrix        # (faces, V) 1/valence where a face uses a vertex
    centroids: np.ndarray        # (faces, 3) first-frame centroids
    stats: _Stats
    n_components: int
    component: np.ndarray        # (faces,) mesh component (edge-connected) of each face
    diagonal: float


def _prepare(points: np.ndarray, topology: _mesh.Topology, edge_weight: float) -> _Prepared:
    nf, nv = topology.face_count, topology.vertex_count
    tri_pairs = _mesh.triangle_adjacency(topology.triangles)
    pairs, _ = _face_pairs(topology, tri_pairs)
    if len(pairs):
        d_tri = deformation_measure(points, topology.triangles, tri_pairs, edge_weight)
        f = np.sort(topology.triangle_face[tri_pairs], axis=1)
        keep = f[:, 0] != f[:, 1]
        key = f[keep, 0] * nf + f[keep, 1]
        deformation = np.zeros(len(pairs))
        idx = np.searchsorted(pairs[:, 0] * nf + pairs[:, 1], key)
        np.maximum.at(deformation, idx, d_tri[keep])
    else:
        deformation = np.zeros(0)
    face_of_corner = np.repeat(np.arange(nf), topology.face_vertex_counts)
    inc = sp.csr_matrix((np.ones(face_of_corner.size), (face_of_corner, topology.face_vertex_indices)),
                        shape=(nf, nv))
    inc.data[:] = 1.0                                                      # duplicates count once
    valence = np.asarray(inc.sum(axis=0)).reshape(-1)
    shares = inc @ sp.diags(1.0 / np.maximum(valence, 1.0))
    centroids = (inc @ points[0]) / np.maximum(np.asarray(inc.sum(axis=1)), 1.0)
    ncomp, comp = connected_components(_graph(pairs, nf), directed=False)
    return _Prepared(points, topology, pairs, deformation, inc.tocsr(), shares.tocsr(), centroids,
                     _Stats(points), int(ncomp), comp.astype(np.int64), _diagonal(points))


def _seeds(prep: _Prepared, cells: int) -> np.ndarray:
    """About ``cells`` low-deformation seed faces spread over the surface (one per occupied voxel,
    the least deforming face of the voxel), plus one per mesh component that has none."""
    nf = prep.topology.face_count
    face_def = np.zeros(nf)
    if len(prep.pairs):
        np.maximum.at(face_def, prep.pairs[:, 0], prep.deformation)
        np.maximum.at(face_def, prep.pairs[:, 1], prep.deformation)
    c = prep.centroids
    lo = c.min(axis=0)
    span = max(float(np.ptp(c, axis=0).max()), 1e-300)
    cells = max(1, min(int(cells), nf))
    h = span / max(cells ** 0.5, 1.0)
    for _ in range(12):                                                    # a few secant-like steps
        vox = np.floor((c - lo) / h).astype(np.int64)
        n_occ = len(np.unique(vox, axis=0))
        if abs(n_occ - cells) <= 0.1 * cells:
            break
        h *= (n_occ / cells) ** 0.5
    vox = np.floor((c - lo) / h).astype(np.int64)
    _, vid = np.unique(vox, axis=0, return_inverse=True)
    vid = vid.reshape(-1)
    order = np.lexsort((np.arange(nf), face_def, vid))                     # by voxel, then deformation
    first = order[np.r_[True, vid[order][1:] != vid[order][:-1]]]
    seeds = set(first.tolist())
    have = np.zeros(prep.n_components, bool)
    have[prep.component[first]] = True
    if not have.all():
        order = np.lexsort((np.arange(nf), face_def, prep.component))
        firsts = order[np.r_[True, prep.component[order][1:] != prep.component[order][:-1]]]
        seeds.update(firsts[~have[prep.component[firsts]]].tolist())
    return np.array(sorted(seeds), dtype=np.int64)


def _grow_cells(prep: _Prepared, seeds: np.ndarray, contrast: float) -> np.ndarray:
    """Grow regions from the seeds (multi-source Dijkstra on the face graph, edge cost = centroid
    distance × (1 + contrast × deformation / mean deformation)): boundaries settle in deforming zones."""
    nf = prep.topology.face_count
    if len(prep.pairs) == 0:
        return np.arange(nf, dtype=np.int64)
    c = prep.centroids
    length = np.linalg.norm(c[prep.pairs[:, 0]] - c[prep.pairs[:, 1]], axis=1)
    mean_def = prep.deformation.mean()
    scale = 1.0 + contrast * prep.deformation / mean_def if mean_def > 0 else np.ones(len(length))
    w = length * scale + 1e-9 * prep.diagonal
    _, _, sources = dijkstra(_graph(prep.pairs, nf, w), directed=False, indices=seeds,
                             min_only=True, return_predecessors=True)
    cell = np.searchsorted(seeds, sources)
    return cell.astype(np.int64)


def _region_stats(prep: _Prepared, labels: np.ndarray, n: int) -> np.ndarray:
    """Moments of face regions (vertices shared between faces by 1/valence): (n, C)."""
    member = sp.csr_matrix((np.ones(len(labels)), (labels, np.arange(len(labels)))),
                           shape=(n, len(labels))) @ prep.shares
    return prep.stats.region(member)


def _agglomerate(prep: _Prepared, cell: np.ndarray, k_min: int, group: np.ndarray | None = None):
    """Greedily merge adjacent regions with the smallest increase of the rigid-fit error until
    k_min remain. Returns the merge list (a absorbs b) and the total error after each merge.
    With group (n,), only regions of the same group merge, and each group keeps two regions."""
    n = int(cell.max()) + 1
    stats = _region_stats(prep, cell, n)
    _, _, err = prep.stats.fit(stats, want_motion=False)
    adj = _label_adjacency(cell, prep.pairs)
    if group is not None:
        adj = adj[group[adj[:, 0]] == group[adj[:, 1]]]
        left = np.bincount(group).astype(np.int64)
    neighbours = [set() for _ in range(n)]
    for a, b in adj.tolist():
        neighbours[a].add(b)
        neighbours[b].add(a)
    version = np.zeros(n, np.int64)
    heap: list = []

    def push(a: int, others: list) -> None:
        if not others:
            return
        _, _, e = prep.stats.fit(stats[a][None] + stats[others], want_motion=False)
        for b, eu in zip(others, e.tolist()):
            lo_, hi_ = (a, b) if a < b else (b, a)
            heapq.heappush(heap, (eu - err[a] - err[b], lo_, hi_, version[lo_], version[hi_], eu))

    if len(adj):
        _, _, e = prep.stats.fit(stats[adj[:, 0]] + stats[adj[:, 1]], want_motion=False)
        heap = [(eu - err[a] - err[b], a, b, 0, 0, eu) for (a, b), eu in zip(adj.tolist(), e.tolist())]
        heapq.heapify(heap)
    total = float(err.sum())
    merges, totals = [], []
    alive = n
    while alive > k_min and heap:
        cost, a, b, va, vb, eu = heapq.heappop(heap)
        if version[a] != va or version[b] != vb:
            continue
        if group is not None:
            if left[group[a]] <= 2:
                continue
            left[group[a]] -= 1
        stats[a] += stats[b]
        total += eu - err[a] - err[b]
        err[a] = eu
        err[b] = 0.0
        version[a] += 1
        version[b] = -1 << 40                                               # dead
        for m in neighbours[b]:
            if m != a:
                neighbours[m].discard(b)
                neighbours[m].add(a)
        neighbours[a] |= neighbours[b]
        neighbours[a] -= {a, b}
        neighbours[b] = set()
        merges.append((a, b))
        totals.append(total)
        alive -= 1
        push(a, sorted(neighbours[a]))
    return n, merges, totals


def _labels_after(cell: np.ndarray, n: int, merges: list, steps: int) -> np.ndarray:
    parent = np.arange(n)
    for a, b in merges[:steps]:
        parent[b] = a
    for _ in range(64):                                                    # path compression
        nxt = parent[parent]
        if np.array_equal(nxt, parent):
            break
        parent = nxt
    _, labels = np.unique(parent[cell], return_inverse=True)
    return labels.reshape(-1).astype(np.int64)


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


def _refine(prep: _Prepared, labels: np.ndarray, k: int, iterations: int, smoothness: float) -> np.ndarray:
    """Alternate rigid fits per segment with moving boundary faces to the neighbouring segment whose
    motion explains them best (data term + smoothness per differing neighbour), keeping segments connected."""
    nf = prep.topology.face_count
    adj = _graph(prep.pairs, nf)
    degree = np.asarray(adj.sum(axis=1)).reshape(-1)
    # smoothness: a differing neighbour costs as much as a misfit of `smoothness` × diagonal at one
    # vertex in every frame
    lam = prep.stats.frames * (smoothness * prep.diagonal) ** 2
    rows = np.arange(nf)
    nv = prep.topology.vertex_count
    vlab = _vertex_labels(prep, labels, k)
    seg_stats = prep.stats.region(sp.csr_matrix((np.ones(nv), (vlab, np.arange(nv))), shape=(k, nv)))
    for _ in range(int(iterations)):
        onehot = sp.csr_matrix((np.ones(nf), (rows, labels)), shape=(nf, k))
        rot, trans, _ = prep.stats.fit(seg_stats)
        near = (adj @ onehot).toarray()                                    # neighbours per label
        # only faces on a boundary can move: their costs, from the costs of their vertices
        band = np.flatnonzero((near > 0).sum(axis=1) - (near[rows, labels] > 0) > 0)
        if band.size == 0:
            break
        sub = prep.shares[band]
        bv = np.flatnonzero(np.asarray(abs(sub).sum(axis=0)).reshape(-1) > 0)
        vcost = np.zeros((nv, k))
        vcost[bv] = prep.stats.vertex_costs(rot, trans, bv)
        nb, own = near[band], labels[band]
        brow = np.arange(band.size)
        total = sub @ vcost + lam * (degree[band, None] - nb)
        allowed = nb > 0
        allowed[brow, own] = True
        total[~allowed] = np.inf
        pick = np.argmin(total, axis=1)
        better = total[brow, pick] < total[brow, own] - 1e-12 * (1.0 + np.abs(total[brow, own]))
        new = labels.copy()
        new[band] = np.where(better, pick, own)
        gone = np.bincount(new, minlength=k) == 0
        if gone.any():
            new = np.where(gone[labels], labels, new)
        new = _make_connected(new, prep.pairs, k)
        if np.array_equal(new, labels):
            break
        labels = new
        new_vlab = _vertex_labels(prep, labels, k)
        moved = np.flatnonzero(new_vlab != vlab)                           # update the moments
        if moved.size:
            sign = sp.csr_matrix((np.r_[np.ones(moved.size), -np.ones(moved.size)],
                                  (np.r_[new_vlab[moved], vlab[moved]],
                                   np.r_[np.arange(moved.size), np.arange(moved.size)])),
                                 shape=(k, moved.size))
            seg_stats = seg_stats + np.asarray(sign @ prep.stats.rows(moved))
        vlab = new_vlab
    return labels


def _vertex_labels(prep: _Prepared, labels: np.ndarray, k: int) -> np.ndarray:
    """Each vertex takes the label of most of its faces (ties: lowest label): (V,) int64."""
    nf = len(labels)
    onehot = sp.csr_matrix((np.ones(nf), (np.arange(nf), labels)), shape=(nf, k))
    return (prep.incidence.T @ onehot).toarray().argmax(axis=1)


def _hard_error(prep: _Prepared, labels: np.ndarray, k: int) -> float:
    """The project's residual numerator: summed squared rigid misfit with vertices labelled by
    majority of their faces."""
    nv = prep.topology.vertex_count
    vlab = _vertex_labels(prep, labels, k)
    member = sp.csr_matrix((np.ones(nv), (vlab, np.arange(nv))), shape=(k, nv))
    return float(prep.stats.fit(prep.stats.region(member), want_motion=False)[2].sum())


def _split_merge(prep: _Prepared, labels: np.ndarray, k: int, cell: np.ndarray, rounds: int,
                 iterations: int, smoothness: float, attempts: int = 1) -> np.ndarray:
    """Fix the allocation of segments: when splitting the segment that gains most from a split
    (its cells regrouped into two by the same rigid merging) saves more than merging the cheapest
    adjacent pair costs, do both, refine, and keep the result if the residual dropped."""
    best = _hard_error(prep, labels, k)
    for _ in range(int(rounds)):
        if k < 2:
            break
        _, atom = _components_within_labels(cell * k + labels, prep.pairs)
        n_atoms = int(atom.max()) + 1
        atom_seg = np.zeros(n_atoms, np.int64)
        atom_seg[atom] = labels
        n, merges, _ = _agglomerate(prep, atom, 1, group=atom_seg)
        part = _labels_after(atom, n, merges, len(merges))                 # ≤ 2 parts per segment
        n_part = int(part.max()) + 1
        part_seg = np.zeros(n_part, np.int64)
        part_seg[part] = labels
        _, _, part_err = prep.stats.fit(_region_stats(prep, part, n_part), want_motion=False)
        seg_stats = _region_stats(prep, labels, k)
        _, _, seg_err = prep.stats.fit(seg_stats, want_motion=False)
        gain = seg_err - np.bincount(part_seg, weights=part_err, minlength=k)
        gain[np.bincount(part_seg, minlength=k) < 2] = -np.inf
        adj = _label_adjacency(labels, prep.pairs)
        if len(adj) == 0:
            break
        _, _, union = prep.stats.fit(seg_stats[adj[:, 0]] + seg_stats[adj[:, 1]], want_motion=False)
        cost = union - seg_err[adj[:, 0]] - seg_err[adj[:, 1]]
        # candidate moves (split s, merge a+b with s not in {a, b}) by predicted saving, best first
        moves = []
        for s_split in np.argsort(-gain)[:attempts]:
            ok = (adj[:, 0] != s_split) & (adj[:, 1] != s_split)
            if ok.any() and np.isfinite(gain[s_split]):
                m = int(np.flatnonzero(ok)[np.argmin(cost[ok])])
                if gain[s_split] > cost[m]:
                    moves.append((int(s_split), m))
        improved = False
        for s_split, m in moves[:attempts]:
            a, b = adj[m]
            trial = labels.copy()
            trial[labels == b] = a
            parts = np.unique(part[labels == s_split])
            trial[(labels == s_split) & (part == parts[1])] = b
            trial = _refine(prep, _make_connected(trial, prep.pairs, k), k, iterations, smoothness)
            err = _hard_error(prep, trial, k)
            if err < best:
                best, labels, improved = err, trial, True
                break
        if not improved:
            break
    return labels


def _canonical(labels: np.ndarray) -> np.ndarray:
    """Relabel 0..K-1 by decreasing face count, ties by lowest face index."""
    k = int(labels.max()) + 1
    counts = np.bincount(labels, minlength=k)
    first = np.full(k, len(labels))
    np.minimum.at(first, labels, np.arange(len(labels)))
    present = np.flatnonzero(counts > 0)
    order = present[np.lexsort((first[present], -counts[present]))]
    remap = np.full(k, -1, np.int64)
    remap[order] = np.arange(len(order))
    return remap[labels]


def _knee(curve: np.ndarray, lo: int, kmax: int, knee: float, lookahead: int) -> int:
    """Smallest K in lo..kmax after which each of the next `lookahead` extra segments lowers the
    residual curve (curve[K-1] = residual with K segments) by less than the fraction `knee`."""
    for kk in range(lo, kmax + 1):
        here = curve[kk - 1]
        if not np.isfinite(here):
            continue
        if here <= 0:
            return kk
        nxt = curve[kk:min(kk + lookahead, len(curve))]
        prev = curve[kk - 1:kk - 1 + len(nxt)]
        if np.all(nxt >= (1.0 - knee) * prev):
            return kk
    return kmax


@register_method("lee2006")
def _lee2006(points: np.ndarray, topology: _mesh.Topology, k: int | None, *,
             tolerance: float = 1e-4, knee: float = 0.05, lookahead: int = 3,
             max_segments: int = 40, cells: int = 400,
             contrast: float = 4.0, edge_weight: float = 1.0, iterations: int = 12,
             smoothness: float = 0.002, swaps: int = 8, **unknown) -> Segmentation:
    """Lee-Wang-Chen segmentation with rigid-fit merging and refinement.

    Automatic K (k=None): the smallest K, from the number of mesh pieces up to max_segments, where
    either the motion is explained, i.e. the refined rigid-fit residual (rigid.rigid_fit_residual)
    is at most `tolerance` (fraction of the bounding-box diagonal), or more segments stop paying:
    on the rigid-merge hierarchy's residual-versus-K curve, each of the next `lookahead` extra
    segments lowers the residual by less than the fraction `knee` (the knee of the curve).
    tolerance: default 1e-4 (0.01 % of the diagonal)
    knee, lookahead: default 0.05 (5 %) and 3
    cells: about how many regions are grown from low-deformation seeds before merging
    contrast: how strongly deformation repels region growth (edge cost factor 1 + contrast·d/mean d)
    edge_weight: weight of the edge-length-ratio change against the dihedral-angle change (radians)
    iterations: refinement rounds (fit, reassign, reconnect)
    smoothness: boundary smoothness, as a misfit distance (fraction of the diagonal) per differing
        neighbour; 0 disables it
    swaps: at most this many split-one/merge-two moves that fix how segments are allocated
    """
    _warn_unknown("lee2006", unknown)
    prep = _prepare(points, topology, edge_weight)
    nf = topology.face_count
    if k is not None and k < prep.n_components:
        raise SegmentationError(f"asked for {k} segments but the mesh has {prep.n_components} separate "
                                "pieces and every segment must be connected")
    want = k if k is not None else max(int(max_segments), prep.n_components)
    cells = min(nf, max(int(cells), 4 * want))
    seeds = _seeds(prep, cells)
    cell = _grow_cells(prep, seeds, contrast)
    if k is not None and k > int(cell.max()) + 1:                          # every face its own cell
        cell = _grow_cells(prep, np.arange(nf), contrast)
    n, merges, totals = _agglomerate(prep, cell, prep.n_components)
    # residual of the hierarchy at K = n - steps
    fv = points.shape[0] * points.shape[1]
    curve = np.full(n, np.nan)
    _, _, err0 = prep.stats.fit(prep.stats.region(
        sp.csr_matrix((np.ones(nf), (cell, np.arange(nf))), shape=(n, nf)) @ prep.shares), want_motion=False)
    curve[n - 1] = err0.sum()
    for s, t in enumerate(totals, start=1):
        curve[n - 1 - s] = t
    curve = np.sqrt(np.maximum(curve, 0.0) / fv) / prep.diagonal

    def solve(kk: int) -> tuple[np.ndarray, float]:
        lab = _labels_after(cell, n, merges, n - kk)
        lab = _refine(prep, lab, kk, iterations, smoothness)
        return lab, np.sqrt(_hard_error(prep, lab, kk) / fv) / prep.diagonal

    if k is None:
        selection = "automatic"
        lo = prep.n_components
        hi = _knee(curve, lo, min(max(int(max_segments), lo), n), knee, lookahead)
        tried = {hi: solve(hi)}
        if tried[hi][1] > tolerance:                                      # floor not reached: the knee
            lo = hi
        while lo < hi:                                                    # smallest K within tolerance
            mid = (lo + hi) // 2
            tried[mid] = solve(mid)
            if tried[mid][1] <= tolerance:
                hi = mid
            else:
                lo = mid + 1
        k = hi
        labels = tried[k][0]
    else:
        selection = "explicit"
        labels = solve(k)[0]
    labels = _split_merge(prep, labels, k, cell, swaps, iterations, smoothness)
    return _finish(points, topology, _canonical(labels), "lee2006", selection, curve, prep.pairs, prep.stats)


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


# --------------------------------------------------------------------------------------------------
# segment correspondence


def _segment_motion(points: np.ndarray, topology: _mesh.Topology, seg) -> tuple[np.ndarray, np.ndarray]:
    labels = seg.face_labels if isinstance(seg, Segmentation) else np.asarray(seg, dtype=np.int64)
    k = int(labels.max()) + 1
    tri_labels = topology.triangle_labels_from_faces(labels)
    vlab = _rigid.vertex_labels_from_triangles(topology.triangles, tri_labels, topology.vertex_count)
    fits = _rigid.fit_groups(points[0], points, vlab, k, residuals=False)
    rel = fits.rotations @ np.swapaxes(fits.rotations[:1], -1, -2)         # R_t R_0^T: (F, K, 3, 3)
    lo, hi = points[0].min(axis=0).astype(np.float64), points[0].max(axis=0).astype(np.float64)
    span = np.where(hi - lo > 0, hi - lo, 1.0)
    cen = (fits.reference_centroids - lo) / span                           # normalised, in [0, 1]
    return rel, cen


def match_segments(source_points: np.ndarray, source_topology: _mesh.Topology, source_seg,
                   target_points: np.ndarray, target_topology: _mesh.Topology, target_seg,
                   position_weight: float = 0.1) -> SegmentMatch:
    """Match every target segment to a source segment by the similarity of their rigid rotations.

    source_points: (F, Vs, 3), target_points: (F, Vt, 3) float64, the same F (the target comes from
    transfer of the same source); *_seg: a Segmentation or (faces,) face labels.
    Cost[j, i] = mean over frames of the geodesic angle between target segment j's and source
    segment i's relative rotations R_t R_0^T (per-frame Kabsch fits; rotations survive deformation
    transfer, sizes do not) + position_weight × distance of their first-frame centroids normalised
    by each mesh's bounding box (a tie-breaker for segments that barely rotate).
    Equal counts: one-to-one (linear_sum_assignment). Fewer targets: each gets a distinct source.
    More targets: Ks of them are matched one-to-one, each remaining target takes its cheapest source.
    """
    sp_, tp = np.asarray(source_points), np.asarray(target_points)        # float32 or float64, not copied
    if sp_.ndim != 3 or tp.ndim != 3:
        raise SegmentationError("source and target points must be (frames, vertices, 3)")
    if sp_.shape[0] != tp.shape[0]:
        raise SegmentationError(f"source has {sp_.shape[0]} frames but target has {tp.shape[0]}; "
                                "segment matching needs the same frames")
    rs, cs = _segment_motion(sp_, source_topology, source_seg)
    rt, ct = _segment_motion(tp, target_topology, target_seg)
    tr = np.einsum("ftij,fsij->fts", rt, rs)                               # trace(Rt^T Rs)
    angle = np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0)).mean(axis=0)  # (Kt, Ks)
    cost = angle + float(position_weight) * np.linalg.norm(ct[:, None] - cs[None], axis=2)
    kt, ks = cost.shape
    rows, cols = linear_sum_assignment(cost)
    t2s = np.full(kt, -1, np.int64)
    t2s[rows] = cols
    if kt == ks:
        rule = "one-to-one"
    elif kt < ks:
        rule = "injective"
    else:
        rule = "one-to-one+cheapest"
        rest = t2s < 0
        t2s[rest] = np.argmin(cost[rest], axis=1)
    return SegmentMatch(t2s, cost, rule, float(cost[np.arange(kt), t2s].sum()))


# --------------------------------------------------------------------------------------------------
# one segmentation for both bodies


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


def box_positions(points: np.ndarray, com: np.ndarray) -> np.ndarray:
    """Each segment's mean COM in its body's box: (S, 3) in [0, 1]³.

    points: (F, V, 3) the body; com: (F, S, 3) its segment COMs. Every frame's COMs are placed
    in that frame's bounding box of the body (so a travelling body is measured in its own box),
    then averaged over the frames.
    """
    p = np.asarray(points)
    lo, hi = p.min(axis=1).astype(np.float64), p.max(axis=1).astype(np.float64)   # (F, 3)
    span = np.where(hi - lo > 0, hi - lo, 1.0)
    return ((np.asarray(com) - lo[:, None]) / span[:, None]).mean(axis=0)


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

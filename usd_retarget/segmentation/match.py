"""Matching target segments to source segments: SegmentMatch, match_segments (by the segments' per-frame rigid rotations) and box_positions."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from ..geometry import mesh as _mesh
from ..geometry import rigid as _rigid
from ..errors import SegmentationError
from .partition import Segmentation

__all__ = ["SegmentMatch", "match_segments"]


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

"""Batched rigid fits (Kabsch/SVD) of labelled point groups across frames."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp


@dataclass(frozen=True)
class RigidFits:
    """Best rigid motion of each group from the reference pose to each frame.

    rotations: (frames, groups, 3, 3) float64, column-vector convention: q ≈ R @ p + t
    translations: (frames, groups, 3) float64
    reference_centroids: (groups, 3) float64, weighted centroid of each group in the reference
    residual_sq: (frames, groups) float64, weighted sum of squared fit residuals
    weight_sum: (groups,) float64
    """

    rotations: np.ndarray
    translations: np.ndarray
    reference_centroids: np.ndarray
    residual_sq: np.ndarray
    weight_sum: np.ndarray

    def apply(self, points: np.ndarray, labels: np.ndarray) -> np.ndarray:
        """Move reference points (n, 3) with their group's fit: returns (frames, n, 3)."""
        r = self.rotations[:, labels]            # (F, n, 3, 3)
        return np.einsum("fnij,nj->fni", r, points) + self.translations[:, labels]

    def transform_points(self, points: np.ndarray) -> np.ndarray:
        """Move one reference point per group (groups, 3) through every frame: (frames, groups, 3)."""
        return np.einsum("fgij,gj->fgi", self.rotations, points) + self.translations


#: the largest temporary (in float64 elements) fit_groups makes per block of frames
BLOCK_ELEMENTS = 1 << 23


def fit_groups(reference: np.ndarray, frames: np.ndarray, labels: np.ndarray,
               groups: int | None = None, weights: np.ndarray | None = None,
               block_elements: int = BLOCK_ELEMENTS, residuals: bool = True,
               points: np.ndarray | None = None) -> RigidFits:
    """Fit one rigid motion per labelled group, for every frame at once.

    reference: (n, 3) float64 reference positions
    frames: (F, n, 3) positions per frame (float32 or float64; not copied); with points (n,), the
        reference points' columns in frames (F, V, 3), so that a vertex fitted in several groups
        (a skinned vertex, once per influence) is not gathered into a copy of the frames
    labels: (n,) int group of each point, 0 <= label < groups
    weights: (n,) optional non-negative point weights (default 1)
    Groups with no points get the identity.

    Memory: nothing of size (n, F, 3, 3). The cross-covariance of group g is
    Σ w_n p_n x_n(t)ᵀ with p the reference centred on its group's weighted centroid (so the
    frame centroid drops out), one sparse (groups, n) @ (n, frames) product per coordinate pair;
    the residuals are summed over blocks of frames of at most block_elements values.
    residuals: False skips them (residual_sq is then NaN): the motions alone cost about half.
    """
    reference = np.asarray(reference, dtype=np.float64)
    frames = np.asarray(frames)
    if frames.ndim == 2:
        frames = frames[None]
    labels = np.asarray(labels, dtype=np.int64)
    g = int(labels.max()) + 1 if groups is None else int(groups)
    w = np.ones(len(labels)) if weights is None else np.asarray(weights, dtype=np.float64)
    n_frames = frames.shape[0]

    n = len(labels)
    cols = np.arange(n) if points is None else np.asarray(points, dtype=np.int64)
    width = n if points is None else frames.shape[1]
    # indicator (groups, points) with the point weights: sums per group are one sparse matmul;
    # member sums over the frames' columns
    per_point = sp.csr_matrix((w, (labels, np.arange(n))), shape=(g, n))
    member = per_point if points is None else sp.csr_matrix((w, (labels, cols)), shape=(g, width))
    wsum = np.asarray(per_point.sum(axis=1)).reshape(-1)
    safe = np.where(wsum > 0, wsum, 1.0)
    ref_c = (per_point @ reference) / safe[:, None]                            # (g, 3)
    p = reference - ref_c[labels]                                              # (n, 3), Σ_g w p = 0
    cur_c = np.empty((n_frames, g, 3))
    cov = np.empty((n_frames, g, 3, 3))
    if points is None:                                                         # (g, n) each
        weighted = [member @ sp.diags(p[:, a]) for a in range(3)]
    else:
        weighted = [sp.csr_matrix((w * p[:, a], (labels, cols)), shape=(g, width)) for a in range(3)]
    step = max(1, int(block_elements) // max(width, 1))
    for lo in range(0, n_frames, step):                                        # blocks of frames
        hi = min(lo + step, n_frames)
        for b in range(3):
            xb = np.ascontiguousarray(frames[lo:hi, :, b].T, dtype=np.float64)  # (n, frames in block)
            cur_c[lo:hi, :, b] = (member @ xb).T / safe[None, :]
            for a in range(3):
                cov[lo:hi, :, a, b] = (weighted[a] @ xb).T                     # Σ w p_a x_b
    u, _, vt = np.linalg.svd(cov)
    d = np.sign(np.linalg.det(u @ vt))
    d = np.where(d == 0, 1.0, d)
    fix = np.ones(cov.shape[:-1])
    fix[..., 2] = d
    rot = np.swapaxes(vt, -1, -2) @ (fix[..., :, None] * np.swapaxes(u, -1, -2))  # V diag U^T
    rot[:, wsum <= 0] = np.eye(3)
    trans = cur_c - np.einsum("fgij,gj->fgi", rot, ref_c)

    residual_sq = np.full((n_frames, g), np.nan)
    step = max(1, int(block_elements) // max(9 * n, 1))
    for lo in range(0, n_frames if residuals else 0, step):
        hi = min(lo + step, n_frames)
        moved = np.einsum("fnij,nj->fni", rot[lo:hi, labels], reference) + trans[lo:hi, labels]
        res = ((moved - frames[lo:hi][:, cols]) ** 2).sum(axis=2)             # (b, n)
        residual_sq[lo:hi] = np.asarray(per_point @ res.T).T
    return RigidFits(rot, trans, ref_c, residual_sq, wsum)


def vertex_labels_from_triangles(triangles: np.ndarray, triangle_labels: np.ndarray,
                                 vertex_count: int) -> np.ndarray:
    """Each vertex takes the label of most of its triangles: (vertices,) int64.

    Vertices used by no triangle get label 0.
    """
    tri = np.asarray(triangles, dtype=np.int64)
    lab = np.repeat(np.asarray(triangle_labels, dtype=np.int64), 3)
    k = int(lab.max()) + 1 if lab.size else 1
    votes = sp.coo_matrix((np.ones(lab.size), (tri.reshape(-1), lab)), shape=(vertex_count, k)).toarray()
    return votes.argmax(axis=1).astype(np.int64)


def rigid_fit_residual(points: np.ndarray, triangles: np.ndarray, triangle_labels: np.ndarray) -> float:
    """The project's rigid-fit residual of a segmentation, as a fraction of the bounding-box diagonal.

    Each vertex belongs to the segment of most of its triangles; each segment's first-frame
    vertices are fitted rigidly (Kabsch) onto every frame; the RMS over all vertices and frames
    is divided by the diagonal of the bounding box over all frames.
    points: (F, V, 3) float32 or float64 (not copied)
    """
    points = np.asarray(points)
    vlab = vertex_labels_from_triangles(triangles, triangle_labels, points.shape[1])
    fits = fit_groups(points[0], points, vlab)
    rms = np.sqrt(fits.residual_sq.sum() / (points.shape[0] * points.shape[1]))
    flat = points.reshape(-1, 3)
    diag = float(np.linalg.norm(flat.max(axis=0).astype(np.float64) - flat.min(axis=0)))
    return float(rms / diag) if diag > 0 else 0.0

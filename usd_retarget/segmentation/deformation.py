"""The Lee-Wang-Chen deformation measure: how much each pair of adjacent triangles deforms over the frames (dihedral angle and edge length)."""

from __future__ import annotations

import numpy as np

__all__ = ["deformation_measure"]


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

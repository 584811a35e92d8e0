"""Rigid fits from additive per-vertex moments (_Stats: the fits of rigid.fit_groups, but regions can be summed, merged and refitted) and the closed-form Kabsch error."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp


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

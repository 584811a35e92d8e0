"""Deformation gradients of triangle meshes (the fourth-vertex construction), the sparse matrix that makes them from the vertices, and the factorisation of its SPD systems.

Fourth-vertex construction: for a triangle (v1, v2, v3), v4 = v1 + (e1 × e2) / sqrt(|e1 × e2|)
with e1 = v2 - v1, e2 = v3 - v1, and V = [e1, e2, v4 - v1] (columns).  The deformation gradient
from a rest triangle V to a deformed one Ṽ is T = Ṽ V⁻¹, linear in the deformed vertices.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla


def fourth_vertices(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """v4 = v1 + (e1 × e2)/sqrt(|e1 × e2|) for points (..., V, 3): returns (..., T, 3)."""
    p = np.asarray(points, dtype=np.float64)
    v1 = p[..., triangles[:, 0], :]
    n = np.cross(p[..., triangles[:, 1], :] - v1, p[..., triangles[:, 2], :] - v1)
    length = np.linalg.norm(n, axis=-1, keepdims=True)
    return v1 + n / np.sqrt(np.maximum(length, 1e-300))


def _frames(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """[e1, e2, v4 - v1] as columns for points (..., V, 3): (..., T, 3, 3)."""
    p = np.asarray(points, dtype=np.float64)
    v1 = p[..., triangles[:, 0], :]
    e1 = p[..., triangles[:, 1], :] - v1
    e2 = p[..., triangles[:, 2], :] - v1
    n = np.cross(e1, e2)
    e3 = n / np.sqrt(np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-300))
    return np.stack([e1, e2, e3], axis=-1)


def _inverse_frames(points: np.ndarray, triangles: np.ndarray) -> tuple[np.ndarray, int]:
    """V⁻¹ per rest triangle (T, 3, 3); degenerate triangles get a pseudo-inverse. Also their count."""
    v = _frames(points, triangles)
    det = np.linalg.det(v)
    scale = np.einsum("tij,tij->t", v, v) ** 1.5
    bad = ~(np.abs(det) > 1e-12 * np.maximum(scale, 1e-300))
    vinv = np.empty_like(v)
    vinv[~bad] = np.linalg.inv(v[~bad])
    if bad.any():
        vinv[bad] = np.linalg.pinv(v[bad])
    return vinv, int(bad.sum())


def deformation_gradients(rest_points: np.ndarray, points: np.ndarray, triangles: np.ndarray,
                          rest_inverse: np.ndarray | None = None) -> np.ndarray:
    """T = Ṽ V⁻¹ per triangle from rest (V, 3) to points (..., V, 3): returns (..., T, 3, 3)."""
    if rest_inverse is None:
        rest_inverse, _ = _inverse_frames(rest_points, triangles)
    return _frames(points, triangles) @ rest_inverse


def deformation_matrix(rest_points: np.ndarray, triangles: np.ndarray,
                       rest_inverse: np.ndarray | None = None) -> sp.csr_matrix:
    """Sparse A (3T, V + T) with A @ X = stacked Tᵀ for unknowns X (V + T, 3).

    X holds the deformed vertices then one fourth vertex per triangle; row 3t + j of A @ X is
    row j of T_tᵀ (that is column j of T_t), T_t = Ṽ_t V_t⁻¹ with Ṽ_t = [x2-x1, x3-x1, x4-x1].
    """
    tri = np.asarray(triangles, dtype=np.int64)
    n_tri, n_vert = len(tri), len(rest_points)
    if rest_inverse is None:
        rest_inverse, _ = _inverse_frames(rest_points, tri)
    # row (t, j): coefficient of x_{k+1} is Vinv[t, k, j]; of x1 minus their sum
    coef = np.concatenate([-rest_inverse.sum(axis=1)[:, None, :], rest_inverse], axis=1)  # (T,4,3)
    cols4 = np.concatenate([tri, (n_vert + np.arange(n_tri))[:, None]], axis=1)          # (T,4)
    rows = (3 * np.arange(n_tri)[:, None, None] + np.arange(3)[None, None, :])            # (T,1,3)
    rows = np.broadcast_to(rows, (n_tri, 4, 3))
    cols = np.broadcast_to(cols4[:, :, None], (n_tri, 4, 3))
    return sp.csr_matrix((coef.ravel(), (rows.ravel(), cols.ravel())),
                         shape=(3 * n_tri, n_vert + n_tri))


def _factor_spd(matrix: sp.spmatrix):
    """Sparse LU of a symmetric positive definite matrix without pivoting (keeps the fill low)."""
    return spla.splu(sp.csc_matrix(matrix), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                     options={"SymmetricMode": True})


__all__ = ["deformation_gradients", "deformation_matrix", "fourth_vertices"]

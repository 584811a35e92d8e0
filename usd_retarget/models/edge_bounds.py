"""The articulated model's joint-change bounds from its skin: how far each joint may turn before the
skinned mesh's edges change by more than a budget, to first order (edge_sensitivity,
joint_change_bounds; articulated.build takes them as max_joint_change), and the same for each
leg's strain (strain_bounds; build's max_stretch)."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from .skeleton import Skeleton

__all__ = ["edge_sensitivity", "joint_change_bounds", "strain_bounds"]

#: the strain the sensitivities of strain_bounds are differenced at
STRAIN_STEP = 1e-4


def edge_sensitivity(skeleton: Skeleton, points: np.ndarray, weights, triangles: np.ndarray,
                     joints: np.ndarray, block_elements: int = 1 << 22):
    """How much each joint's rotation change stretches the skinned mesh, to first order.

    points: (F, V, 3) the mesh skin moves (metres, world); weights: (V, S) sparse blend weights
    (rows summing to 1); triangles (T, 3); joints: (F, J, 3) the world joint positions of the
    same motion (the initial articulated motion's). A small rotation change δ of joint j turns
    every segment below it about the joint, o_j, so skin moves a vertex by W_j(x) δ × (x − o_j),
    W_j the weight of those segments. An edge e = x_b − x_a then changes length by
    ê·Δe = (W_j(b) − W_j(a)) δ·((x_a − o_j) × ê): nothing inside a segment or where both ends
    carry the same weight, and the most across a blend band where the edge is short in that frame
    (relative to the edge, as the report's edge change is). Returns (joint (K,), edge (K,) the
    band edge's index, kappa (K,)): for each (edge, joint) pair that a joint's change can
    stretch, the largest over frames of |ΔW_j| |(x_a − o_j) × e| / ℓ²: the
    relative length change per radian. Edges of zero length in a frame are skipped there (as the
    report's measure skips them).
    """
    from ..geometry.mesh import unique_edges

    p = np.asarray(points)
    o = np.asarray(joints, dtype=np.float64)
    edges, _ = unique_edges(triangles)
    below = sp.csr_matrix(weights) @ sp.csr_matrix(skeleton.below)
    dw = (below[edges[:, 1]] - below[edges[:, 0]]).tocoo()                     # (E, J): ΔW_j per edge
    keep = np.abs(dw.data) > 1e-12
    rows, joint, delta = dw.row[keep], dw.col[keep], np.abs(dw.data[keep])
    band, edge = np.unique(rows, return_inverse=True)
    a, b = edges[band[edge], 0], edges[band[edge], 1]
    kappa = np.zeros(joint.size)
    step = max(1, int(block_elements) // max(6 * joint.size, 1))
    for lo in range(0, p.shape[0], step):                                      # frame blocks
        xa = np.asarray(p[lo:lo + step, a], dtype=np.float64)
        e = np.asarray(p[lo:lo + step, b], dtype=np.float64) - xa
        length2 = np.einsum("fki,fki->fk", e, e)
        arm = np.linalg.norm(np.cross(xa - o[lo:lo + step, joint], e), axis=-1)
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.where(length2 > 0, arm / length2, 0.0)
        kappa = np.maximum(kappa, ratio.max(axis=0, initial=0.0))
    return joint, edge, delta * kappa


def joint_change_bounds(sensitivity, joints: int, budget: float, cap: float = np.inf) -> np.ndarray:
    """Per-joint bounds b (J,) rad on the rotation-vector components' change, so that the skinned
    mesh's edges change by at most `budget` (relative) to first order (edge_sensitivity).

    A joint whose components each move by at most b_j turns by |δ_j| ≤ √3 b_j; an edge's change is
    at most Σ_j √3 b_j κ_j,e over the joints that reach it. Each joint first takes the bound its own
    worst edge allows, b_j = min(cap, budget / (√3 max_e κ_j,e)); where several joints reach one
    edge (a junction of bands), every bound is scaled down until the sums keep the budget too.
    """
    joint, edge, kappa = sensitivity
    worst = np.zeros(joints)
    np.maximum.at(worst, joint, kappa)
    root3 = np.sqrt(3.0)
    with np.errstate(divide="ignore"):
        bound = np.minimum(float(cap), np.where(worst > 0, budget / (root3 * worst), np.inf))
    if edge.size:
        total = np.bincount(edge, weights=np.where(kappa > 0, root3 * bound[joint] * kappa, 0.0))
        largest = float(total.max())
        if largest > budget:
            bound = bound * (budget / largest)
    return bound


def strain_bounds(skeleton: Skeleton, stretch, pivot: np.ndarray, reference_coms: np.ndarray, q0: np.ndarray,
                  points: np.ndarray, weights, triangles: np.ndarray, before: tuple, path: np.ndarray,
                  budget: float, cap: float) -> np.ndarray:
    """Per-leg bounds (K,) on the strains (skeleton.Stretch) so that the skinned mesh's edges change by
    at most `budget` (relative) to first order, and never beyond `cap`.

    The mesh is skinned (geometry.deformation.skin) at the initial joints (q0 (F, 6 + 3J), the
    initial motion `before` about `path` (F, 3) m) with one leg strained by STRAIN_STEP, over the
    vertices its segments' blend weights reach and their neighbours (the rest do not move); each
    edge's relative length change per unit strain is (e · Δe) / |e|² in every frame (points (F, V, 3)
    m, world), and the leg's bound is budget over the largest. Inside a leg a strain changes an
    edge by at most its own size; the largest come where the leg's segments are bent away from the
    reference pose (each carries the stretch along its own turn) and across the band to its parent.
    """
    from ..geometry.deformation import skin
    from ..geometry.mesh import unique_edges
    from .skeleton import pose

    bounds = np.full(stretch.count, float(cap))
    if not np.isfinite(budget) or not stretch.count:
        return bounds
    w = sp.csr_matrix(weights)
    edges, _ = unique_edges(triangles)
    f = q0.shape[0]
    base = np.concatenate([np.asarray(q0, np.float64), np.zeros((f, stretch.count))], axis=1)
    jc = 6 + 3 * skeleton.joint_count
    for k in range(stretch.count):                            # a loop over the legs (four or so)
        members = np.flatnonzero(stretch.slot == k)
        reached = np.asarray(abs(w[:, members]).sum(axis=1)).ravel() > 0
        e = edges[reached[edges[:, 0]] | reached[edges[:, 1]]]
        if not e.size:
            continue
        verts = np.unique(e)
        local = np.searchsorted(verts, e)
        q = base.copy()
        q[:, jc + k] = STRAIN_STEP
        at = pose(skeleton, pivot, reference_coms, q, stretch)
        x = np.asarray(points[:, verts], dtype=np.float64)
        d = (skin(x, w[verts], before, (at[5], at[6]), path, path) - x) / STRAIN_STEP     # (F, n, 3) per unit
        ev = x[:, local[:, 1]] - x[:, local[:, 0]]
        de = d[:, local[:, 1]] - d[:, local[:, 0]]
        length2 = np.einsum("fki,fki->fk", ev, ev)
        with np.errstate(divide="ignore", invalid="ignore"):
            rate = np.where(length2 > 0, np.abs(np.einsum("fki,fki->fk", ev, de)) / length2, 0.0)
        worst = float(rate.max(initial=0.0))
        if worst > 0:
            bounds[k] = min(float(cap), budget / worst)
    return bounds

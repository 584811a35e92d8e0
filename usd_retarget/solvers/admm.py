"""The momentum problem by operator splitting (ADMM) with one structured factorisation.

The variables are the spline's control points c (F, S, 3) (kinematics.SplineBasis: x = B c,
v = B1 c). J is a quadratic whose Hessian is a sum of two Kronecker products,

    H = 2 (B1ᵀB1 ⊗ K + BᵀB ⊗ Λ) ⊗ I₃,   K = m mᵀ + diag(c w m²),  Λ = diag(λ),

(plus the between term's 2 EᵀE ⊗ β K, models.momentum: taken exactly, as the kron terms below are),

and every constraint acts on velocities (B1 ⊗ I) or on adjacent-pair differences of positions
(B ⊗ Inc) item by item: a ball ‖y − a‖ ≤ r, optionally cut by a half-space uᵀy ≥ r_min (the
convex restriction of a lower bound at the current iterate, as in usd_retarget.convex). ADMM
splits y = A c from c:

    c ← (H + ρ AᵀA)⁻¹ (g + ρ Aᵀ(y − w)),   y ← Π(A c + w),   w ← w + A c − y.

H + ρ AᵀA = B1ᵀB1 ⊗ G1 + BᵀB ⊗ G0 with S × S matrices G1, G0, so one generalised symmetric
eigenproblem G1 W = G0 W diag(β) turns it into S independent banded F × F systems
β_s B1ᵀB1 + BᵀB, factorised once (one sparse LU of their block diagonal). A step costs two
(F·3, S) @ (S, S) products, one banded solve and the projections: linear in frames, and no
general sparse factorisation whose fill grows with frames × segments (the cone solver's cost,
usd_retarget.convex). ρ is balanced between the primal and dual residuals every few dozen steps
(then the factorisation is redone: one S × S eigenproblem and S banded LUs).

Extra blocks (problem.extra, problem.extra_terms: the ground's): a least-squares term that is a
time operator times a weighted sum over segments goes into the structured factorisation exactly
(_factor). Any other block is taken exactly too, but then the matrix loses the Kronecker form and
is factored directly (_direct_factor): per axis, in (frame, segment) order, where every block is
local in time and the matrix a band: still linear in frames, and refactored only when ρ changes.
(Until session 13 such blocks were linearised, with τ ≥ ρ λ_max(ÂᵀÂ) in the position metric in
place of ρ ÂᵀÂ: on the ground's vertex rows the splitting then crept and did not settle in 10 000
steps, and a 480-frame shot went on to the cone solver: 807 s, docs/scale.md.)

The lower bounds (speed_min, and length_min when the length band is used) are restricted at the
current iterate and the splitting is re-run from its last state until the restriction stops
changing J (the convex-concave procedure); the rounds before J settles between rounds stop at
looser tolerances (LOOSE_*), since their restriction is replaced anyway. The result is accepted
when every constraint of the problem, measured on x = B c, is within tol of its band and J
changed by less than rtol in the last stretch.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
from scipy.sparse.linalg import splu

__all__ = ["project_ball_halfspace", "solve_admm", "SplitResult"]

_TINY = 1e-12
#: the restriction rounds before J settles between rounds to LOOSE_SETTLE stop their splitting at
#: LOOSE_TOL times the feasibility tolerance and LOOSE_RTOL times J's (the linearisation they hold is
#: replaced anyway); the rounds after it, and the one accepted, at the full tolerances
LOOSE_TOL, LOOSE_RTOL, LOOSE_SETTLE = 10.0, 100.0, 1e-3
#: an extra block whose residual is above the tolerance, with the balance rule asking for more ρ,
#: gets at least this factor (the floor's rows otherwise crept at a fixed violation for thousands of
#: steps: the rule weighs residuals relative to each other, the stop needs them below tol)
STUCK_GROWTH = 2.0
AXIS_MAJORANT = 3.0            # _Extra: rows over three axes, ‖Σ_k Â_k z_k‖² ≤ 3 Σ_k ‖Â_k z_k‖²



def project_ball_halfspace(y: np.ndarray, centre, radius, u=None, lower=None) -> np.ndarray:
    """Euclidean projection of each 3-vector y (N, 3) onto {‖y − centre‖ ≤ radius} ∩ {uᵀy ≥ lower}.

    centre: (N, 3) or the scalar 0; radius: (N,) (inf: no ball); u: (N, 3) unit normals or None (no
    half-space); lower: (N,) (−inf: no half-space). For the half-space the ball is centred at 0
    (centre must be 0 where a half-space is given).
    """
    y = np.asarray(y, dtype=np.float64)
    r = np.asarray(radius, np.float64)
    centred = not (np.isscalar(centre) and centre == 0)
    out = y - centre if centred else y.copy()
    shrink = np.minimum(1.0, r / np.maximum(np.sqrt(np.einsum("ij,ij->i", out, out)), _TINY))
    out *= shrink[:, None]
    if centred:
        out += centre
    if u is None:
        return out
    lo = np.asarray(lower, np.float64)
    bad = np.einsum("ij,ij->i", out, u) < lo
    if not bad.any():
        return out
    yb, ub, rb, lb = y[bad], u[bad], r[bad], lo[bad]
    h = yb + np.maximum(lb - (yb * ub).sum(axis=1), 0.0)[:, None] * ub        # onto the half-space
    nh = np.sqrt((h ** 2).sum(axis=1))
    circle = nh > rb                                                        # both bounds active
    if circle.any():
        hc, uc = h[circle], ub[circle]
        tang = hc - np.einsum("ij,ij->i", hc, uc)[:, None] * uc          # the part orthogonal to u
        nt = np.sqrt((tang ** 2).sum(axis=1))
        rad = np.sqrt(np.maximum(rb[circle] ** 2 - lb[circle] ** 2, 0.0))
        h[circle] = lb[circle, None] * ub[circle] + tang * (rad / np.maximum(nt, _TINY))[:, None]
    out[bad] = h
    return out


@dataclass(frozen=True)
class SplitResult:
    """x: (F, S, 3) positions; success; message; iterations (ADMM steps); rounds (restrictions);
    refactorisations; seconds; state: the splitting's ρ and its blocks' y and w at the end, for a
    warm start of the same problem with blocks added or grown (solve_admm's `warm`)."""

    x: np.ndarray
    success: bool
    message: str
    iterations: int
    rounds: int
    refactorisations: int
    seconds: float
    state: dict | None = None


class _Blocks:
    """The constraint items in normalised units: velocities y_v = v / s_v (F, S, 3) and pair
    differences y_o = (x_a − x_b) / s_p (F, P, 3), with their sets."""

    def __init__(self, problem, use_length: bool):
        p = problem
        f, s = p.frames, p.segments
        vmax = np.asarray(p.v_max, np.float64)
        finite = np.isfinite(vmax) & (vmax > 0)
        self.sv = p.speed_scale                                            # (S,) speed scale
        self.v_radius = np.broadcast_to(np.where(finite, 1.0, np.inf), (f, s)).ravel()
        vmin = np.asarray(p.v_min, np.float64)
        self.v_lower = np.broadcast_to(np.where(vmin > 0, vmin / self.sv, -np.inf), (f, s)).ravel()
        self.has_lower_v = bool((self.v_lower > 0).any())
        pairs = len(p.adjacency)
        self.pairs = pairs
        self.offset = bool(pairs) and p.has_offsets
        self.length = bool(pairs) and use_length
        if pairs:
            d0 = np.maximum(p.d0, _TINY)                                     # (F, P)
            self.sp = d0.mean(axis=0) * (p.offset_bound if self.offset else p.epsilon)
            rel0 = p.x0[:, p.adjacency[:, 0]] - p.x0[:, p.adjacency[:, 1]]
            if self.offset:
                self.o_centre = (rel0 / self.sp[None, :, None]).reshape(-1, 3)
                self.o_radius = (p.offset_bound * d0 / self.sp[None]).ravel()
            if self.length:
                self.l_radius = ((1 + p.epsilon) * d0 / self.sp[None]).ravel()
                self.l_lower = ((1 - p.epsilon) * d0 / self.sp[None]).ravel()


def _factor(basis, G1, G0, kron_terms=(), between=None):
    """W, β of G1 W = G0 W diag(β) and the LU of blockdiag(β_s B1ᵀB1 + BᵀB) (mode-major).

    kron_terms: (T, w) pairs of Hessians TᵀT ⊗ w wᵀ (convex.LeastSquares.kron). In mode space
    each is TᵀT ⊗ u uᵀ with u = Wᵀ w: banded in time, dense over modes. between: (EᵀE, G) the
    between term's Hessian EᵀE ⊗ G (G = β K, S × S), in mode space EᵀE ⊗ WᵀGW. With either the
    matrix is no longer block diagonal, and it is factored in time-major order (frame, mode),
    where it is a band about 4 S wide: still linear in frames. Returns (W, LU, time_major)."""
    beta, W = sla.eigh(G1, G0)
    b1 = (basis.B1.T @ basis.B1).tocsr()
    b0 = (basis.B.T @ basis.B).tocsr()
    s = beta.size
    if not kron_terms and between is None:
        M = sp.kron(sp.diags(beta), b1) + sp.kron(sp.identity(s), b0)
        return W, _lu(M, symmetric=False), False
    M = sp.kron(b1, sp.diags(beta)) + sp.kron(b0, sp.identity(s))
    if between is not None:
        M = M + sp.kron(between[0], sp.csr_matrix(W.T @ between[1] @ W))
    for T, w in kron_terms:
        u = W.T @ w
        M = M + sp.kron((T.T @ T).tocsr(), sp.csr_matrix(np.outer(u, u)))
    return W, _lu(M, symmetric=False), True


class _Extra:
    """One of problem.extra (a convex constraint on z) or a least-squares term of
    problem.extra_terms without a Kronecker form, in normalised rows Â (each item's scale).

    A constraint block adds ρ/2 ‖Â z − y + w‖² to the z-step and ρ ÂᵀÂ to its matrix; a term
    |A z − b|² / J0 adds ÂᵀÂ and Âᵀb̂ exactly. ÂᵀÂ (gram) is made once: a change of ρ is then a
    weighted sum and one factorisation (_direct_factor).
    """

    def __init__(self, item, scale_j: float):
        from .convex import AtLeast, LeastSquares, NormAtMost

        self.name = item.name
        self.term = isinstance(item, LeastSquares)
        if self.term:
            self.A = (item.A * np.sqrt(2.0 / scale_j)).tocsr()       # value/J0 = ½|Â z − b̂|²
            self.b = np.asarray(item.b, np.float64) * np.sqrt(2.0 / scale_j)
        elif isinstance(item, (NormAtMost, AtLeast)):
            items = item.active_items()
            self.ball = isinstance(item, NormAtMost)
            if self.ball:
                rows = (3 * items[:, None] + np.arange(3)).ravel()
                d = np.repeat(1.0 / item.scale[items], 3)
                self.A = (sp.diags(d) @ item.A[rows]).tocsr()
                self.radius = item.bound[items] / item.scale[items]
                self.centre = (0.0 if item.centre is None
                               else item.centre[items] / item.scale[items, None])
            else:
                self.A = (sp.diags(1.0 / item.scale[items]) @ item.A[items]).tocsr()
                self.lower = item.bound[items] / item.scale[items]
        else:
            raise TypeError(f"{type(item).__name__} {item.name!r}")
        self.AT = self.A.T.tocsr()
        self.gram = (self.AT @ self.A).tocsr()
        # rows that mix the axes (balance, the angular rows' cross products) would join the
        # three axes' bands into one three times as wide: their ρ ÂᵀÂ (a term's ÂᵀÂ) is replaced in
        # the matrix by the majorant 3 ρ D (3 D), D its per-axis blocks (‖Σ_k Â_k z_k‖² ≤
        # 3 Σ_k ‖Â_k z_k‖²), and the difference taken at the last iterate (linearised ADMM, exact on
        # each axis). Measured on the 480-frame horse variant with the angular rows: 2 900 steps at
        # 36 ms, against 2 860 at 77 ms with every block exact in one band over the three axes
        g = self.gram.tocoo()
        same = g.row % 3 == g.col % 3
        self.coupled = not bool(same.all())
        if self.coupled:
            self.majorant = sp.csr_matrix((AXIS_MAJORANT * g.data[same], (g.row[same], g.col[same])),
                                          shape=g.shape)
            a = self.A.tocoo()
            self.by_axis = [sp.csr_matrix((a.data[a.col % 3 == k], (a.row[a.col % 3 == k], a.col[a.col % 3 == k])),
                                          shape=a.shape) for k in range(3)]
            self.by_axis_t = [m.T.tocsr() for m in self.by_axis]

    def excess(self, z: np.ndarray) -> np.ndarray:
        """(3 D − ÂᵀÂ) z for rows that mix the axes, from Â's per-axis columns (no D stored)."""
        out = -(self.AT @ (self.A @ z))
        for m, mt in zip(self.by_axis, self.by_axis_t):
            out += AXIS_MAJORANT * (mt @ (m @ z))
        return out

    def project(self, h):
        if self.ball:
            return project_ball_halfspace(h.reshape(-1, 3), self.centre, self.radius).reshape(-1)
        return np.maximum(h, self.lower)


def _direct_factor(fixed, parts):
    """The LU of fixed + Σ ρ_k P_k (c-space, (F, S, 3) order). Every block of the problem is local in
    time, and most act on one axis at a time or on the three alike (⊗ I₃). Then the matrix is
    factored per axis, in (frame, segment) order, where each axis's block is a band a few frames × S
    wide (plus the corners of a periodic spline) and the natural order keeps the fill linear in
    frames; axes whose blocks are equal share one LU and are solved together (the two ground axes,
    usually). Rows that mix axes (_Extra gives them the per-axis majorant, so none reach here from
    solve_admm) make it one band in (frame, segment, axis) order, three times as wide. Returns
    solve(rhs) for c-space arrays."""
    M = fixed.copy()
    for rho, P in parts:
        M = M + rho * P
    n = M.shape[0]
    m = n // 3
    M = M.tocsr()
    rows = np.arange(n).reshape(-1, 3)
    blocks = [M[rows[:, a]][:, rows[:, a]].tocsr() for a in range(3)]
    if sum(b.nnz for b in blocks) != M.nnz:    # rows that mix axes (balance): all three, frame by frame
        lu = _lu(M)
        return lambda rhs: lu.solve(np.ascontiguousarray(rhs).ravel())
    groups = []                                          # [axes, LU, block]: equal blocks share one LU
    for a in range(3):
        same = next((g for g in groups if g[2].shape == blocks[a].shape and (g[2] != blocks[a]).nnz == 0), None)
        if same is None:
            groups.append([[a], _lu(blocks[a]), blocks[a]])
        else:
            same[0].append(a)

    def solve(rhs):
        r = np.ascontiguousarray(rhs).reshape(m, 3)
        out = np.empty((m, 3))
        for axes, lu_, _ in groups:
            out[:, axes] = lu_.solve(np.ascontiguousarray(r[:, axes])).reshape(m, len(axes))
        return out
    return solve


class SingularSplitting(ArithmeticError):
    """The splitting's matrix is singular to working precision (a problem whose scales underflow:
    a body 1e-30 m tall); backends.admm hands the problem to the cone solver."""


def _lu(M, symmetric: bool = True):
    """SuperLU of M in its natural order; symmetric: M is symmetric positive definite (no pivoting)."""
    extra = {"diag_pivot_thresh": 0.0, "options": {"SymmetricMode": True}} if symmetric else {}
    try:
        return splu(sp.csc_matrix(M), permc_spec="NATURAL", **extra)
    except RuntimeError as exc:                          # SuperLU: "Factor is exactly singular"
        raise SingularSplitting(str(exc)) from None


def solve_admm(problem, *, tol: float = 1e-3, rtol: float = 1e-6, max_iter: int = 20000,
               max_rounds: int = 10, time_limit: float | None = None, alpha: float = 1.6,
               check_every: int = 20, x_start: np.ndarray | None = None,
               warm: dict | None = None) -> SplitResult:
    """Minimise problem.J under its constraints by ADMM (module docstring). problem: a
    objective.MomentumProblem whose operator is a kinematics.SplineBasis; x_start: (F, S, 3)
    positions to start from instead of x0 (another solve's result); warm: that solve's
    SplitResult.state: its ρ and each block's y and w are taken where the block has the same
    name and size (a block added or grown since starts at 0), and the restriction starts settled
    (no loose rounds). Without it the duals start at 0."""
    t0 = time.perf_counter()
    p = problem
    basis = p.operator
    f, s = p.frames, p.segments
    m = p.masses
    cw = p.c * p.weights
    j0 = p.J(p.x0)
    # J's scale: J(x0), but not below a momentum of 1e-9 kg·m/s per frame (a motionless problem)
    scale = max(j0, f * 1e-18 * max(float(m.sum()), 1.0) ** 2)
    K = (np.outer(m, m) + np.diag(cw * m ** 2)) * (2.0 / scale)
    Lam = np.diag(2.0 * np.asarray(p.regulariser, np.float64) / scale)
    use_length = bool(len(p.adjacency)) and not (p.has_offsets and p.offset_bound <= p.epsilon)
    blk = _Blocks(p, use_length)
    inc = p._incidence.toarray() if blk.pairs else np.zeros((0, s))
    so_ = (1.0 / blk.sp) if blk.pairs else np.zeros(0)
    Dv2 = np.diag(1.0 / blk.sv ** 2)
    Lo = inc.T @ (so_[:, None] ** 2 * inc) if blk.pairs else np.zeros((s, s))
    n_o = int(blk.offset) + int(blk.length)              # pair blocks (each its own y, w)

    # linear term g (c-space): 2/J0 [B1ᵀ(m P + c w m p) + Bᵀ Λ x0]
    gv = (m[None, :, None] * p.P_goal[:, None, :] + (cw * m)[None, :, None] * p.p_goal) * (2.0 / scale)
    gx = (2.0 * np.asarray(p.regulariser)[None, :, None] / scale) * p.x0
    B, B1 = basis.B, basis.B1
    B1T, BT = B1.T.tocsr(), B.T.tocsr()

    def tmul(mat, y):                                    # (F, k, 3) time-operator product
        return np.asarray(mat @ y.reshape(y.shape[0], -1)).reshape(mat.shape[0], *y.shape[1:])

    g = tmul(B1T, gv) + tmul(BT, gx)
    c = c0 = basis.coefficients(p.x0)
    # the between term β |E (c − c0)|²_K (models.momentum.MomentumProblem): Hessian EᵀE ⊗ β K, linear part
    # β EᵀE c0 K
    Gb = p.between_weight * K if p.has_between else None
    EtE = (p.between_operator().T @ p.between_operator()).tocsr() if p.has_between else None
    if Gb is not None:
        g = g + np.matmul(Gb, tmul(EtE, c0))
    if x_start is not None:
        c = basis.coefficients(np.asarray(x_start, np.float64))

    def velocity_y(c_):
        return tmul(B1, c_) / blk.sv[None, :, None]

    inc_s = sp.csr_matrix(inc * so_[:, None]) if blk.pairs else None     # pair rows, scaled
    inc_st = inc_s.T.tocsr() if blk.pairs else None

    def pair_y(c_):                                      # (x_a − x_b) / s_p: (F, P, 3)
        x = tmul(B, c_)
        return (x[:, p.adjacency[:, 0]] - x[:, p.adjacency[:, 1]]) * so_[None, :, None]

    def pair_adjoint(y):                                 # Incᵀ (y / s_p) per frame: (F, S, 3)
        out = inc_st @ np.ascontiguousarray(y.transpose(1, 0, 2)).reshape(y.shape[1], -1)
        return np.asarray(out).reshape(s, f, 3).transpose(1, 0, 2)

    def v_dirs(c_):
        v = tmul(B1, c_).reshape(-1, 3)
        return v / np.maximum(np.sqrt((v ** 2).sum(axis=1)), _TINY)[:, None]

    def l_dirs(c_):
        d = pair_y(c_).reshape(-1, 3)
        return d / np.maximum(np.sqrt((d ** 2).sum(axis=1)), _TINY)[:, None]

    rho_v = float(np.trace(K) / max(np.trace(Dv2), _TINY)) * 0.1
    rho_o = float(np.trace(K) / max(np.trace(Lo), _TINY)) * 0.1 if blk.pairs else 0.0
    refactor = 0

    # terms of the form T ⊗ wᵀ ⊗ I₃ (convex.LeastSquares.kron, the ballistic flight) go into the
    # structured factorisation exactly (_factor)
    exact = [t for t in p.extra_terms if t is not None and getattr(t, "kron", None) is not None]
    kron_T = [(t.kron[0] * np.sqrt(2.0 / scale)).tocsr() for t in exact]
    kron_w = [np.asarray(t.kron[1], np.float64) for t in exact]
    for t, T, w in zip(exact, kron_T, kron_w):          # the linear part: Tᵀ b̂ spread by w
        bt = np.asarray(t.b, np.float64).reshape(-1, 3) * np.sqrt(2.0 / scale)
        g = g + np.asarray(T.T @ bt)[:, None, :] * w[None, :, None]
    # any other block (the ground's constraints and terms): then the whole matrix is factored
    # directly (_direct_factor), with every block's ρ ÂᵀÂ in it
    general = tuple(p.extra) + tuple(t for t in p.extra_terms if t is not None and all(t is not e for e in exact))
    extras = [e for e in (_Extra(item, scale) for item in general) if e.A.shape[0]]
    terms = [e for e in extras if e.term]
    extras = [e for e in extras if not e.term]
    direct = bool(extras or terms)
    for e in terms:
        g = g + (e.AT @ e.b).reshape(g.shape)
    if direct:
        b1 = (B1T @ B1).tocsr()
        b0 = (BT @ B).tocsr()
        eye3 = sp.identity(3, format="csr")

        def kron3(time_op, seg):                         # time ⊗ segments ⊗ I₃, (F, S, 3) order
            return sp.kron(sp.kron(time_op, sp.csr_matrix(seg)), eye3, format="csr")

        fixed = kron3(b1, K) + kron3(b0, Lam)
        if Gb is not None:
            fixed = fixed + kron3(EtE, Gb)
        for T, w in zip(kron_T, kron_w):
            fixed = fixed + kron3((T.T @ T).tocsr(), np.outer(w, w))
        for e in terms:
            fixed = fixed + (e.majorant if e.coupled else e.gram)
        P_v = kron3(b1, Dv2)
        P_o = kron3(b0, Lo) if blk.pairs else None
        h_diag = float(fixed.diagonal().mean())
        for e in extras:                                 # ρ ÂᵀÂ a tenth of J's Hessian where it acts
            d = e.gram.diagonal()
            e.rho = 0.1 * h_diag / max(float(d[d > 0].mean()), _TINY)

    def factor():
        """solve(rhs): (H + ρ AᵀA)⁻¹ rhs for (F, S, 3) arrays, with the current ρ."""
        nonlocal refactor
        refactor += 1
        if direct:
            parts = [(rho_v, P_v)] + ([(n_o * rho_o, P_o)] if blk.pairs else [])
            solve = _direct_factor(fixed, parts + [(e.rho, e.majorant if e.coupled else e.gram) for e in extras])
            return lambda rhs: solve(rhs).reshape(f, s, 3)
        W, lu, time_major = _factor(basis, K + rho_v * Dv2, Lam + n_o * rho_o * Lo, list(zip(kron_T, kron_w)),
                                    None if Gb is None else (EtE, Gb))
        if time_major:                                   # Wᵀ r per frame, (frame, mode) order
            return lambda rhs: np.matmul(W, lu.solve(np.matmul(W.T, rhs).reshape(f * s, 3)).reshape(f, s, 3))

        def mode_major(rhs):                             # Wᵀ r per frame, mode-major
            r = W.T @ rhs.transpose(1, 0, 2).reshape(s, f * 3)
            chat = lu.solve(r.reshape(s * f, 3)).reshape(s, f * 3)
            return (W @ chat).reshape(s, f, 3).transpose(1, 0, 2)
        return mode_major

    kept = {}                                            # warm: the blocks of the earlier solve that match
    if warm is not None:
        rho_v, rho_o = warm["rho_v"], warm["rho_o"]
        for e in extras:
            old = warm["extras"].get(e.name)
            if old is not None and old["y"].shape == (e.A.shape[0],):
                e.rho, kept[e.name] = old["rho"], old
    solve_c = factor()

    yv = velocity_y(c)
    wv = np.zeros_like(yv)
    yo = pair_y(c) if blk.pairs else None
    wo = np.zeros_like(yo) if blk.offset else None
    yl = pair_y(c) if blk.length else None
    wl = np.zeros_like(yl) if blk.length else None
    if warm is not None:
        def same(old, new):
            return old.copy() if old is not None and new is not None and old.shape == new.shape else new
        yv, wv = same(warm["yv"], yv), same(warm["wv"], wv)
        yo, wo = same(warm["yo"], yo), same(warm["wo"], wo)
        yl, wl = same(warm["yl"], yl), same(warm["wl"], wl)
    uv = v_dirs(c) if blk.has_lower_v else None
    ul = l_dirs(c) if blk.length else None

    def project_v(z):
        return project_ball_halfspace(z.reshape(-1, 3), 0.0, blk.v_radius, uv,
                                      blk.v_lower if uv is not None else None).reshape(z.shape)

    def project_o(z):
        return project_ball_halfspace(z.reshape(-1, 3), blk.o_centre, blk.o_radius).reshape(z.shape)

    def project_l(z):
        return project_ball_halfspace(z.reshape(-1, 3), 0.0, blk.l_radius, ul, blk.l_lower).reshape(z.shape)

    def worst(x, v=None, z=None):
        lv, sv, ov = p.violations(x, v)
        # normalised like the other methods: length by ε, speed by v_max, offset by δ
        out = max(lv / p.epsilon if use_length else 0.0, sv / float(np.min(blk.sv)),
                  ov / p.offset_bound if blk.offset else 0.0)
        for con in p.extra:                              # the extra constraints by their own scale
            out = max(out, float(np.max(con.violation(z), initial=0.0)))
        return out

    def objective(x, v, z):                              # J plus the extra terms, unscaled
        return p.J(x, v) + sum(t.value(z) for t in p.extra_terms if t is not None)

    for e in extras:
        e.y = kept[e.name]["y"].copy() if e.name in kept else e.A @ c.ravel()
        e.w = kept[e.name]["w"].copy() if e.name in kept else np.zeros_like(e.y)

    def adjoint(dv, dpair):                            # Aᵀ of the two blocks, in c-space
        out = rho_v * tmul(B1T, dv / blk.sv[None, :, None])
        if dpair is not None:
            out = out + rho_o * tmul(BT, pair_adjoint(dpair))
        return out

    def hess(c_):
        v = tmul(B1, c_)
        out = tmul(B1T, np.matmul(K, v)) + tmul(BT, np.diag(Lam)[None, :, None] * tmul(B, c_))
        if Gb is not None:
            out = out + np.matmul(Gb, tmul(EtE, c_))
        for T, w in zip(kron_T, kron_w):
            out = out + np.asarray(T.T @ (T @ np.einsum("s,fsi->fi", w, c_)))[:, None, :] * w[None, :, None]
        for e in terms:
            out = out + (e.gram @ c_.ravel()).reshape(out.shape)
        return out

    def _balance(c_, av, yv_, yv_prev, ao, pair_blocks):
        """The factors for ρ_v and ρ_o: sqrt(relative primal / relative dual residual) of each
        block (OSQP's rule, per block)."""
        wpair = None
        for _, _, w_ in pair_blocks:
            wpair = w_ if wpair is None else wpair + w_
        sd = max(np.abs(hess(c_)).max(), np.abs(adjoint(wv, wpair)).max(), np.abs(g).max(), _TINY)

        def factor(rp, sp_, rd):
            if rd <= 0 or rp <= 0:
                return 1.0
            return float(np.sqrt((rp / max(sp_, _TINY)) / (rd / sd)))

        f_v = factor(np.abs(av - yv_).max(), max(np.abs(av).max(), np.abs(yv_).max()),
                     np.abs(adjoint(yv_ - yv_prev, None)).max())
        if not pair_blocks:
            return f_v, 1.0
        rp = sp_ = 0.0
        dpair = None
        for y_, y_prev, _ in pair_blocks:
            rp = max(rp, np.abs(ao - y_).max())
            sp_ = max(sp_, np.abs(ao).max(), np.abs(y_).max())
            dpair = (y_ - y_prev) if dpair is None else dpair + (y_ - y_prev)
        rd = np.abs(rho_o * tmul(BT, pair_adjoint(dpair))).max()
        return f_v, factor(rp, sp_, rd)

    def relaxed(a, y, w, project):
        """One over-relaxed ADMM update of a block: the new y; w is updated in place."""
        h = a * alpha
        h += (1 - alpha) * y
        h += w                                          # h + w, projected; w ← (h + w) − y_new
        y_new = project(h)
        np.subtract(h, y_new, out=w)
        return y_new

    it = rounds = 0
    message = ""
    success = False
    j_round = np.inf
    restricted = uv is not None or ul is not None
    loose = restricted and warm is None  # the rounds before the restriction settles: looser inner stops
    loose_rounds = 0
    while rounds - loose_rounds < max_rounds:          # the loose rounds are on top of max_rounds
        rounds += 1
        loose_rounds += int(loose)
        tol_in, rtol_in = (tol * LOOSE_TOL, rtol * LOOSE_RTOL) if loose else (tol, rtol)
        j_prev = np.inf
        converged = False
        while it < max_iter:
            it += 1
            rhs = g + rho_v * tmul(B1T, (yv - wv) / blk.sv[None, :, None])
            for e in terms:                              # a term's linearised axis mixing (_Extra)
                if e.coupled:
                    rhs += e.excess(c.ravel()).reshape(rhs.shape)
            if blk.pairs:
                pair = (yo - wo) if blk.offset else 0.0
                if blk.length:
                    pair = pair + (yl - wl)
                rhs += rho_o * tmul(BT, pair_adjoint(pair))
            for e in extras:
                add = e.AT @ (e.y - e.w)
                if e.coupled:
                    add += e.excess(c.ravel())
                rhs += (e.rho * add).reshape(rhs.shape)
            c = solve_c(rhs)
            for e in extras:
                e.a = e.A @ c.ravel()
                e.y_old, e.y = e.y, relaxed(e.a, e.y, e.w, e.project)
            av = velocity_y(c)
            yv_old, yv = yv, relaxed(av, yv, wv, project_v)
            if blk.pairs:
                ao = pair_y(c)
                if blk.offset:
                    yo_old, yo = yo, relaxed(ao, yo, wo, project_o)
                if blk.length:
                    yl_old, yl = yl, relaxed(ao, yl, wl, project_l)
            if it % check_every:
                continue
            x = tmul(B, c)
            v = tmul(B1, c)
            j = objective(x, v, c.ravel())
            feasible = worst(x, v, c.ravel()) <= tol_in
            if feasible and abs(j_prev - j) <= rtol_in * j:
                converged = True
                break
            j_prev = j
            if time_limit is not None and time.perf_counter() - t0 > time_limit:
                break
            if it % (5 * check_every) == 0:       # balance ρ (OSQP's rule, relative residuals)
                pair_blocks = ([(yo, yo_old, wo)] if blk.offset else []) + ([(yl, yl_old, wl)] if blk.length else [])
                f_v, f_o = _balance(c, av, yv, yv_old, ao if blk.pairs else None, pair_blocks)
                f_v = f_v if (f_v > 5.0 or f_v < 0.2) else 1.0
                f_o = f_o if (f_o > 5.0 or f_o < 0.2) else 1.0
                changed = False
                sd = max(np.abs(g).max(), np.abs(hess(c)).max(), _TINY)
                for e in extras:                         # the same rule per extra constraint
                    rp = np.abs(e.a - e.y).max(initial=0.0)       # its rows are in units of their scale
                    rd = np.abs(e.rho * (e.AT @ (e.y - e.y_old))).max(initial=0.0)
                    if rp > 0 and rd > 0:
                        fe = float(np.sqrt(rp / (rd / sd)))
                    else:                                # slack: shrink ρ; stuck: grow it
                        fe = 0.2 if rp == 0 else 5.0
                    if rp > tol_in and fe > 1.0:         # it blocks the stop: press it harder
                        fe = max(fe, STUCK_GROWTH)
                    if fe >= STUCK_GROWTH or fe < 0.2:
                        e.rho *= fe
                        e.w /= fe
                        changed = True
                if f_v != 1.0 or f_o != 1.0 or changed:
                    rho_v *= f_v
                    rho_o *= f_o
                    wv /= f_v
                    if blk.offset:
                        wo /= f_o
                    if blk.length:
                        wl /= f_o
                    solve_c = factor()
        if not converged:
            message = (f"ADMM stopped after {it} steps" + (f" at the time limit of {time_limit:g} s"
                       if time_limit is not None and time.perf_counter() - t0 > time_limit else ""))
            break
        j = objective(tmul(B, c), None, c.ravel())
        if not loose and (not restricted or j_round - j <= 10.0 * rtol * j):   # settled to the inner tolerance
            success = True
            message = f"converged in {it} steps, {rounds} restriction rounds"
            break
        loose = loose and j_round - j > LOOSE_SETTLE * j and loose_rounds < max_rounds
        j_round = j
        uv = v_dirs(c) if uv is not None else None
        ul = l_dirs(c) if ul is not None else None
    else:
        message = f"the restriction did not settle in {max_rounds} rounds"
    state = {"rho_v": rho_v, "rho_o": rho_o, "yv": yv, "wv": wv, "yo": yo, "wo": wo, "yl": yl, "wl": wl,
             "extras": {e.name: {"rho": e.rho, "y": e.y, "w": e.w} for e in extras}}
    return SplitResult(tmul(B, c), success, message, it, rounds, refactor, time.perf_counter() - t0, state)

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

Extra blocks (problem.extra, problem.extra_terms: the ground's) join without changing that
form: a least-squares term that is a time operator times a weighted sum over segments goes into
the factorisation exactly (_factor), and any other constraint or term is linearised (_Extra).

The lower bounds (speed_min, and length_min when the length band is used) are restricted at the
current iterate and the splitting is re-run from its last state until the restriction stops
changing J (the convex-concave procedure). The result is accepted when every constraint of the
problem, measured on x = B c, is within tol of its band and J changed by less than rtol in the
last stretch.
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
    refactorisations; seconds."""

    x: np.ndarray
    success: bool
    message: str
    iterations: int
    rounds: int
    refactorisations: int
    seconds: float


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
        return W, splu(M.tocsc(), permc_spec="NATURAL"), False
    M = sp.kron(b1, sp.diags(beta)) + sp.kron(b0, sp.identity(s))
    if between is not None:
        M = M + sp.kron(between[0], sp.csr_matrix(W.T @ between[1] @ W))
    for T, w in kron_terms:
        u = W.T @ w
        M = M + sp.kron((T.T @ T).tocsr(), sp.csr_matrix(np.outer(u, u)))
    return W, splu(M.tocsc(), permc_spec="NATURAL"), True


class _Extra:
    """One of problem.extra (a convex constraint on z) or a least-squares term of
    problem.extra_terms without a Kronecker form, taken by *linearised* ADMM so that the
    structured factorisation stays as it is.

    A block with rows Â (normalised by each item's scale) adds ρ/2 ‖Â z − y + w‖² to the z-step.
    Instead of ρ ÂᵀÂ, which has no Kronecker structure, the factorised matrix gets τ Q with
    Q = BᵀB ⊗ I (positions) and τ ≥ ρ λ, λ = λ_max(ÂᵀÂ, Q) by power iteration: the step then
    minimises a majorant of the augmented Lagrangian (τ/2 ‖z − z_k‖²_Q − ρ/2 ‖Â(z − z_k)‖² ≥ 0),
    which keeps ADMM's convergence. A term |A z − b|² / J0 is a proximal-gradient step in the same
    way: τ = λ of its Hessian, its gradient at z_k on the right-hand side. (The velocity metric
    B1ᵀB1 was tried for the frame-step rows of skate: it converged 100x slower.)
    """

    SAFETY = 1.1

    def __init__(self, item, scale_j: float, q_solve, q_mul):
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
        self.lam = self._largest(q_solve, q_mul) * self.SAFETY if self.A.shape[0] else 0.0

    def _largest(self, q_solve, q_mul, steps: int = 40) -> float:
        """λ_max(ÂᵀÂ, Q) by power iteration (deterministic start)."""
        z = np.cos(np.arange(self.A.shape[1]) * 0.7853981 + 0.3)
        lam = 0.0
        for _ in range(steps):
            az = self.A @ z
            qz = q_mul(z)
            lam = float(az @ az) / max(float(z @ qz), _TINY)
            z = q_solve(self.AT @ az)
            z /= max(np.abs(z).max(), _TINY)
        return lam

    def project(self, h):
        if self.ball:
            return project_ball_halfspace(h.reshape(-1, 3), self.centre, self.radius).reshape(-1)
        return np.maximum(h, self.lower)


def solve_admm(problem, *, tol: float = 1e-3, rtol: float = 1e-6, max_iter: int = 20000,
               max_rounds: int = 10, time_limit: float | None = None, alpha: float = 1.6,
               check_every: int = 20) -> SplitResult:
    """Minimise problem.J under its constraints by ADMM (module docstring). problem: a
    objective.MomentumProblem whose operator is a kinematics.SplineBasis."""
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
    c = basis.coefficients(p.x0)
    # the between term β |E (c − c0)|²_K (models.momentum.MomentumProblem): Hessian EᵀE ⊗ β K, linear part
    # β EᵀE c0 K
    Gb = p.between_weight * K if p.has_between else None
    EtE = (p.between_operator().T @ p.between_operator()).tocsr() if p.has_between else None
    if Gb is not None:
        g = g + np.matmul(Gb, tmul(EtE, c))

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

    # the extra blocks (ground constraints and terms), linearised in the position metric (_Extra)
    BtB = (BT @ B).tocsr()
    q_lu = []                                            # BᵀB's LU, made when a block needs it

    def q_mul(z):                                        # (BᵀB ⊗ I) z, z flat (F·S·3,)
        return np.asarray(BtB @ z.reshape(f, -1)).ravel()

    def q_solve(z):
        if not q_lu:
            q_lu.append(splu(BtB.tocsc()))
        return q_lu[0].solve(z.reshape(f, -1)).ravel()

    # terms of the form T ⊗ wᵀ ⊗ I₃ (convex.LeastSquares.kron, the ballistic flight) are taken
    # exactly into the factorisation (_factor); the others are linearised
    exact = [t for t in p.extra_terms if t is not None and getattr(t, "kron", None) is not None]
    kron_T = [(t.kron[0] * np.sqrt(2.0 / scale)).tocsr() for t in exact]
    kron_w = [np.asarray(t.kron[1], np.float64) for t in exact]
    for t, T, w in zip(exact, kron_T, kron_w):          # the linear part: Tᵀ b̂ spread by w
        bt = np.asarray(t.b, np.float64).reshape(-1, 3) * np.sqrt(2.0 / scale)
        g = g + np.asarray(T.T @ bt)[:, None, :] * w[None, :, None]
    linearised = tuple(p.extra) + tuple(t for t in p.extra_terms
                                        if t is not None and all(t is not e for e in exact))
    extras = [_Extra(item, scale, q_solve, q_mul) for item in linearised]
    extras = [e for e in extras if e.A.shape[0]]
    tau_start = 0.1 * float(np.trace(K)) / s
    for e in extras:
        e.rho = 1.0 if e.term else tau_start / max(e.lam, _TINY)
        e.tau = e.lam * e.rho

    def factor():
        nonlocal refactor
        refactor += 1
        G1 = K + rho_v * Dv2
        G0 = Lam + n_o * rho_o * Lo
        if extras:
            G0 = G0 + sum(e.tau for e in extras) * np.eye(s)
        return _factor(basis, G1, G0, list(zip(kron_T, kron_w)), None if Gb is None else (EtE, Gb))

    W, lu, time_major = factor()

    def solve_c(rhs):                                    # (H + ρ AᵀA) c = rhs, rhs (F, S, 3)
        if time_major:                                   # Wᵀ r per frame, (frame, mode) order
            chat = lu.solve(np.matmul(W.T, rhs).reshape(f * s, 3)).reshape(f, s, 3)
            return np.matmul(W, chat)
        r = W.T @ rhs.transpose(1, 0, 2).reshape(s, f * 3)        # Wᵀ r per frame, mode-major
        chat = lu.solve(r.reshape(s * f, 3)).reshape(s, f * 3)
        return (W @ chat).reshape(s, f, 3).transpose(1, 0, 2)

    yv = velocity_y(c)
    wv = np.zeros_like(yv)
    yo = pair_y(c) if blk.pairs else None
    wo = np.zeros_like(yo) if blk.offset else None
    yl = pair_y(c) if blk.length else None
    wl = np.zeros_like(yl) if blk.length else None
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
        if not e.term:
            e.y = e.A @ c.ravel()
            e.w = np.zeros_like(e.y)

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
    while rounds < max_rounds:
        rounds += 1
        j_prev = np.inf
        converged = False
        while it < max_iter:
            it += 1
            rhs = g + rho_v * tmul(B1T, (yv - wv) / blk.sv[None, :, None])
            if blk.pairs:
                pair = (yo - wo) if blk.offset else 0.0
                if blk.length:
                    pair = pair + (yl - wl)
                rhs += rho_o * tmul(BT, pair_adjoint(pair))
            if extras:
                zk = c.ravel()
                add = np.zeros(zk.size)
                for e in extras:
                    resid = e.A @ zk - (e.b if e.term else e.y - e.w)
                    add += e.tau * q_mul(zk) - e.rho * (e.AT @ resid)
                rhs = rhs + add.reshape(rhs.shape)
            c = solve_c(rhs)
            for e in extras:
                if not e.term:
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
            feasible = worst(x, v, c.ravel()) <= tol
            if feasible and abs(j_prev - j) <= rtol * j:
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
                    if e.term:
                        continue
                    rp = np.abs(e.a - e.y).max(initial=0.0)
                    sp_ = max(np.abs(e.a).max(initial=0.0), np.abs(e.y).max(initial=0.0), _TINY)
                    rd = np.abs(e.rho * (e.AT @ (e.y - e.y_old))).max(initial=0.0)
                    if rp > 0 and rd > 0:
                        fe = float(np.sqrt((rp / sp_) / (rd / sd)))
                    else:                                # slack: shrink ρ (and its damping τ); stuck: grow it
                        fe = 0.2 if rp == 0 else 5.0
                    if fe > 5.0 or fe < 0.2:
                        e.rho *= fe
                        e.tau = e.lam * e.rho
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
                    W, lu, time_major = factor()
        if not converged:
            message = (f"ADMM stopped after {it} steps" + (f" at the time limit of {time_limit:g} s"
                       if time_limit is not None and time.perf_counter() - t0 > time_limit else ""))
            break
        j = objective(tmul(B, c), None, c.ravel())
        restricted = uv is not None or ul is not None
        if not restricted or j_round - j <= 10.0 * rtol * j:   # settled to the inner tolerance
            success = True
            message = f"converged in {it} steps, {rounds} restriction rounds"
            break
        j_round = j
        uv = v_dirs(c) if uv is not None else None
        ul = l_dirs(c) if ul is not None else None
    else:
        message = f"the restriction did not settle in {max_rounds} rounds"
    return SplitResult(tmul(B, c), success, message, it, rounds, refactor, time.perf_counter() - t0)

"""Nonlinear least squares as a program: named blocks of residual rows over the variables, box
bounds on them and inequality rows, and the bounded Levenberg–Marquardt solver that holds exactly
those (the articulated model's; solvers.backends registers it as "lm").

A NonlinearProgram is ½ Σ_t |r_t(x)|² with r_t each frame's residual rows, laid out as the named
ResidualTerm blocks (rows `start:stop` of every frame), lower ≤ x ≤ upper per Box, and
g(x) ≤ 0 for the rows of each Inequality block (the same layout: those rows of every frame are
the constraint values, not residuals). Its items are of form "nonlinear" (solvers.convex.FORMS).

Inequalities are held by an augmented Lagrangian (Powell–Hestenes–Rockafellar; Nocedal & Wright
§17.4): each outer round minimises ½|r|² + ½ρ Σ max(0, g + λ/ρ)² by the bounded LM (the hinge is a
residual row √ρ max(0, g + λ/ρ), whose Jacobian row is √ρ ∇g where it is active), then sets
λ ← max(0, λ + ρ g) and raises ρ tenfold while the worst g is above its block's tolerance. The
result says, per block, its worst g: a block above its tolerance is not held (success False).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import scipy.sparse as sp

__all__ = ["ResidualTerm", "Box", "Inequality", "NonlinearProgram", "NonlinearResult", "solve_lm", "levenberg_marquardt"]


@dataclass(frozen=True)
class ResidualTerm:
    """A named block of each frame's residual rows (rows start:stop of every frame)."""

    name: str
    start: int
    stop: int
    form: str = "nonlinear"


@dataclass(frozen=True)
class Box:
    """lower ≤ x ≤ upper on the variables (±inf: free); option: the run options that set it."""

    name: str
    option: str
    lower: np.ndarray
    upper: np.ndarray
    form: str = "nonlinear"

    def violation(self, x: np.ndarray) -> float:
        """The largest excess beyond the box (≤ 0: met)."""
        return float(max(np.max(self.lower - x, initial=-np.inf), np.max(x - self.upper, initial=-np.inf)))


@dataclass(frozen=True)
class Inequality:
    """g ≤ 0 on rows start:stop of every frame (their values are g, in the block's units); met when
    the worst g is at most `tolerance`; option: the run options that set it; weight: the penalty's
    first ρ (the rows' squared units against the objective's)."""

    name: str
    option: str
    start: int
    stop: int
    tolerance: float
    weight: float = 1.0
    form: str = "nonlinear"


@dataclass(frozen=True)
class NonlinearProgram:
    """½ |residuals(x)|² under the boxes and inequalities; residuals (frames · rows,) holds every
    block's rows (terms' and inequalities'), jacobian sparse; x0 the start."""

    terms: tuple
    constraints: tuple
    x0: np.ndarray
    frames: int
    residuals: Callable
    jacobian: Callable
    inequalities: tuple = ()

    def term_values(self, x: np.ndarray, rows: np.ndarray | None = None) -> dict:
        """{term: its sum of squared residuals at x} (rows: residuals(x), when already evaluated)."""
        r = (self.residuals(x) if rows is None else rows).reshape(self.frames, -1)
        return {t.name: float((r[:, t.start:t.stop] ** 2).sum()) for t in self.terms}

    def _rows(self, blocks, width: int) -> tuple:
        """The flat indices (frames · rows layout, `width` rows a frame) of the given blocks' rows, and
        their block number."""
        idx = [np.add.outer(np.arange(self.frames) * width, np.arange(b.start, b.stop)).ravel() for b in blocks]
        which = [np.full(i.size, k) for k, i in enumerate(idx)]
        return (np.concatenate(idx) if idx else np.zeros(0, np.int64),
                np.concatenate(which) if which else np.zeros(0, np.int64))


@dataclass(frozen=True)
class NonlinearResult:
    """x: the solution; success, message, nit, nfev in scipy's vocabulary; cost ½|r|² and its start;
    violations {box: worst excess}; enforced: the boxes held; terms {term: value} at the end."""

    x: np.ndarray
    success: bool
    message: str
    nit: int
    nfev: int
    cost: float
    initial_cost: float
    violations: dict
    enforced: tuple
    terms: dict


def solve_lm(problem, program: NonlinearProgram, *, max_iter: int = 50, tol: float = 3e-3,
             outer: int = 6) -> NonlinearResult:
    """The program by bounded Levenberg–Marquardt (levenberg_marquardt), inside every box at once,
    and its inequalities by at most `outer` augmented-Lagrangian rounds (module docstring)."""
    lower = np.maximum.reduce([b.lower.ravel() for b in program.constraints]) if program.constraints \
        else np.full(program.x0.size, -np.inf)
    upper = np.minimum.reduce([b.upper.ravel() for b in program.constraints]) if program.constraints \
        else np.full(program.x0.size, np.inf)
    raw0 = program.residuals(program.x0)
    g_idx, g_block = program._rows(program.inequalities, raw0.size // max(program.frames, 1))
    objective = np.ones(raw0.size, dtype=bool)
    objective[g_idx] = False
    r0 = raw0[objective]
    last = {"x": None, "r": None}                      # the raw rows of the last point evaluated

    def raw(x):
        if last["x"] is None or not np.array_equal(last["x"], x):
            last["x"], last["r"] = np.array(x, copy=True), program.residuals(x)
        return last["r"]

    tolerance = np.array([c.tolerance for c in program.inequalities])
    rho = np.array([c.weight for c in program.inequalities], dtype=np.float64)
    lam = np.zeros(g_idx.size)
    x, nit, nfev, rounds = program.x0, 0, 0, 0
    status, message = 1, "no inequalities"
    worst = np.full(len(program.inequalities), -np.inf)
    for rounds in range(1, max(outer, 1) + 1):
        shift = lam / rho[g_block] if g_idx.size else lam

        def fun(x, shift=shift):
            r = raw(x).copy()
            if g_idx.size:
                r[g_idx] = np.sqrt(rho[g_block]) * np.maximum(0.0, r[g_idx] + shift)
            return r

        def jac(x, shift=shift):
            J = program.jacobian(x)
            if not g_idx.size:
                return J
            g = raw(x)[g_idx]
            scale = np.ones(J.shape[0])
            scale[g_idx] = np.sqrt(rho[g_block]) * (g + shift > 0)
            return sp.diags(scale) @ J

        # later rounds solve tighter: the hinge's share of the cost is small beside the objective's
        x, _, it, ev, status, message = levenberg_marquardt(fun, jac, x, lower, upper, max_iter=max_iter,
                                                            tol=tol * 0.1 ** (rounds - 1))
        nit, nfev = nit + it, nfev + ev
        if not g_idx.size:
            break
        g = raw(x)[g_idx]
        worst = np.full(len(program.inequalities), -np.inf)
        np.maximum.at(worst, g_block, g)
        if np.all(worst <= tolerance):
            break
        lam = np.maximum(0.0, lam + rho[g_block] * g)
        rho = np.where(worst > tolerance, 10.0 * rho, rho)
    r = raw(x)[objective]
    violations = {b.name: b.violation(x) for b in program.constraints}
    held = {c.name: float(w) for c, w in zip(program.inequalities, worst)}
    violations.update(held)
    missed = [c.name for c, w in zip(program.inequalities, worst) if w > c.tolerance]
    if missed:
        status = min(status, 0)
        message = f"{message}; not held after {rounds} rounds: " + ", ".join(
            f"{c.name} (worst {held[c.name]:.3g} > {c.tolerance:.3g})" for c in program.inequalities if c.name in missed)
    enforced = tuple(b.name for b in program.constraints) + tuple(
        c.name for c in program.inequalities if c.name not in missed)
    return NonlinearResult(x, status > 0, message, nit, nfev, 0.5 * float(r @ r), 0.5 * float(r0 @ r0), violations,
                           enforced, program.term_values(x, raw(x)))


def levenberg_marquardt(fun, jac, x0, lower, upper, *, max_iter: int, tol: float, gtol: float = 1e-8):
    """Bounded Levenberg–Marquardt: min ½|fun(x)|² for lower ≤ x ≤ upper, with sparse direct solves.

    Each step solves (JᵀJ + μ diag(JᵀJ)) δ = −Jᵀr on the free variables (those not held at a bound
    by a gradient pushing outward), clips x + δ into the box, and is accepted when the cost drops
    by at least 1e-4 of what the linear model predicts for the clipped step (Nielsen's update of μ).
    Stops when the relative drop of the cost over a step is below tol, or the projected gradient
    (scaled by the diagonal) below gtol times the residual norm.
    Returns (x, cost, iterations, evaluations, status, message).
    """
    from scipy.sparse.linalg import splu

    x = np.clip(x0, lower, upper)
    r = fun(x)
    cost = 0.5 * float(r @ r)
    mu, nu, evals = None, 2.0, 1
    for it in range(1, max_iter + 1):
        J = jac(x)
        g = J.T @ r
        A = (J.T @ J).tocsc()
        d = np.maximum(A.diagonal(), 1e-12 * max(float(A.diagonal().max(initial=0.0)), 1e-300))
        held = ((x <= lower) & (g > 0)) | ((x >= upper) & (g < 0))
        pg = np.where(held, 0.0, g)
        if np.max(np.abs(pg) / np.sqrt(d), initial=0.0) <= gtol * max(np.sqrt(2 * cost), 1e-300):
            return x, cost, it - 1, evals, 1, "the projected gradient is below tol"
        free = np.flatnonzero(~held)
        Aff = A[free][:, free]
        dff = d[free]
        mu = 1e-3 if mu is None else mu
        while True:
            step = np.zeros_like(x)
            step[free] = -splu((Aff + sp.diags(mu * dff)).tocsc(), permc_spec="NATURAL").solve(g[free])
            trial = np.clip(x + step, lower, upper)
            taken = trial - x
            lin = r + J @ taken
            predicted = cost - 0.5 * float(lin @ lin)
            r_new = fun(trial)
            evals += 1
            new_cost = 0.5 * float(r_new @ r_new)
            gain = (cost - new_cost) / predicted if predicted > 0 else -1.0
            if gain > 1e-4:
                mu *= max(1.0 / 3.0, 1.0 - (2.0 * gain - 1.0) ** 3)
                nu = 2.0
                drop = (cost - new_cost) / max(cost, 1e-300)
                x, r, cost = trial, r_new, new_cost
                if drop <= tol:
                    return x, cost, it, evals, 2, "the relative drop of the cost is below tol"
                break
            mu *= nu
            nu *= 2.0
            if mu > 1e12:
                return x, cost, it, evals, 3, "no step lowers the cost (μ too large)"
    return x, cost, max_iter, evals, 0, "the iteration limit was reached"

"""Nonlinear least squares as a program: named blocks of residual rows over the variables and box
bounds on them, and the bounded Levenberg–Marquardt solver that holds exactly those (the
articulated model's; solvers.backends registers it as "lm").

A NonlinearProgram is ½ Σ_t |r_t(x)|² with r_t each frame's residual rows, laid out as the named
ResidualTerm blocks (rows `start:stop` of every frame), and lower ≤ x ≤ upper per Box. Its
items are of form "nonlinear" (solvers.convex.FORMS).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import scipy.sparse as sp

__all__ = ["ResidualTerm", "Box", "NonlinearProgram", "NonlinearResult", "solve_lm", "levenberg_marquardt"]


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
class NonlinearProgram:
    """½ |residuals(x)|² under the boxes; residuals (frames · rows,), jacobian sparse; x0 the start."""

    terms: tuple
    constraints: tuple
    x0: np.ndarray
    frames: int
    residuals: Callable
    jacobian: Callable

    def term_values(self, x: np.ndarray) -> dict:
        """{term: its sum of squared residuals at x}."""
        r = self.residuals(x).reshape(self.frames, -1)
        return {t.name: float((r[:, t.start:t.stop] ** 2).sum()) for t in self.terms}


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


def solve_lm(problem, program: NonlinearProgram, *, max_iter: int = 50, tol: float = 3e-3) -> NonlinearResult:
    """The program by bounded Levenberg–Marquardt (levenberg_marquardt), inside every box at once."""
    lower = np.maximum.reduce([b.lower.ravel() for b in program.constraints]) if program.constraints \
        else np.full(program.x0.size, -np.inf)
    upper = np.minimum.reduce([b.upper.ravel() for b in program.constraints]) if program.constraints \
        else np.full(program.x0.size, np.inf)
    r0 = program.residuals(program.x0)
    x, cost, nit, nfev, status, message = levenberg_marquardt(program.residuals, program.jacobian, program.x0,
                                                              lower, upper, max_iter=max_iter, tol=tol)
    violations = {b.name: b.violation(x) for b in program.constraints}
    return NonlinearResult(x, status > 0, message, nit, nfev, cost, 0.5 * float(r0 @ r0), violations,
                           tuple(b.name for b in program.constraints), program.term_values(x))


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

"""Minimise the momentum objective under the length/offset/speed constraints.

Backends (the registry BACKENDS; :func:`optimise` dispatches on ``method=``). Each takes the
problem's Program (objective.MomentumProblem.program: named least-squares terms and named
constraints) and declares what it holds: per form (convex.FORMS), the kinds. Given one
it cannot hold it refuses (:class:`~usd_retarget.errors.OptionError` naming the item and the
backends that hold it); it never drops one. Every result reports each constraint's worst
violation by name and what the backend enforced.

  "admm" (DEFAULT_METHOD): operator splitting on the spline's control points with one
      structured factorisation (usd_retarget.splitting); the lower speed bound by its convex
      restriction, re-made until J settles. Holds every form.
  "socp": the same sequence of convex programs solved by Clarabel's interior-point cone solver
      (usd_retarget.convex). Holds every form.
  "bfgs" (the paper's): L-BFGS-B on J plus quadratic penalties of the length, offset and speed
      bounds, of rising weight (×10 per outer round until the worst violation ≤ tol). It works
      through the COM model's own structure (x-space lengths, offsets and speeds), so it holds the
      "momentum" form only: the paper's problem. The ground's terms need admm or socp.

"auglag-bfgs", "slsqp", "trust-constr" and "bfgs-fd" were dropped: none served a user that
admm, socp or the paper's bfgs does not. Why admm is the default, and why those went, is in
docs/benchmarks.md ("The solvers compared"; tests/benchmarks/bench_optimisation.py measures it).
The penalty method solves in whitened variables (models.momentum.Whitening).

Every solver works on J / J(x0) (so scipy's tolerances are relative) and reports J itself.
Non-convergence is a result with success=False and scipy's message, never an exception.
Constraint violations are normalised by the width of their bound: a length is violated by g
when |ℓ − d0| = ε d0 (1 + g), a speed when ‖v‖ = v_max (1 + g) or v_min − g·v_max; ``tol``
(default 1e-3) bounds g.
"""

from __future__ import annotations

import dataclasses

import time
import warnings
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import scipy.optimize as so

from ..errors import OptionError
from ..models.momentum import MomentumProblem

__all__ = ["OptimisationResult", "optimise", "penalty", "Backend", "BACKENDS", "METHODS", "DEFAULT_METHOD",
           "DEFAULT_TOL", "unheld", "require", "methods_for"]

DEFAULT_TOL = 1e-3


@dataclass(frozen=True)
class OptimisationResult:
    """Outcome of one optimisation, in scipy's vocabulary.

    x: (F, S, 3) optimised COM positions, m
    success: converged (inner solver) and every constraint within tolerance
    message: scipy's message (of the last inner solve), plus ours when constraints are not met
    nit: iterations summed over inner solves; nfev: objective evaluations (FD ones included)
    fun: final J (kg²·m²/s²); initial_fun: J(x0)
    max_length_violation: worst |ℓ − d0| / d0 − ε over frames and pairs, clipped at 0 (fraction of d0)
    max_speed_violation: worst speed excess beyond [v_min, v_max], m/s (0 when within)
    max_offset_violation: worst ‖relative COM offset‖ / d0 − δ, clipped at 0 (fraction of d0)
    method: the method name; outer: outer (penalty) rounds; raw: last scipy OptimizeResult
    timings: {"solve": seconds}
    violations: {constraint name: worst normalised violation (≤ 0: met)} over every constraint of
        the problem's Program, measured at x by the one definition (convex's `violation`)
    enforced: the names of the constraints the backend held (every one it was given: a backend
        refuses a problem with one it cannot hold)
    """

    x: np.ndarray
    success: bool
    message: str
    nit: int
    nfev: int
    fun: float
    initial_fun: float
    max_length_violation: float
    max_speed_violation: float
    max_offset_violation: float
    method: str
    outer: int
    raw: object = field(repr=False)
    timings: dict = field(default_factory=dict)
    violations: dict = field(default_factory=dict)
    enforced: tuple = ()


# ---------------------------------------------------------------------- normalised constraints
class _Constraints:
    """The constraints as g ≤ 0 (normalised, see module docstring) with vector-Jacobian products."""

    def __init__(self, problem: MomentumProblem):
        self.p = problem
        vmax = problem.v_max
        self.hi = np.isfinite(vmax)                                        # (S,)
        self.vscale = problem.speed_scale
        self.lo = problem.v_min > 0
        self.any = len(problem.adjacency) > 0 or self.hi.any() or self.lo.any()

    def values(self, x, velocities=None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """g_length (F, pairs), g_speed_max (F, S), g_speed_min (F, S), g_offset (F, pairs); −inf where
        a bound is absent."""
        p = self.p
        v = p.velocities(x) if velocities is None else velocities
        speed = np.sqrt((v ** 2).sum(axis=-1) + 1e-24)
        c_len = p.length_constraint(x)
        g_hi = np.where(self.hi, (speed - np.where(self.hi, p.v_max, 0.0)) / self.vscale, -np.inf)
        g_lo = np.where(self.lo, (p.v_min - speed) / self.vscale, -np.inf)
        g_off = p.offset_constraint(x) - 1.0 if p.has_offsets else np.full(c_len.shape, -np.inf)
        return np.abs(c_len) - 1.0, g_hi, g_lo, g_off

    def worst(self, x) -> float:
        return float(max((g.max(initial=-np.inf) for g in self.values(x)), default=-np.inf))

    def vjp(self, x, w_len, w_hi, w_lo, w_off=None, velocities=None, speed_only_dv=False) -> np.ndarray:
        """Σ w · ∇g for weights shaped like values(); with speed_only_dv, the speed part is returned
        as a velocity-space gradient (F, S, 3) still to be multiplied by Dᵀ (second item)."""
        p = self.p
        sign = np.sign(p.length_constraint(x))
        out = p.length_vjp(x, w_len * sign) if w_len.size else np.zeros(p.x0.shape)
        if w_off is not None and w_off.size and p.has_offsets:
            out = out + p.offset_vjp(x, w_off)
        v = p.velocities(x) if velocities is None else velocities
        speed = np.sqrt((v ** 2).sum(axis=-1) + 1e-24)
        dv = ((w_hi - w_lo) / self.vscale / speed)[..., None] * v
        if speed_only_dv:
            return out, dv
        return out + p._dt(dv)


def penalty(problem: MomentumProblem, x, weight: float, multipliers=None, scale: float = 1.0,
            constraints: "_Constraints | None" = None) -> tuple[float, np.ndarray, list]:
    """The penalised objective the penalty methods minimise, its exact gradient, and the shifted multipliers.

    Φ(x) = J(x) / scale + Σ_c [max(0, y_c + μ g_c(x))² − y_c²] / (2μ)   (PHR augmented Lagrangian;
    multipliers None → y = 0, the plain quadratic penalty (μ/2) Σ max(0, g)²),
    with g ≤ 0 the normalised constraints (module docstring). x: (F, S, 3) or flat; weight μ > 0;
    multipliers: [y_length (F, pairs), y_speed_max (F, S), y_speed_min (F, S), y_offset (F, pairs)] or None.
    Returns (Φ, ∇Φ (F, S, 3), [max(0, y + μ g)] — the next multipliers).
    """
    cons = _Constraints(problem) if constraints is None else constraints
    x = problem._x(x)
    v = problem.velocities(x)                                   # the one D product
    g = cons.values(x, v)
    y = [np.zeros(gk.shape) for gk in g] if multipliers is None else multipliers
    shifted = [np.maximum(0.0, yk + weight * gk) for yk, gk in zip(y, g)]
    val = sum(((sk ** 2).sum() - (yk ** 2).sum()) / (2.0 * weight) for sk, yk in zip(shifted, y))
    j, g_v, g_x = problem.value_parts(x, v)
    g_len, g_dv = cons.vjp(x, *shifted, velocities=v, speed_only_dv=True)
    grad = problem._dt(g_v / scale + g_dv) + g_x / scale + g_len
    return float(j) / scale + val, grad, shifted


def _check_options(method: str, options: dict, known: dict) -> dict:
    unknown = sorted(set(options) - set(known))
    if unknown:
        warnings.warn(f"optimise(method={method!r}): ignoring unknown options {unknown}; "
                      f"known: {sorted(known)}", stacklevel=3)
    return {**known, **{k: v for k, v in options.items() if k in known}}


def _result(problem, x, method, success, message, nit, nfev, raw, outer, t0, j0, program=None):
    lv, sv, ov = problem.violations(x)
    program = problem.program() if program is None else program
    violations = constraint_violations(program, problem.operator.coefficients(problem._x(x)).ravel())
    return OptimisationResult(x=problem._x(x).copy(), success=bool(success), message=str(message), nit=int(nit),
                              nfev=int(nfev), fun=problem.J(x), initial_fun=j0, max_length_violation=lv,
                              max_speed_violation=sv, max_offset_violation=ov, method=method,
                              outer=int(outer), raw=raw,
                              timings={"solve": time.perf_counter() - t0}, violations=violations,
                              enforced=tuple(c.name for c in program.constraints))


def constraint_violations(program, z) -> dict:
    """{constraint name: worst normalised violation at z (≤ 0: met; −inf: no active item)}."""
    out = {}
    for c in program.constraints:
        worst = float(np.max(c.violation(z), initial=-np.inf))
        out[c.name] = max(out.get(c.name, -np.inf), worst)
    return out


# ---------------------------------------------------------------------- penalty family
_PENALTY_OPTIONS = {"tol": DEFAULT_TOL, "maxiter": 5000, "max_outer": 14, "weight": 1e-3,
                    "growth": 10.0, "ftol": 1e-10, "gtol": 1e-8, "maxcor": 30, "x_start": None,
                    "time_limit": None, "precondition": "auto"}


def _bfgs(problem: MomentumProblem, program=None, **options) -> OptimisationResult:
    """The paper's method: L-BFGS-B on J plus quadratic penalties of rising weight (no multipliers)."""
    method = "bfgs"
    o = _check_options(method, options, _PENALTY_OPTIONS)
    t0 = time.perf_counter()
    j0 = problem.J(problem.x0)
    scale = j0 if j0 > 0 else 1.0
    cons = _Constraints(problem)
    x = problem.x0.ravel().copy() if o["x_start"] is None else np.asarray(o["x_start"], np.float64).ravel().copy()
    shapes = [g.shape for g in cons.values(x)]
    pre = o["precondition"]
    if pre == "auto":   # full whitening over-amplifies the penalties when the offset bound is active
        pre = 1e3       # (docs/benchmarks.md): a cap of 1e3 serves horse -> camel and the samples
    if pre:
        white = problem.whitening()
        if pre is not True:
            white = white.capped(float(pre))
        root = np.sqrt(scale)
        to_x = lambda z, base: base + root * white.apply(z).ravel()          # noqa: E731
        to_z_grad = lambda g: root * white.apply_t(g).ravel()                # noqa: E731
    else:
        to_x = lambda z, base: base + z                                      # noqa: E731
        to_z_grad = lambda g: np.asarray(g).ravel()                          # noqa: E731
    y = [np.zeros(s) for s in shapes]                  # the plain penalty: no multipliers
    mu = float(o["weight"])
    nit = nfev = 0
    raw = None
    outer = 0
    capped = False

    def callback(intermediate_result):
        nonlocal capped
        if o["time_limit"] is not None and time.perf_counter() - t0 > o["time_limit"]:
            capped = True
            raise StopIteration
    for outer in range(1, int(o["max_outer"]) + 1):
        def phi(z, mu=mu, y=y, base=x):
            val, grad, _ = penalty(problem, to_x(z, base), mu, y, scale, cons)
            return val, to_z_grad(grad)

        opts = {"maxiter": o["maxiter"], "ftol": o["ftol"], "gtol": o["gtol"], "maxcor": o["maxcor"]}
        raw = so.minimize(phi, np.zeros_like(x), jac=True, method="L-BFGS-B", options=opts, callback=callback)
        x = to_x(raw.x, x)
        nit += int(raw.nit)
        nfev += int(raw.nfev)
        if not cons.any or capped:
            break
        g = cons.values(x)
        worst = float(max(gk.max(initial=-np.inf) for gk in g))
        if worst <= o["tol"]:
            break
        mu *= o["growth"]
    worst = cons.worst(x) if cons.any else -np.inf
    ok = bool(raw.success) and worst <= o["tol"] and not capped
    message = raw.message if isinstance(raw.message, str) else str(raw.message)
    if capped:
        message += f"; stopped at the time cap of {o['time_limit']} s"
    if worst > o["tol"]:
        message += f"; constraints not met after {outer} penalty rounds (worst normalised violation {worst:.3g})"
    return _result(problem, x, method, ok, message, nit, nfev, raw, outer, t0, j0, program)


# ---------------------------------------------------------------------- sequential convex
_SOCP_OPTIONS = {"tol": DEFAULT_TOL, "rtol": 1e-7, "max_rounds": 30, "screen": 0.5, "time_limit": None,
                 "max_iter": 200, "x_start": None}


def _socp(problem: MomentumProblem, program=None, **options) -> OptimisationResult:
    """J's terms and the constraint set as a sequence of sparse second-order cone programs (convex.solve).

    x_start: (F, S, 3) positions to start the sequence from instead of x0 (another solver's
    result: the restrictions and the screened items are then nearly the final ones, so few cone
    programs are solved)."""
    from .convex import solve

    o = _check_options("socp", options, _SOCP_OPTIONS)
    t0 = time.perf_counter()
    program = problem.program() if program is None else program
    start = o.pop("x_start")
    z0 = program.z0 if start is None else problem.operator.coefficients(start).ravel()
    res = solve(program.terms, program.constraints, z0, **o)
    x = program.positions(res.z)
    message = res.message
    if not res.success and "relax it with" not in message:   # name what it was still working on
        from .convex import blocking

        found = blocking(program.constraints, res.z, o["tol"])
        if found:
            message += ": " + "; ".join(b.describe() for b in found[:3])
    out = _result(problem, x, "socp", res.success, message, res.iterations, res.solves, res, res.rounds,
                  t0, problem.J(problem.x0), program)
    return out


#: with the ground's terms ADMM runs for at most GROUND_ADMM_STEPS steps (SMALL_GROUND_ADMM_STEPS
#: for problems of at most SMALL_GROUND_PROBLEM variables), then, when it has not settled, the cone
#: solver solves the problem from its point. On the shared horse's 48-frame variants ADMM settles
#: in 10-16 s where the cone solver takes 50-120 s; on the sample walk it does not settle in
#: 10 000 steps, and the cone solver, on a small problem, is quicker than the steps left
#: (docs/method.md, "The ground")
SMALL_GROUND_PROBLEM = 6000
SMALL_GROUND_ADMM_STEPS = 4000
GROUND_ADMM_STEPS = 10000

_ADMM_OPTIONS = {"tol": DEFAULT_TOL, "rtol": 1e-6, "max_iter": 20000, "max_rounds": 10, "time_limit": None,
                 "alpha": 1.6, "check_every": 20, "x_start": None, "warm": None}


def _admm(problem: MomentumProblem, program=None, **options) -> OptimisationResult:
    """Operator splitting with one structured factorisation (splitting.solve_admm)."""
    from .admm import SingularSplitting, solve_admm

    o = _check_options("admm", options, _ADMM_OPTIONS)
    t0 = time.perf_counter()
    extra = bool(problem.extra or problem.extra_terms)
    capped = o["time_limit"] is not None or o["max_iter"] != _ADMM_OPTIONS["max_iter"]
    if extra and not capped:
        o["max_iter"] = SMALL_GROUND_ADMM_STEPS if problem.size <= SMALL_GROUND_PROBLEM else GROUND_ADMM_STEPS
    try:
        res = solve_admm(problem, **o)
    except SingularSplitting:            # the cone solver holds every item ADMM holds
        o_cone = {k: o[k] for k in ("time_limit", "x_start") if o[k] is not None}
        out = _socp(problem, program=program, **o_cone)
        return dataclasses.replace(out, timings={"solve": time.perf_counter() - t0},
                                   message=f"{out.message} (the cone solver: ADMM's matrix is singular to "
                                           "working precision)")
    if not res.success and extra and not capped:
        # the ground's terms can make the splitting slow (a strong --ballistic-weight): the cone
        # solver then solves the same problem, and the result says so (not when the caller
        # capped the solver: a capped run stops as asked)
        out = _socp(problem, program=program, x_start=res.x)
        return dataclasses.replace(out, message=f"{out.message} (by the cone solver from where {res.message})",
                                   timings={"solve": time.perf_counter() - t0})
    x, message = res.x, res.message
    if res.success and problem.J(x) > problem.J(problem.x0) and max(problem.violations(problem.x0)) == 0.0:
        x, message = problem.x0.copy(), message + "; the start was already optimal to rounding"
    if not res.success:                  # name what blocks it: constraint, segment, frames, option
        from .convex import blocking

        program = problem.program() if program is None else program
        found = blocking(program.constraints, problem.operator.coefficients(x).ravel(), o["tol"])
        if found:
            message += ": " + "; ".join(b.describe() for b in found[:3])
    return _result(problem, x, "admm", res.success, message, res.iterations, res.iterations, res,
                   res.rounds, t0, problem.J(problem.x0), program)


@dataclass(frozen=True)
class Backend:
    """A solver of a Program: its name, the function, and what it holds: {form (convex.FORMS):
    the kinds of term and constraint of that form it holds (convex classes), or None for all}."""

    name: str
    solve: Callable[..., OptimisationResult]
    holds: dict
    summary: str

    def can_hold(self, item) -> bool:
        if item.form not in self.holds:
            return False
        kinds = self.holds[item.form]
        return kinds is None or isinstance(item, kinds)


def _backends() -> dict:
    from .convex import AtLeast, LeastSquares, NormAtMost
    from .nonlinear import Box, Inequality, ResidualTerm, solve_lm

    return {b.name: b for b in (
        # admm: its own structured blocks, and general convex items exactly (admm._Extra, factored directly);
        # a general non-convex item (a NormAtLeast of another model) it does not hold
        Backend("admm", _admm, {"momentum": None, "general": (LeastSquares, NormAtMost, AtLeast)},
                "operator splitting with one structured factorisation (the default)"),
        Backend("socp", _socp, {"momentum": None, "general": None}, "Clarabel's interior-point cone solver (exact)"),
        Backend("bfgs", _bfgs, {"momentum": None},
                "the paper's: L-BFGS-B on quadratic penalties of the COM model's own bounds"),
        # lm: nonlinear residual blocks under box bounds (solvers.nonlinear: the articulated model's)
        Backend("lm", solve_lm, {"nonlinear": (ResidualTerm, Box, Inequality)},
                "bounded Levenberg-Marquardt on nonlinear residuals, inequalities by augmented Lagrangian "
                "(the articulated model's)"),
    )}


BACKENDS: dict[str, Backend] = _backends()
METHODS = tuple(BACKENDS)
DEFAULT_METHOD = "admm"


def unheld(program, method: str) -> list:
    """The terms and constraints of `program` that backend `method` cannot hold (empty: it holds all)."""
    backend = BACKENDS[method]
    return [item for item in (*program.terms, *program.constraints, *getattr(program, "inequalities", ()))
            if not backend.can_hold(item)]


def require(program, method: str) -> None:
    """Refuse (OptionError) when backend `method` cannot hold every term and constraint of `program`;
    the message names them, the options that turn them off, and the backends that hold them."""
    missing = unheld(program, method)
    if not missing:
        return
    names = sorted({item.name for item in missing})
    options = sorted({item.option for item in missing if getattr(item, "option", None)})
    holders = [name for name in METHODS if not unheld(program, name)]
    raise OptionError(f"--method {method} cannot hold {', '.join(names)} (it holds only "
                      f"{' and '.join(sorted(BACKENDS[method].holds))}-form terms and constraints): use --method "
                      f"{' or '.join(holders)}, or leave them out (--no-ground"
                      + (f"; their options: {', '.join(options)})" if options else ")"))


def methods_for(form: str) -> tuple:
    """The backends that hold items of `form` (convex.FORMS), in BACKENDS' order."""
    return tuple(name for name, b in BACKENDS.items() if form in b.holds)


def optimise(problem, method: str = DEFAULT_METHOD, **options):
    """Minimise problem.J (with its extra terms) under its constraints, starting from problem.x0.

    method: a key of BACKENDS (see the module docstring); a backend that cannot hold one of the
    problem's terms or constraints refuses (OptionError, see :func:`require`). Options (unknown
    ones are warned about):
      "bfgs": tol (normalised violation bound, 1e-3), maxiter (per inner solve, 5000), max_outer
        (14), weight (first penalty weight μ on J/J(x0), 1e-3: a stiff first penalty makes the
        inner problems badly conditioned), growth (×10), ftol (1e-10), gtol (1e-8), maxcor
        (L-BFGS memory, 30), x_start ((F, S, 3) start instead of x0), time_limit (seconds; stop
        with success=False once exceeded), precondition (True: solve in whitened variables
        x = x_ref + √J(x0) · T z with Tᵀ H T = I, H the constant Hessian of J — see
        objective.Whitening; J alone is then solved in one or two iterations; a number κ: the
        whitening capped at condition κ (Whitening.capped); False: plain x; "auto" (default):
        κ = 1e3 — full whitening amplifies the slowest modes so much that active constraint
        penalties become ill-conditioned (measured on horse → camel and the sample stages with
        the offset constraint active));
      "admm": tol, rtol, max_iter, max_rounds, time_limit, alpha, check_every, x_start (a start
        instead of x0, as bfgs's), warm (an earlier ADMM result's raw.state: its ρ and duals,
        admm.solve_admm);
      "socp": tol, rtol, max_rounds, screen, time_limit, max_iter, x_start;
      "lm": max_iter, tol, outer (augmented-Lagrangian rounds for its inequalities, 6) (problem: a
        models.articulated.ArticulatedProblem).
    Returns an OptimisationResult, or for "lm" a solvers.nonlinear.NonlinearResult (each with its
    `violations` by constraint name and its `enforced` names); a run that does not converge has
    success=False.
    """
    if method not in BACKENDS:
        raise ValueError(f"optimise: unknown method {method!r}; choose one of {sorted(METHODS)}")
    program = problem.program()
    require(program, method)
    return BACKENDS[method].solve(problem, program=program, **options)

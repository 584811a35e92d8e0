"""A problem as a sum of least-squares terms and a set of norm constraints, solved as a sequence of
sparse convex (second-order cone) programs with Clarabel.

Variables z are one flat float64 vector. Each term is ``|A z − b|²`` (a :class:`LeastSquares`);
the objective is their sum. Each constraint is a family of 3-vector norm bounds, one item per
(frame, segment or pair):

  :class:`NormAtMost` ``‖A z − a‖ ≤ r`` — a second-order cone, convex, handed to the solver as it is;
  :class:`NormAtLeast` ``‖A z‖ ≥ r`` — not convex; at the current iterate z_k it is replaced by
      its *convex restriction* ``u_kᵀ A z ≥ r`` with u_k = A z_k / ‖A z_k‖. Since ‖y‖ ≥ uᵀy for any
      unit u, every point that meets the restriction meets the bound;
  :class:`AtLeast` ``aᵀ z ≥ b`` — a half-space per scalar item, convex.

:func:`solve` iterates: restrict the non-convex items at z_k, solve the cone program, move to its
solution. z_k is feasible for the restriction made at z_k, so J never increases and every iterate
is feasible: no trust region or merit function is needed (the convex-concave procedure). It stops
when J falls by less than ``rtol`` of J(z₀) in a round.

Only items near their bound go to the solver: the items within ``screen`` of their bound at the
start, plus any item that a subproblem's solution violates (the subproblem is then solved again
with it). An item left out is checked at every solution, so the final point meets every item.
For a convex problem this is exact: the optimum of a subset of the constraints that meets all of
them is the optimum of all of them.

A new term or constraint (ground contact, angular momentum, joint limits) is one more object in
the lists; the solver does not change.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

__all__ = ["LeastSquares", "NormAtMost", "NormAtLeast", "AtLeast", "ConvexResult", "solve", "blocking",
           "Blocked", "FORMS"]

_TINY = 1e-12
#: what a term or constraint is made of, for the backends' declarations (solvers.backends.BACKENDS):
#: "momentum", the COM model's own (its structure known to the problem); "general", any sparse one;
#: "nonlinear", residual blocks and box bounds of a nonlinear program (solvers.nonlinear)
FORMS = ("momentum", "general", "nonlinear")


@dataclass(frozen=True)
class LeastSquares:
    """A term |A z − b|²: A (rows, n) sparse, b (rows,).

    dense_coupling: A's rows each touch many variables (AᵀA would be dense, e.g. a total momentum
    over all segments); the solver then introduces r = A z as variables instead of forming AᵀA.
    kron: (T, w) when A = T ⊗ wᵀ ⊗ I₃ on z = c.ravel(), c (frames, segments, 3): T (rows, frames)
        sparse, w (segments,) (a weighted sum over segments, e.g. the body COM's acceleration);
        splitting.solve_admm then takes the term exactly (a low-rank update of its factorisation)
    form: FORMS entry: "momentum" for the COM model's own terms (objective.MomentumProblem.program),
        whose structure a backend may exploit; "general" for any other sparse term
    """

    name: str
    A: sp.csr_matrix
    b: np.ndarray
    dense_coupling: bool = False
    kron: tuple | None = None
    form: str = "general"

    def value(self, z: np.ndarray) -> float:
        r = self.A @ z - self.b
        return float(r @ r)


@dataclass(frozen=True)
class _Items:
    """A constraint's items i = (frame, column).

    name: what the constraint is ("speed_max", ...); option: the run option that relaxes it
    labels: names of the columns (segments or pairs); shape: (frames, columns)
    A: sparse rows of the items; bound: (items,) per item
    scale: (items,) what a normalised violation is measured in (e.g. ε d0 for a length band)
    form: FORMS entry, as for LeastSquares ("momentum": the COM model's own length, offset and
        speed bounds; "general": any other, e.g. the ground's)
    """

    name: str
    option: str
    labels: tuple
    shape: tuple
    A: sp.csr_matrix
    bound: np.ndarray
    scale: np.ndarray
    form: str = dataclasses.field(default="general", kw_only=True)


@dataclass(frozen=True)
class _Norms(_Items):
    """A norm bound on 3-vectors y_i = (A z)[3i:3i+3] (− a_i): A (3·items, n), rows item-major;
    bound r_i ≥ 0 (inf: no bound)."""

    def vectors(self, z: np.ndarray) -> np.ndarray:
        return (self.A @ z).reshape(-1, 3)

    def active_items(self) -> np.ndarray:
        return np.flatnonzero(np.isfinite(self.bound) & (self.bound > 0))

    def _rows(self, items: np.ndarray) -> sp.csr_matrix:
        return self.A[(3 * items[:, None] + np.arange(3)).ravel()]


@dataclass(frozen=True)
class NormAtMost(_Norms):
    """‖A z − a‖ ≤ r per item; a: (items, 3) centres (zeros for a plain norm bound)."""

    centre: np.ndarray = None
    convex = True

    def norms(self, z):
        y = self.vectors(z) - (0.0 if self.centre is None else self.centre)
        return np.sqrt((y ** 2).sum(axis=1))

    def violation(self, z) -> np.ndarray:
        """(‖·‖ − r) / scale per item (≤ 0 when met)."""
        return np.where(np.isfinite(self.bound), (self.norms(z) - self.bound) / self.scale, -np.inf)

    def cones(self, z, items):
        """Clarabel rows: per item s = (r, a − A z) in the second-order cone."""
        k = items.size
        rows = self._rows(items).tocoo()
        new_rows = 4 * (rows.row // 3) + 1 + rows.row % 3
        A = sp.csr_matrix((rows.data, (new_rows, rows.col)), shape=(4 * k, self.A.shape[1]))
        b = np.zeros((k, 4))
        b[:, 0] = self.bound[items]
        if self.centre is not None:
            b[:, 1:] = self.centre[items]
        return A, b.ravel(), ("soc", k)


@dataclass(frozen=True)
class NormAtLeast(_Norms):
    """‖A z‖ ≥ r per item (not convex: restricted to u_kᵀ A z ≥ r at each iterate)."""

    convex = False

    def norms(self, z):
        return np.sqrt((self.vectors(z) ** 2).sum(axis=1))

    def violation(self, z) -> np.ndarray:
        return np.where(self.bound > 0, (self.bound - self.norms(z)) / self.scale, -np.inf)

    def cones(self, z, items):
        """Clarabel rows: −u_kᵀ A z + s = −r, s ≥ 0 (u_k the current direction)."""
        y = self.vectors(z)[items]
        u = y / np.maximum(np.sqrt((y ** 2).sum(axis=1)), _TINY)[:, None]
        rows = self._rows(items).tocoo()
        A = sp.csr_matrix((-rows.data * u.ravel()[rows.row], (rows.row // 3, rows.col)),
                          shape=(items.size, self.A.shape[1]))
        return A, -self.bound[items], ("nonneg", items.size)


@dataclass(frozen=True)
class AtLeast(_Items):
    """aᵢᵀ z ≥ bᵢ per item: a half-space, convex (ground penetration, balance).

    A: (items, n) sparse, one row per item; bound: (items,) b_i (−inf: no bound)."""

    convex = True

    def active_items(self) -> np.ndarray:
        return np.flatnonzero(np.isfinite(self.bound))

    def violation(self, z) -> np.ndarray:
        return np.where(np.isfinite(self.bound), (self.bound - self.A @ z) / self.scale, -np.inf)

    def cones(self, z, items):
        """Clarabel rows: −a_iᵀ z + s = −b_i, s ≥ 0."""
        return -self.A[items], -self.bound[items], ("nonneg", items.size)


@dataclass(frozen=True)
class Blocked:
    """Where a constraint blocks: the constraint, its option, the column label, frames, how far."""

    constraint: str
    option: str
    label: str
    frames: tuple
    violation: float

    def describe(self) -> str:
        f = self.frames
        span = f"frame {f[0]}" if len(f) == 1 else f"frames {f[0]}-{f[-1]}" if f[-1] - f[0] + 1 == len(f) \
            else "frames " + ", ".join(str(x) for x in f[:6]) + (" ..." if len(f) > 6 else "")
        how = (f"violated by {self.violation:.3g} of its band" if self.violation > 0
               else "at its bound")
        return f"{self.constraint} on {self.label!r} at {span} ({how}); relax it with {self.option}"


@dataclass(frozen=True)
class ConvexResult:
    """z: the solution; success; message; rounds: convex restrictions solved; solves: cone programs
    solved (restrictions plus re-solves after screening); iterations: interior-point iterations in
    all; fun / initial_fun: J; terms: {name: value}; worst: {constraint: worst normalised violation};
    blocked: Blocked items when it failed; items: {constraint: items handed to the solver at the end}."""

    z: np.ndarray
    success: bool
    message: str
    rounds: int
    solves: int
    iterations: int
    fun: float
    initial_fun: float
    terms: dict
    worst: dict
    blocked: tuple = ()
    items: dict = field(default_factory=dict)
    seconds: float = 0.0


#: a term whose AᵀA would hold more than this many times the nonzeros of A (and its rows) enters
#: the cone program through r = A z (as dense_coupling asks): the angular term's rows each touch
#: three frames of every segment (its AᵀA: 560 000 nonzeros of the sample gallop's 1728²; the
#: cone solve 9.5-9.8 s against 10.7-10.8 s with it in P)
COUPLING_RATIO = 4.0


def _objective(terms, n, scale):
    """Clarabel's P (upper triangle, CSC) and q over [z, r], the total variable count, and the
    equality rows r − A z = 0 of the terms that couple densely (dense_coupling, or an AᵀA more
    than COUPLING_RATIO times as full as A)."""
    eq_rows, aux = [], 0
    P = sp.csr_matrix((n, n))
    q = np.zeros(n)
    coupled = []
    for term in terms:
        gram = None if term.dense_coupling else (term.A.T @ term.A).tocsr()
        if gram is None or gram.nnz > COUPLING_RATIO * (term.A.nnz + term.A.shape[0]):
            coupled.append(term)
            aux += term.A.shape[0]
            continue
        P = P + 2.0 * gram / scale
        q = q - 2.0 * (term.A.T @ term.b) / scale
    extra = []
    offset = n
    for term in coupled:
        rows = term.A.shape[0]
        extra.append((term, offset, rows))
        offset += rows
    total = n + aux
    P_full = sp.block_diag([P, sp.identity(aux) * (2.0 / scale)], format="csc") if aux else P.tocsc()
    q_full = np.concatenate([q] + [-2.0 * t.b / scale for t, _, _ in extra]) if aux else q
    for term, start, rows in extra:       # r − A z = 0 (zero cone)
        sel = sp.csr_matrix((np.ones(rows), (np.arange(rows), start + np.arange(rows))), shape=(rows, total))
        eq_rows.append(sel - sp.hstack([term.A, sp.csr_matrix((rows, aux))]).tocsr())
    return sp.triu(P_full, format="csc"), q_full, total, eq_rows


def _subproblem(P, q, total, eq_rows, constraints, z, items, settings):
    import clarabel

    A_parts, b_parts, cones = [], [], []
    for rows in eq_rows:
        A_parts.append(rows)
        b_parts.append(np.zeros(rows.shape[0]))
        cones.append(clarabel.ZeroConeT(rows.shape[0]))
    n = z.size
    for con in constraints:
        sel = items[con.name]
        if not sel.size:
            continue
        A, b, (kind, k) = con.cones(z, sel)
        A_parts.append(sp.hstack([A, sp.csr_matrix((A.shape[0], total - n))]).tocsr() if total > n else A)
        b_parts.append(b)
        if kind == "soc":
            cones.extend(clarabel.SecondOrderConeT(4) for _ in range(k))
        else:
            cones.append(clarabel.NonnegativeConeT(k))
    if A_parts:
        A = sp.vstack(A_parts, format="csc")
        b = np.concatenate(b_parts)
    else:
        A = sp.csc_matrix((0, total))
        b = np.zeros(0)
    solver = clarabel.DefaultSolver(P, q, A, b, cones, settings)
    return solver.solve()


def _locate(con, viol: np.ndarray, tol: float) -> Blocked | None:
    """The column with the worst violation of con and the frames where it exceeds tol."""
    if not np.isfinite(viol).any() or viol.max() <= tol:
        return None
    grid = viol.reshape(con.shape)
    f, col = np.unravel_index(int(np.argmax(grid)), grid.shape)
    frames = tuple(int(x) for x in np.flatnonzero(grid[:, col] > tol))
    return Blocked(con.name, con.option, str(con.labels[col]), frames, float(grid[f, col]))


def blocking(constraints, z: np.ndarray, tol: float) -> list:
    """What blocks a run at z: per constraint, the column with the worst violation beyond tol and
    its frames (Blocked, worst first); when nothing is violated, the items at their bounds."""
    found = [b for c in constraints if (b := _locate(c, c.violation(z), tol)) is not None]
    if not found:
        found = [b for c in constraints if (b := _locate(c, c.violation(z), -0.01)) is not None]
    return sorted(found, key=lambda b: -b.violation)


def solve(terms, constraints, z0: np.ndarray, *, tol: float = 1e-3, rtol: float = 1e-7,
          max_rounds: int = 30, screen: float = 0.5, time_limit: float | None = None,
          max_iter: int = 200) -> ConvexResult:
    """Minimise Σ terms subject to every constraint, starting at z0 (see the module docstring).

    tol: the largest normalised violation accepted (violation / the constraint's scale);
    rtol: stop when a round lowers J by less than rtol · J(z0);
    screen: the items whose normalised violation at the start is above −screen (within screen
        of their bound, in units of the constraint's scale) go to the solver from the start;
    time_limit: seconds; stop unconverged once exceeded.
    A subproblem the solver cannot solve (infeasible start, numerical trouble) ends the run with
    success False and a message naming the blocking constraint, column and frames.
    """
    import clarabel

    t0 = time.perf_counter()
    z = np.asarray(z0, dtype=np.float64).copy()
    n = z.size
    j0 = float(sum(t.value(z) for t in terms))
    scale = j0 if j0 > 1e-9 else 1.0          # a start already at J ≈ 0 must not blow the scaling up
    P, q, total, eq_rows = _objective(terms, n, scale)
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.max_iter = int(max_iter)
    settings.presolve_enable = True
    items = {}
    for con in constraints:
        cand = con.active_items()
        items[con.name] = cand[con.violation(z)[cand] > -screen] if cand.size else cand
    rounds = solves = iters = 0
    message = "converged"
    success = True
    j = j0
    blocked: list[Blocked] = []

    def worst_of(point):
        return {c.name: float(np.max(c.violation(point), initial=-np.inf)) for c in constraints}

    start_worst = worst_of(z)
    while rounds < max_rounds:
        rounds += 1
        while True:
            sol = _subproblem(P, q, total, eq_rows, constraints, z, items, settings)
            solves += 1
            iters += int(sol.iterations)
            status = str(sol.status)
            if "Solved" not in status:
                break
            z_new = np.asarray(sol.x)[:n]
            added = False
            for con in constraints:
                cand = con.active_items()
                v = con.violation(z_new)[cand]
                new = np.setdiff1d(cand[v > 0.5 * tol], items[con.name], assume_unique=True)
                if new.size:
                    items[con.name] = np.union1d(items[con.name], new)
                    added = True
            if not added:
                break
        if "Solved" not in status:
            success = False
            message = (f"the cone solver stopped with {status} in round {rounds}"
                       + ("" if rounds > 1 else " (the start itself is outside the constraints)"
                          if max(start_worst.values(), default=-np.inf) > tol else ""))
            blocked = blocking(constraints, z, tol)
            break
        z = z_new
        j_new = float(sum(t.value(z) for t in terms))
        drop = j - j_new
        j = j_new
        if time_limit is not None and time.perf_counter() - t0 > time_limit:
            success = False
            message = f"stopped at the time limit of {time_limit:g} s after {rounds} rounds"
            break
        if not any(not c.convex and items[c.name].size for c in constraints) or drop <= rtol * scale:
            break
    else:
        success = False
        message = f"not converged in {max_rounds} rounds"
    worst = worst_of(z)
    if success and max(worst.values(), default=-np.inf) > tol:
        success = False
        message = "constraints not met"
        blocked = blocking(constraints, z, tol)
    if blocked:
        message += ": " + "; ".join(b.describe() for b in blocked)
    return ConvexResult(z=z, success=success, message=message, rounds=rounds, solves=solves, iterations=iters,
                        fun=j, initial_fun=j0, terms={t.name: t.value(z) for t in terms}, worst=worst,
                        blocked=tuple(blocked), items={k: int(v.size) for k, v in items.items()},
                        seconds=time.perf_counter() - t0)


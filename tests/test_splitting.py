"""Tests of the solvers on the momentum problem: the splitting (default), the cone programs, the
projections, and what a failure says."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from numpy.testing import assert_allclose

sys.path.insert(0, str(Path(__file__).resolve().parent / "benchmarks"))

from bench_optimisation import synthetic_gallop  # noqa: E402
from usd_retarget.models.momentum import MomentumProblem  # noqa: E402
from usd_retarget.solvers.backends import optimise  # noqa: E402
from usd_retarget.solvers.admm import project_ball_halfspace  # noqa: E402


def test_projection_onto_ball_and_half_space_is_the_nearest_feasible_point():
    rng = np.random.default_rng(0)
    n = 500
    y = rng.normal(size=(n, 3)) * 2
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1)[:, None]
    r, lo = np.full(n, 1.0), np.full(n, 0.5)
    out = project_ball_halfspace(y, 0.0, r, u, lo)
    assert (np.linalg.norm(out, axis=1) <= 1 + 1e-9).all() and ((out * u).sum(axis=1) >= 0.5 - 1e-9).all()
    samples = rng.normal(size=(n, 2000, 3))
    samples /= np.maximum(1.0, np.linalg.norm(samples, axis=2))[..., None]
    ok = np.einsum("ijk,ik->ij", samples, u) >= 0.5
    dist = np.where(ok, np.linalg.norm(samples - y[:, None], axis=2), np.inf)
    assert (np.linalg.norm(out - y, axis=1) <= dist.min(axis=1) + 1e-9).all()
    centre = rng.normal(size=(n, 3))
    ball = project_ball_halfspace(y, centre, r)
    assert np.allclose(np.linalg.norm(ball - centre, axis=1), np.minimum(np.linalg.norm(y - centre, axis=1), 1.0))


@pytest.mark.parametrize("frames,segments", [(24, 14), (96, 8)])
def test_splitting_reaches_the_cone_programs_optimum(frames, segments):
    prob = synthetic_gallop(frames, segments)
    admm = optimise(prob, "admm")
    exact = optimise(prob, "socp")
    assert admm.success and exact.success, (admm.message, exact.message)
    assert admm.fun == pytest.approx(exact.fun, rel=2e-4)
    assert admm.fun < 0.5 * admm.initial_fun
    for res in (admm, exact):
        assert res.max_offset_violation <= 1e-3 * prob.offset_bound
        assert res.max_speed_violation <= 1e-3 * prob.v_max.max()


def test_start_on_a_bound_and_motionless_segments_are_normal():
    """The start on its speed bounds (the bounds are widened to hold it) and a segment that does
    not move at all: neither is a failure."""
    prob = synthetic_gallop(48, 10)
    x0 = prob.x0.copy()
    x0[:, 3] = x0[:, 3].mean(axis=0)                 # segment 3 stands still in the target
    p_goal = prob.p_goal.copy()
    p_goal[:, 3] = 0.0                               # ... and in the goal
    still = MomentumProblem.build(prob.operator, prob.masses, p_goal, p_goal.sum(axis=1), x0, prob.adjacency,
                                  seconds=prob.operator.seconds)
    speeds = np.linalg.norm(still.operator.derivative(x0), axis=-1)
    assert np.isclose(speeds.max(axis=0), still.v_max).any()       # the start touches a bound
    res = optimise(still)
    assert res.success, res.message
    assert res.fun < res.initial_fun
    assert res.max_speed_violation <= 1e-3 * still.v_max[np.isfinite(still.v_max)].max()


def test_a_run_that_cannot_converge_names_constraint_segment_frames_and_option():
    prob = synthetic_gallop(48, 14)
    for method, options in (("admm", {"max_iter": 20}), ("socp", {"max_iter": 2})):
        res = optimise(prob, method, **options)
        assert not res.success
        assert "relax it with --" in res.message
        assert "segment" in res.message and "frame" in res.message


@pytest.mark.parametrize("frames,segments,periodic,pairs,still", [
    (1, 2, False, True, False), (2, 3, False, True, False), (3, 3, True, True, False),
    (24, 1, False, False, False), (24, 4, False, False, False), (24, 4, False, True, True)])
def test_small_and_degenerate_problems(frames, segments, periodic, pairs, still):
    """One frame, two, a three-frame loop, one segment, no adjacency, nothing moving: both cone
    solvers converge, agree, and never end above the start."""
    from usd_retarget.motion.splines import SplineBasis

    rng = np.random.default_rng(frames * 10 + segments)
    t = np.arange(frames) / 24.0
    x0 = np.arange(segments)[None, :, None] * 0.3 + (0.0 if still else 0.05) * rng.normal(size=(frames, segments, 3))
    goal = (0.0 if still else 1.0) * rng.normal(size=(frames, segments, 3))
    adjacency = np.stack([np.arange(segments - 1), np.arange(1, segments)], axis=1) if pairs and segments > 1 else None
    prob = MomentumProblem.build(SplineBasis.of(t, periodic), rng.uniform(1, 5, segments), goal, goal.sum(axis=1), x0,
                                 adjacency, seconds=t)
    admm, exact = optimise(prob, "admm"), optimise(prob, "socp")
    assert admm.success and exact.success, (admm.message, exact.message)
    assert admm.fun <= admm.initial_fun and exact.fun <= exact.initial_fun * (1 + 1e-9) + 1e-20
    assert admm.fun == pytest.approx(exact.fun, rel=1e-3, abs=1e-12)


def test_program_terms_are_J_and_its_constraints_measure_the_problem():
    """MomentumProblem.program(): the terms sum to J at any point, and each constraint's norms
    are the problem's own speeds and relative-COM offsets (the cone solver sees the same problem)."""
    prob = synthetic_gallop(36, 9)
    program = prob.program()
    rng = np.random.default_rng(2)
    x = prob.x0 + 0.01 * rng.normal(size=prob.x0.shape)
    z = prob.operator.coefficients(x).ravel()
    assert_allclose(program.positions(z), x, atol=1e-12)
    assert sum(t.value(z) for t in program.terms) == pytest.approx(prob.J(x), rel=1e-10)
    terms = {t.name: t.value(z) for t in program.terms}
    parts = prob.terms(x)
    for name in ("total", "segment", "regulariser"):
        assert terms[name] == pytest.approx(parts[name], rel=1e-10)
    assert parts["between"] > 0          # the spline's own: J charges motion between the frames
    assert terms["between_total"] + terms["between_segment"] == pytest.approx(parts["between"], rel=1e-10)
    cons = {c.name: c for c in program.constraints}
    assert_allclose(cons["speed_max"].norms(z), prob.speeds(x)[0].ravel(), rtol=1e-9, atol=1e-9)
    assert_allclose(cons["offset"].norms(z), np.linalg.norm(prob.offsets(x), axis=-1).ravel(), atol=1e-12)
    assert "length_max" not in cons            # δ ≤ ε: the offset bound implies the length band


def _with_ground_like_blocks(prob, up=1):
    """The problem plus blocks like the ground's: segment 0 never below its start height
    (AtLeast on positions), segment 1's frame steps along the ground at most 2 cm or their start
    (NormAtMost on steps), and free fall of the body COM in a third of the frames (a kron
    LeastSquares term)."""
    import dataclasses

    import scipy.sparse as sp

    from usd_retarget.solvers.convex import AtLeast, LeastSquares, NormAtMost

    op = prob.operator
    f, s = prob.frames, prob.segments
    n = f * s * 3
    eye_s = sp.identity(s, format="csr")
    pick_up = sp.csr_matrix(([1.0], ([0], [up])), shape=(1, 3))
    lift = sp.kron(op.B, sp.kron(eye_s, pick_up), format="csr")
    low = np.full((f, s), -np.inf)
    low[:, 0] = prob.x0[:, 0, up]
    height = AtLeast("height", "--h", prob.labels, (f, s), lift, low.ravel(), np.full(f * s, 0.01))
    plane = sp.csr_matrix((np.ones(2), ([0, 2], [0, 2])), shape=(3, 3))
    step = (op.B[1:] - op.B[:-1]).tocsr()
    steps = sp.vstack([sp.kron(step, sp.kron(eye_s, plane)), sp.csr_matrix((3 * s, n))], format="csr")
    moved = np.linalg.norm((prob.x0[1:] - prob.x0[:-1])[:, :, [0, 2]], axis=-1)
    bound = np.full((f, s), np.inf)
    bound[:-1, 1] = np.maximum(0.02, moved[:, 1])
    slide = NormAtMost("slide", "--s", prob.labels, (f, s), steps, bound.ravel(), np.full(f * s, 0.005))
    flight = np.arange(0, f, 3)
    share = prob.masses / prob.masses.sum()
    T = (op.B2[flight] * prob.masses.sum() / 24.0).tocsr()
    A = sp.kron(T, sp.kron(sp.csr_matrix(share[None, :]), sp.identity(3)), format="csr")
    g = np.zeros((flight.size, 3))
    g[:, up] = -9.80665 * prob.masses.sum() / 24.0
    fall = LeastSquares("fall", A, g.ravel(), kron=(T, share))
    return dataclasses.replace(prob, extra=(height, slide), extra_terms=(fall,))


def test_splitting_with_ground_like_blocks_reaches_the_cone_programs_optimum():
    """Blocks on positions and frame steps (factored directly, admm._direct_factor) and the exact
    low-rank term: the splitting's optimum is the cone solver's, every block met."""
    from usd_retarget.solvers import convex
    from usd_retarget.solvers.admm import solve_admm

    prob = _with_ground_like_blocks(synthetic_gallop(96, 8))
    program = prob.program()
    split = solve_admm(prob, max_iter=40000)
    exact = convex.solve(program.terms, program.constraints, program.z0)
    assert split.success and exact.success, (split.message, exact.message)
    z = prob.operator.coefficients(split.x).ravel()
    total = sum(t.value(z) for t in program.terms)
    assert total == pytest.approx(exact.fun, rel=2e-3)
    assert total < 0.5 * sum(t.value(program.z0) for t in program.terms)
    for con in program.constraints:
        assert np.max(con.violation(z), initial=-np.inf) <= 1e-3, con.name
    terms = {t.name: t.value(z) for t in program.terms}
    assert terms["fall"] < program.terms[-1].value(program.z0)            # the term pulls toward free fall


@pytest.mark.parametrize("coupled", [False, True])
def test_direct_factorisation_solves_the_whole_matrix(coupled):
    """The per-axis factorisation (admm._direct_factor) solves fixed + Σ ρ P exactly: with blocks
    on one axis (the floor's), on the ground axes alike (skate) and, when coupled, rows mixing two
    axes (balance), on a periodic band; a wrong axis order or a shared LU of unequal blocks fails."""
    import scipy.sparse as sp
    from scipy.sparse.linalg import spsolve

    from usd_retarget.solvers.admm import _direct_factor

    rng = np.random.default_rng(3)
    f, s = 30, 4
    n = f * s * 3
    band = sp.diags([np.full(f, 4.0), np.full(f - 1, -1.0), np.full(f - 1, -1.0)], [0, 1, -1], format="lil")
    band[0, f - 1] = band[f - 1, 0] = -1.0                                     # periodic corners
    seg = rng.normal(size=(s, s))
    fixed = sp.kron(sp.kron(band.tocsr(), sp.csr_matrix(seg @ seg.T + s * np.eye(s))), sp.identity(3), format="csr")

    def rows(axes, k):                                  # k random rows on the given axes, time-local
        out = sp.lil_matrix((k, n))
        for r in range(k):
            t, i = rng.integers(f), rng.integers(s)
            for a in axes:
                out[r, 3 * (s * t + i) + a] = rng.normal()
                out[r, 3 * (s * ((t + 1) % f) + rng.integers(s)) + a] = rng.normal()
        return out.tocsr()

    up = rows([1], 40)
    ground = rows([0], 25)
    ground = sp.vstack([ground, ground[:, np.arange(n).reshape(-1, 3)[:, [2, 1, 0]].ravel()]]).tocsr()  # both axes alike
    parts = [(0.7, (up.T @ up).tocsr()), (1.3, (ground.T @ ground).tocsr())]
    if coupled:
        mix = rows([0, 2], 20)
        parts.append((0.4, (mix.T @ mix).tocsr()))
    M = fixed + sum(r * P for r, P in parts)
    rhs = rng.normal(size=(f, s, 3))
    solve = _direct_factor(fixed, parts)
    assert_allclose(solve(rhs).ravel(), spsolve(M.tocsc(), rhs.ravel()), rtol=1e-9, atol=1e-12)


def _same_optimum(prob):
    """(program, the splitting's z, the cone solver's result): both converged, J within 0.2 %."""
    from usd_retarget.solvers import convex
    from usd_retarget.solvers.admm import solve_admm

    program = prob.program()
    split = solve_admm(prob, max_iter=40000)
    exact = convex.solve(program.terms, program.constraints, program.z0)
    assert split.success and exact.success, (split.message, exact.message)
    z = prob.operator.coefficients(split.x).ravel()
    assert sum(t.value(z) for t in program.terms) == pytest.approx(exact.fun, rel=2e-3)
    return program, z, exact


def _angular_rows(prob):
    """(3F, n) rows of Σ_j m_j r_j × v_j on the control points, r_j the arms from the COMs' mean at x0
    (the angular rows' form: cross products, rows that mix the three axes)."""
    import scipy.sparse as sp

    op, f, s = prob.operator, prob.frames, prob.segments
    arms = prob.masses[None, :, None] * (prob.x0 - prob.x0.mean(axis=1, keepdims=True))
    t, j = np.meshgrid(np.arange(f), np.arange(s), indexing="ij")             # [r]× per (frame, segment)
    entries = ((0, 1, 2, -1.0), (0, 2, 1, 1.0), (1, 0, 2, 1.0), (1, 2, 0, -1.0), (2, 0, 1, -1.0), (2, 1, 0, 1.0))
    cross = sp.csr_matrix((np.concatenate([sign * arms[:, :, k].ravel() for _, _, k, sign in entries]),
                           (np.concatenate([(3 * t + r).ravel() for r, _, _, _ in entries]),
                            np.concatenate([(3 * (s * t + j) + c).ravel() for _, c, _, _ in entries]))),
                          shape=(3 * f, 3 * f * s))
    return (cross @ sp.kron(op.B1, sp.identity(3 * s))).tocsr()


def test_splitting_with_rows_that_mix_the_axes_reaches_the_cone_programs_optimum():
    """A ball on cross products of the velocities (the angular momentum bound's form, rows that mix
    the three axes: admm._Extra's majorant 3 ρ D on each axis, the rest at the last iterate), held
    below its start value: the splitting's optimum is the cone solver's, and the rows are met."""
    import dataclasses

    from usd_retarget.solvers.convex import NormAtMost

    prob = _with_ground_like_blocks(synthetic_gallop(48, 6))
    op, f = prob.operator, prob.frames
    A = _angular_rows(prob)                                                   # Σ_j m_j r_j × v_j
    z0 = op.coefficients(prob.x0).ravel()
    start = np.linalg.norm((A @ z0).reshape(f, 3), axis=1)
    turn = NormAtMost("turn", "--t", ("body",), (f, 1), A, 0.7 * start, np.full(f, 0.01 * start.mean()))
    program, z, exact = _same_optimum(dataclasses.replace(prob, extra=prob.extra + (turn,)))
    for con in program.constraints:
        assert np.max(con.violation(z), initial=-np.inf) <= 1e-3, con.name
    assert np.max(turn.violation(exact.z)) > -0.5                        # the bound is held, not slack


def test_splitting_with_a_term_that_mixes_the_axes_reaches_the_cone_programs_optimum():
    """A least-squares term on cross products of the velocities (the angular term's form: admm._Extra's
    majorant 3 D on each axis in the matrix, the rest at the last iterate) pulling them towards a
    turned goal: the splitting's optimum is the cone solver's, and the term moves it (without the
    linearised difference the splitting would minimise another problem)."""
    import dataclasses

    from usd_retarget.solvers.convex import LeastSquares

    prob = _with_ground_like_blocks(synthetic_gallop(48, 6))
    op, f = prob.operator, prob.frames
    A = _angular_rows(prob)
    z0 = op.coefficients(prob.x0).ravel()
    start = (A @ z0).reshape(f, 3)
    goal = 0.5 * start[:, [1, 2, 0]]                                        # a goal turned off the start
    rate = 3.0 / np.sqrt((start ** 2).sum(axis=1).mean()) * np.sqrt(prob.J(prob.x0) / f)
    turn = LeastSquares("turn", (A * rate).tocsr(), goal.ravel() * rate)
    _, _, exact = _same_optimum(dataclasses.replace(prob, extra_terms=prob.extra_terms + (turn,)))
    assert turn.value(exact.z) < 0.7 * turn.value(z0)                    # the term matters at the optimum


def test_a_warm_start_re_solves_with_a_block_added_in_a_few_steps():
    """The floor's re-solve (com_model._refine_floor): solve_admm from an earlier solve's point and
    state (SplitResult.state: ρ and each block's y and w) with one block added reaches the cone
    solver's optimum of the new problem, every block met, in fewer steps than from the point
    alone (the duals at 0); on the same problem it stops at its first checks."""
    import dataclasses

    import scipy.sparse as sp

    from usd_retarget.solvers import convex
    from usd_retarget.solvers.admm import solve_admm
    from usd_retarget.solvers.convex import AtLeast

    prob = _with_ground_like_blocks(synthetic_gallop(96, 8))
    first = solve_admm(prob, max_iter=40000)
    assert first.success and first.state is not None
    op, f, s = prob.operator, prob.frames, prob.segments
    pick_up = sp.csr_matrix(([1.0], ([0], [1])), shape=(1, 3))
    lift = sp.kron(op.B, sp.kron(sp.identity(s, format="csr"), pick_up), format="csr")
    low = np.full((f, s), -np.inf)
    low[10:20, 2] = first.x[10:20, 2, 1] + 0.001                  # segment 2 up by 1 mm in ten frames
    added = AtLeast("raised", "--r", prob.labels, (f, s), lift, low.ravel(), np.full(f * s, 0.01))
    new = dataclasses.replace(prob, extra=prob.extra + (added,))
    cold = solve_admm(new, max_iter=40000)
    point = solve_admm(new, max_iter=40000, x_start=first.x)
    warm = solve_admm(new, max_iter=40000, x_start=first.x, warm=first.state)
    program = new.program()
    exact = convex.solve(program.terms, program.constraints, program.z0)
    for res in (cold, point, warm):
        assert res.success, res.message
        z = op.coefficients(res.x).ravel()
        assert sum(t.value(z) for t in program.terms) == pytest.approx(exact.fun, rel=2e-3)
        for con in program.constraints:
            assert np.max(con.violation(z), initial=-np.inf) <= 1e-3, con.name
    assert warm.iterations < point.iterations                     # 180 against 240 (and 240 from x0)
    # the same problem again from its own solution and state: it stops as soon as its rule can,
    # two checks (of 20 steps) in each of two restriction rounds
    again = solve_admm(prob, max_iter=40000, x_start=first.x, warm=first.state)
    assert again.success and again.iterations == 4 * 20 < first.iterations

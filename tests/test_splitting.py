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
from usd_retarget.objective import MomentumProblem  # noqa: E402
from usd_retarget.optimisation import optimise  # noqa: E402
from usd_retarget.splitting import project_ball_halfspace  # noqa: E402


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
    from usd_retarget.kinematics import SplineBasis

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
    cons = {c.name: c for c in program.constraints}
    assert_allclose(cons["speed_max"].norms(z), prob.speeds(x)[0].ravel(), rtol=1e-9, atol=1e-9)
    assert_allclose(cons["offset"].norms(z), np.linalg.norm(prob.offsets(x), axis=-1).ravel(), atol=1e-12)
    assert "length_max" not in cons            # δ ≤ ε: the offset bound implies the length band

"""Tests of usd_retarget.optimisation: known optima, penalty gradients, active constraints, every method."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import scipy.optimize as so
from numpy.testing import assert_allclose

from usd_retarget.motion.splines import velocity_operator
from usd_retarget.models.momentum import MomentumProblem, goal_momenta
from usd_retarget.solvers.backends import DEFAULT_METHOD, METHODS, methods_for, optimise, penalty

FRAMES = 16


def two_segments(offset=(0.3, 0.0, 0.0), adjacency=None, speed_bounds=(0.0, np.inf), regularisation=1e-3,
                 frames=FRAMES, offset_bound=np.inf):
    """Two segments; the target starts as the source, but segment 1's goal velocity is off by a constant.

    The optimum then moves segment 1 along a ramp u·(t − t̄) and leaves segment 0 alone.
    """
    seconds = np.arange(frames) / 24.0
    t = seconds[:, None]
    src = np.stack([np.hstack([0.05 * np.sin(6 * t), 0.02 * np.cos(4 * t), 0 * t]),
                    np.hstack([0.5 + 0.08 * np.sin(5 * t + 1), 0 * t, -0.3 + 0.03 * np.sin(7 * t)])], axis=1)
    D = velocity_operator(seconds, periodic=False)
    v_src = (D @ src.reshape(frames, -1)).reshape(src.shape)
    v_goal = v_src.copy()
    v_goal[:, 1] += np.asarray(offset)
    mt = np.array([40.0, 15.0])
    p_goal, P_goal = goal_momenta(v_goal, np.array([30.0, 10.0]), mt, np.array([0, 1]))
    # goal_momenta's total follows the source's own COM; make it consistent with the segments
    P_goal = p_goal.sum(axis=1)
    prob = MomentumProblem.build(D, mt, p_goal, P_goal, src, adjacency, speed_bounds=speed_bounds,
                                 regularisation=regularisation, seconds=seconds, offset_bound=offset_bound)
    ramp = np.asarray(offset)[None, :] * (seconds - seconds.mean())[:, None]
    expected = src.copy()
    expected[:, 1] += ramp
    return prob, expected, v_goal


def test_known_optimum_recovers_goal_velocity():
    prob, expected, v_goal = two_segments(regularisation=1e-9)
    res = optimise(prob)
    assert res.success, res.message
    assert_allclose(prob.velocities(res.x), v_goal, atol=1e-6)
    assert_allclose(res.x, expected, atol=1e-6)                # the regulariser fixes the mean offset
    assert res.fun < 1e-6 * res.initial_fun


def test_default_regulariser_barely_biases_the_optimum():
    prob, expected, v_goal = two_segments(regularisation=1e-3)
    res = optimise(prob)
    assert res.success
    assert_allclose(prob.velocities(res.x), v_goal, atol=1e-2 * 0.3)


def test_penalty_gradient_matches_finite_differences():
    prob, _, _ = two_segments(adjacency=[[0, 1]], speed_bounds=(0.05, 0.2), offset_bound=0.02)
    rng = np.random.default_rng(0)
    for mult in (None, "random"):
        x = prob.x0 + rng.normal(size=prob.x0.shape) * 0.03
        y = None
        if mult:
            y = [rng.uniform(0, 1, (FRAMES, 1)), rng.uniform(0, 1, (FRAMES, 2)), rng.uniform(0, 1, (FRAMES, 2)),
                 rng.uniform(0, 1, (FRAMES, 1))]
        f = lambda xf: penalty(prob, xf, 10.0, y, scale=prob.J(prob.x0))[0]          # noqa: E731
        g = lambda xf: penalty(prob, xf, 10.0, y, scale=prob.J(prob.x0))[1].ravel()  # noqa: E731
        assert penalty(prob, x, 10.0, y)[0] > prob.J(x) - 1e-9 * prob.J(x) or mult      # active constraints add
        err = so.check_grad(f, g, x.ravel(), epsilon=1e-7)
        assert err <= 1e-5 * np.linalg.norm(g(x.ravel()))


def test_length_constraint_holds_when_active():
    # the offset pulls segment 1 away from segment 0: unconstrained, their distance changes by ±u·T/2
    free, _, _ = two_segments(offset=(1.0, 0.0, 0.0))
    unconstrained = optimise(free)
    prob, _, _ = two_segments(offset=(1.0, 0.0, 0.0), adjacency=[[0, 1]])  # the paper's constraints only
    assert prob.violations(unconstrained.x)[0] > 0.1          # it would violate the ±5 % bound
    res = optimise(prob)
    assert res.success, res.message
    assert res.max_length_violation <= 1e-3 * prob.epsilon
    ell = prob.lengths(res.x)[0]
    assert_allclose(np.abs(ell / prob.d0 - 1).max(), prob.epsilon, rtol=2e-3)   # the bound is reached
    assert res.fun > unconstrained.fun and res.fun < res.initial_fun


def test_offset_constraint_holds_when_active():
    # segment 1's ramp moves it past segment 0 along x: the relative COM vector changes by u·T/2
    free, _, _ = two_segments(offset=(0.0, 0.0, 0.6))
    unconstrained = optimise(free)
    prob, _, _ = two_segments(offset=(0.0, 0.0, 0.6), adjacency=[[0, 1]], offset_bound=0.05)
    assert len(prob.adjacency) and prob.violations(unconstrained.x)[2] > 0.05
    for method in ("bfgs", "socp"):
        res = optimise(prob, method)
        assert res.max_offset_violation <= 2e-3 * prob.offset_bound, method
        r = np.linalg.norm(prob.offsets(res.x), axis=-1) / prob.d0
        assert_allclose(r.max(), prob.offset_bound, rtol=5e-3)            # the bound is reached
        assert res.fun > unconstrained.fun and res.fun < res.initial_fun
        # the offset bound implies the paper's length bound (δ ≤ ε)
        assert res.max_length_violation == 0.0


def test_speed_constraint_holds_when_active():
    free, _, v_goal = two_segments(offset=(0.3, 0.0, 0.0))
    v_max = 0.8 * np.linalg.norm(v_goal[:, 1], axis=-1).max()
    prob, _, _ = two_segments(offset=(0.3, 0.0, 0.0), speed_bounds=(0.0, v_max))
    assert prob.violations(optimise(free).x)[1] > 0.05
    res = optimise(prob)
    assert res.success, res.message
    speed = prob.speeds(res.x)[0]
    assert speed.max() <= v_max * (1 + 1e-3)
    assert_allclose(speed[:, 1].max(), v_max, rtol=2e-3)
    assert res.max_speed_violation <= 1e-3 * v_max


@pytest.mark.parametrize("method", sorted(methods_for("momentum")))
def test_every_method_solves_a_small_constrained_problem(method):
    _, _, v_goal = two_segments(frames=8)
    v_max = 0.8 * np.linalg.norm(v_goal[:, 1], axis=-1).max()
    prob, _, _ = two_segments(offset=(1.0, 0.0, 0.0), adjacency=[[0, 1]], speed_bounds=(0.0, v_max), frames=8)
    ref = optimise(prob)
    res = optimise(prob, method)
    assert res.method == method
    assert res.x.shape == prob.x0.shape and np.isfinite(res.x).all()
    assert res.initial_fun == pytest.approx(prob.J(prob.x0))
    assert res.fun == pytest.approx(prob.J(res.x))
    assert res.max_length_violation <= 1e-3 * prob.epsilon
    assert res.max_speed_violation <= 2e-3 * v_max
    assert_allclose(res.fun, ref.fun, rtol=2e-3)
    if method == "bfgs":
        assert res.success, res.message
    # the accounting names every constraint of the program, each held within tolerance
    assert set(res.enforced) == set(res.violations) == {"speed_max", "speed_min", "length_max", "length_min"}
    assert max(res.violations.values()) <= 2e-3


def test_non_convergence_is_a_result_and_unknown_options_warn():
    prob, _, _ = two_segments(offset=(1.0, 0.0, 0.0), adjacency=[[0, 1]])  # the paper's constraints only
    res = optimise(prob, "bfgs", maxiter=1, max_outer=1)
    assert not res.success and res.message
    res = optimise(prob, max_iter=1)
    assert not res.success and res.message
    with pytest.warns(UserWarning, match="frobnicate"):
        optimise(prob, "bfgs", frobnicate=3)
    with pytest.raises(ValueError):
        optimise(prob, "no-such-method")
    assert DEFAULT_METHOD in METHODS


def test_deterministic():
    prob, _, _ = two_segments(offset=(1.0, 0.0, 0.0), adjacency=[[0, 1]])  # the paper's constraints only
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        a, b = optimise(prob), optimise(prob)
    assert np.array_equal(a.x, b.x)

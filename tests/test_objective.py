"""Tests of usd_retarget.objective: goal momenta, J and its exact gradient, constraint Jacobians."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import scipy.optimize as so
from numpy.testing import assert_allclose

from usd_retarget.motion.splines import SplineBasis, velocity_operator
from usd_retarget.models.momentum import MomentumProblem, goal_momenta


def random_problem(frames=10, segments=4, periodic=True, seed=0, spline=False, **kw) -> MomentumProblem:
    """spline: the operator a SplineBasis (as runs use it: J then has the between term), else the
    dense velocity matrix (no between term)."""
    rng = np.random.default_rng(seed)
    seconds = np.arange(frames) / 24.0
    D = SplineBasis.of(seconds, periodic) if spline else velocity_operator(seconds, periodic)
    x0 = rng.normal(size=(frames, segments, 3)) * 0.1 + np.arange(segments)[None, :, None] * 0.4
    m = rng.uniform(5, 50, segments)
    p_goal = rng.normal(size=(frames, segments, 3)) * m[None, :, None]
    P_goal = p_goal.sum(axis=1) + rng.normal(size=(frames, 3))
    adjacency = np.stack([np.arange(segments - 1), np.arange(1, segments)], axis=1)
    return MomentumProblem.build(D, m, p_goal, P_goal, x0, adjacency, seconds=seconds, **kw)


def test_goal_momenta_velocity_mode_matches_com_velocities():
    rng = np.random.default_rng(1)
    v = rng.normal(size=(6, 3, 3))
    ms = np.array([10.0, 20.0, 30.0])
    mt = np.array([5.0, 7.0, 40.0, 8.0])
    match = np.array([0, 0, 2, 1])
    p, P = goal_momenta(v, ms, mt, match)
    assert_allclose(p, v[:, match] * mt[None, :, None])
    com_v = (v * ms[None, :, None]).sum(axis=1) / ms.sum()
    assert_allclose(P, com_v * mt.sum())
    # = source momentum scaled by M_t / M_s
    assert_allclose(P, (v * ms[None, :, None]).sum(axis=1) * mt.sum() / ms.sum())


def test_goal_momenta_momentum_mode_shares_source_momentum():
    rng = np.random.default_rng(2)
    v = rng.normal(size=(5, 2, 3))
    ms = np.array([10.0, 30.0])
    mt = np.array([1.0, 3.0, 7.0])
    p, P = goal_momenta(v, ms, mt, np.array([0, 0, 1]), mode="momentum")
    src = v * ms[None, :, None]
    assert_allclose(P, src.sum(axis=1))
    assert_allclose(p[:, 0], 0.25 * src[:, 0])
    assert_allclose(p[:, 1], 0.75 * src[:, 0])
    assert_allclose(p[:, 2], src[:, 1])
    assert_allclose(p.sum(axis=1), P)
    with pytest.raises(ValueError):
        goal_momenta(v, ms, mt, np.array([0, 0, 1]), mode="nope")


def test_J_matches_definition_and_defaults():
    prob = random_problem(periodic=False)
    rng = np.random.default_rng(3)
    x = prob.x0 + rng.normal(size=prob.x0.shape) * 0.05
    v = np.stack([prob.D @ x[:, i] for i in range(prob.segments)], axis=1)       # (F, S, 3)
    m = prob.masses
    total = ((prob.P_goal - (m[None, :, None] * v).sum(axis=1)) ** 2).sum()
    seg = sum(prob.weights[i] * ((prob.p_goal[:, i] - m[i] * v[:, i]) ** 2).sum() for i in range(prob.segments))
    reg = sum(prob.regulariser[i] * ((x[:, i] - prob.x0[:, i]) ** 2).sum() for i in range(prob.segments))
    assert_allclose(prob.J(x), total + prob.c * seg + reg, rtol=1e-12)
    assert_allclose(prob.weights, m / m.sum())
    duration = prob.frames / 24.0
    assert_allclose(prob.regulariser, 1e-3 * m ** 2 * (1 + prob.c * prob.weights) * (2 * np.pi / duration) ** 2)


def test_momentum_terms_ignore_constant_offsets():
    prob = random_problem()
    shift = np.random.default_rng(4).normal(size=(1, prob.segments, 3))
    t0, t1 = prob.terms(prob.x0), prob.terms(prob.x0 + shift)
    assert_allclose([t1["total"], t1["segment"]], [t0["total"], t0["segment"]], rtol=1e-10)
    assert_allclose(t1["regulariser"], prob.frames * ((shift[0] ** 2).sum(axis=1) * prob.regulariser).sum(), rtol=1e-12)


@pytest.mark.parametrize("periodic", [True, False])
@pytest.mark.parametrize("spline", [False, True])
def test_gradient_matches_finite_differences(periodic, spline):
    prob = random_problem(periodic=periodic, seed=5, spline=spline)
    assert prob.has_between == spline
    rng = np.random.default_rng(6)
    for _ in range(3):
        x = (prob.x0 + rng.normal(size=prob.x0.shape) * 0.2).ravel()
        err = so.check_grad(prob.J, lambda xf: prob.grad(xf).ravel(), x)
        assert err <= 1e-6 * np.linalg.norm(prob.grad(x))


@pytest.mark.parametrize("spline", [False, True])
def test_hessp_is_the_constant_hessian(spline):
    prob = random_problem(seed=7, spline=spline)
    rng = np.random.default_rng(8)
    x, v = rng.normal(size=(2,) + prob.x0.shape)
    assert_allclose(prob.grad(x + v) - prob.grad(x), prob.hessp(v), rtol=1e-9, atol=1e-9 * np.abs(prob.hessp(v)).max())


def test_constraint_jacobians_match_finite_differences():
    prob = random_problem(seed=9)
    rng = np.random.default_rng(10)
    x = (prob.x0 + rng.normal(size=prob.x0.shape) * 0.05).ravel()
    jl = so.approx_fprime(x, lambda xf: prob.length_constraint(xf).ravel(), 1e-7)
    assert_allclose(prob.length_jacobian(x).toarray(), jl, atol=1e-4 * np.abs(jl).max())
    js = so.approx_fprime(x, lambda xf: prob.speeds(xf)[0].ravel(), 1e-7)
    assert_allclose(prob.speed_jacobian(x).toarray(), js, atol=1e-4 * np.abs(js).max())
    wl = rng.normal(size=prob.d0.shape)
    ws = rng.normal(size=(prob.frames, prob.segments))
    assert_allclose(prob.length_vjp(x, wl).ravel(), prob.length_jacobian(x).T @ wl.ravel(), atol=1e-9)
    assert_allclose(prob.speed_vjp(x, ws).ravel(), prob.speed_jacobian(x).T @ ws.ravel(), atol=1e-9)
    jo = so.approx_fprime(x, lambda xf: prob.offset_constraint(xf).ravel(), 1e-7)
    assert_allclose(prob.offset_jacobian(x).toarray(), jo, atol=1e-4 * np.abs(jo).max())
    assert_allclose(prob.offset_vjp(x, wl).ravel(), prob.offset_jacobian(x).T @ wl.ravel(), atol=1e-9)


def test_violations_and_default_speed_bounds():
    prob = random_problem(seed=11)
    v_goal = np.linalg.norm(prob.p_goal, axis=-1) / prob.masses
    v_init = prob.speeds(prob.x0)[0]
    assert_allclose(prob.v_max, np.maximum(1.5 * np.maximum(v_goal.max(axis=0), 0.1 * v_goal.max()),
                                           v_init.max(axis=0)), rtol=1e-9)
    assert_allclose(prob.v_min, np.minimum(0.5 * v_goal.min(axis=0), v_init.min(axis=0)), rtol=1e-6)
    assert prob.violations(prob.x0)[1] <= 1e-12               # the initial target is always feasible
    assert prob.violations(prob.x0)[0] == 0.0                 # d0 is measured in x0
    assert prob.violations(prob.x0)[2] == 0.0                 # and so are the offsets
    x = prob.x0.copy()
    x[:, 1:] += 0.2 * (x[:, 1] - x[:, 0])[:, None]            # pair (0, 1) 20 % longer, others unchanged
    assert_allclose(prob.violations(x)[0], 0.2 - prob.epsilon, rtol=1e-9)
    fast = prob.x0 * 30.0
    speed = prob.speeds(fast)[0]
    excess = np.maximum(speed - prob.v_max, prob.v_min - speed).max()
    assert excess > 0
    assert_allclose(prob.violations(fast)[1], excess)


@pytest.mark.parametrize("spline", [False, True])
def test_whitening_inverts_the_hessian(spline):
    prob = random_problem(frames=6, segments=3, seed=12, spline=spline)
    w = prob.whitening()
    n = prob.size
    eye = np.eye(n)
    T = np.column_stack([w.apply(e).ravel() for e in eye])
    H = np.column_stack([prob.hessp(e).ravel() for e in eye])
    assert_allclose(T.T @ H @ T, eye, atol=1e-9)
    assert_allclose(np.column_stack([w.apply_t(e).ravel() for e in eye]), T.T, atol=1e-12)


def test_bad_shapes_are_refused():
    prob = random_problem()
    with pytest.raises(ValueError):
        MomentumProblem.build(prob.D, prob.masses, prob.p_goal[:, :2], prob.P_goal, prob.x0)


def test_capped_whitening_limits_the_amplification():
    prob = random_problem(frames=6, segments=3, seed=13)
    full = prob.whitening()
    capped = full.capped(100.0)
    eye = np.eye(prob.size)
    T = np.column_stack([capped.apply(e).ravel() for e in eye])
    H = np.column_stack([prob.hessp(e).ravel() for e in eye])
    ev = np.linalg.eigvalsh(T.T @ H @ T)
    assert ev.max() == pytest.approx(1.0)
    assert ev.min() > 0 and ev.max() / ev.min() <= 1.0 + (1 / full.scale ** 2).max() / (1 / full.scale ** 2).min()
    assert (capped.scale <= full.scale + 1e-15).all()
    assert capped.scale.max() / capped.scale.min() <= np.sqrt(100.0) * (1 + 1e-12)


@pytest.mark.parametrize("periodic", [True, False])
def test_between_term_charges_what_the_frames_velocities_do_not_see(periodic):
    """An alternation from frame to frame leaves the spline's velocities at the frames as they were
    (the null space the optimiser used to hide motion in), and the between term charges it exactly
    β Σ_steps (2a/h)² (m² + c w m²); a smooth change it barely charges."""
    frames, a, h = 12, 0.003, 1.0 / 24.0
    prob = random_problem(frames=frames, periodic=periodic, seed=21, spline=True)
    zig = np.zeros(prob.x0.shape)
    zig[:, 0, 1] = a * (-1.0) ** np.arange(frames)
    if periodic:
        assert_allclose(prob.velocities(prob.x0 + zig), prob.velocities(prob.x0), atol=1e-9)
    steps = frames if periodic else frames - 1
    m0, w0 = prob.masses[0], prob.weights[0]
    expected = prob.between_weight * steps * (2 * a / h) ** 2 * (m0 ** 2 + prob.c * w0 * m0 ** 2)
    if periodic:
        assert prob.terms(prob.x0 + zig)["between"] == pytest.approx(expected, rel=1e-9)
    else:                                       # not-a-knot ends: the velocities there see some of it
        assert 0.5 * expected < prob.terms(prob.x0 + zig)["between"] < expected
    assert prob.terms(prob.x0)["between"] == 0.0
    t = np.arange(frames) * h
    smooth = np.zeros(prob.x0.shape)
    smooth[:, 0, 1] = a * np.sin(2 * np.pi * t / (frames * h))
    cost = 0.5 * float(np.sum(smooth * prob.hessp(smooth)))       # the change's whole quadratic cost
    assert 0 < prob.terms(prob.x0 + smooth)["between"] < 1e-3 * cost
    off = dataclasses.replace(prob, between_weight=0.0)
    assert not off.has_between and off.terms(prob.x0 + zig)["between"] == 0.0

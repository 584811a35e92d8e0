"""Tests of usd_retarget.kinematics: spline derivative operators, loop detection, COM curves."""

from __future__ import annotations

import numpy as np
from numpy.testing import assert_allclose

from usd_retarget.motion.loops import is_looping
from usd_retarget.motion.splines import velocity_operator


def test_velocity_operator_exact_on_cubics():
    t = np.sort(np.random.default_rng(0).uniform(0, 2, 12))
    x = np.stack([t ** 3 - 2 * t, 4 * t ** 2 + 1, np.ones_like(t)], axis=1)   # (F, 3)
    assert_allclose(velocity_operator(t, False) @ x,
                    np.stack([3 * t ** 2 - 2, 8 * t, 0 * t], axis=1), atol=1e-9)
    assert_allclose(velocity_operator(t, False, order=2) @ x,
                    np.stack([6 * t, 8 + 0 * t, 0 * t], axis=1), atol=1e-8)
    assert_allclose(velocity_operator(t, False, order=0), np.eye(t.size))


def test_velocity_operator_matches_spline_of_data():
    from scipy.interpolate import make_interp_spline
    t = np.arange(9) / 24.0
    x = np.random.default_rng(1).normal(size=(9, 4, 3))
    spl = make_interp_spline(t, x, k=3)
    d = velocity_operator(t, False)
    assert_allclose((d @ x.reshape(9, -1)).reshape(x.shape), spl.derivative()(t), atol=1e-9)


def test_velocity_operator_periodic_covers_closing_step():
    n = 48
    period = 2.0
    t = np.arange(n) * period / n + 0.5            # the last -> first step is one ordinary dt
    w = 2 * np.pi / period
    x = np.sin(w * t)
    assert_allclose(velocity_operator(t, True) @ x, w * np.cos(w * t), atol=2e-4 * w)
    assert_allclose(velocity_operator(t, True, order=2) @ x, -w ** 2 * x, atol=2e-3 * w ** 2)
    # periodic derivatives of a constant vanish; rows sum to zero
    assert_allclose(velocity_operator(t, True).sum(axis=1), 0.0, atol=1e-9)
    # a periodic operator is circulant on uniform frames
    d = velocity_operator(t, True)
    assert_allclose(np.roll(np.roll(d, 1, axis=0), 1, axis=1), d, atol=1e-9)


def test_is_looping():
    n, v = 24, 50
    rng = np.random.default_rng(2)
    base = rng.normal(size=(v, 3))
    phase = 2 * np.pi * np.arange(n) / n
    loop = base[None] + 0.1 * np.sin(phase)[:, None, None] * rng.normal(size=(1, v, 3))
    assert is_looping(loop)
    assert is_looping(np.concatenate([loop, loop]))          # two copies of one cycle
    assert not is_looping(loop[: n // 4 + 1])                 # a quarter cycle
    drift = loop + np.linspace(0, 3, n)[:, None, None]       # cycle plus a forward drift
    assert not is_looping(drift)


# ------------------------------------------------------------------ COM curves

def _bar():
    """A 0.6 m bar of two boxes (8 kg + 4 kg at 500 kg/m³) and its mass model."""
    from test_mass import two_box

    from usd_retarget.geometry import mass
    p, tri, lab = two_box()
    return p, tri, lab, mass.segment_masses(p, tri, lab, voxel_size=0.025, density=500.0)


def test_ballistic_flight_acceleration_is_gravity():
    from usd_retarget.motion.curves import com_curves

    p, tri, lab, model = _bar()
    t = np.arange(12) / 24.0
    g = np.array([0.0, -9.81, 0.0])
    v0 = np.array([1.5, 3.0, -0.4])
    shift = v0 * t[:, None] + 0.5 * g * t[:, None] ** 2              # (F, 3)
    frames = p[None] + shift[:, None, :]
    assert not is_looping(frames)
    for periodic in (None, False):                                   # a loop spline would be wrong
        c = com_curves(frames, tri, lab, model, t, periodic=periodic)
        assert not c.periodic
        assert_allclose(c.acceleration, np.broadcast_to(g, c.acceleration.shape), atol=1e-8)
        assert_allclose(c.body_acceleration, np.broadcast_to(g, (t.size, 3)), atol=1e-8)
        assert_allclose(c.body_velocity, v0 + g * t[:, None], atol=1e-9)
        assert_allclose(c.com, model.coms[None] + shift[:, None], atol=1e-12)


def test_rigid_translation_momentum_is_mass_times_velocity():
    from usd_retarget.motion.curves import com_curves

    p, tri, lab, model = _bar()
    t = 0.1 + np.arange(8) / 30.0
    v = np.array([0.3, -0.2, 1.1])
    frames = p[None] + (v * t[:, None])[:, None, :]
    c = com_curves(frames, tri, lab, model, t, periodic=False)
    assert_allclose(c.masses, [8.0, 4.0], rtol=1e-9)
    assert_allclose(c.momentum, np.broadcast_to(c.masses[None, :, None] * v, c.momentum.shape), atol=1e-9)
    assert_allclose(c.body_momentum, np.broadcast_to(12.0 * v, (t.size, 3)), atol=1e-9)
    assert_allclose(c.body_momentum, c.momentum.sum(axis=1), atol=1e-12)
    assert_allclose(c.speed, np.full(c.speed.shape, np.linalg.norm(v)), rtol=1e-9)
    # the rule measures the mesh: frame 0 is the bar moved by v t[0]
    assert_allclose(c.body_com[0], model.body_com + v * t[0], atol=1e-12)


def test_hinged_segments_follow_their_rigid_fits():
    from usd_retarget.motion.curves import com_curves

    p, tri, lab, model = _bar()
    # segment 1 (x > 0.4) swings about the hinge line x = 0.4, y = 0.1 (axis z), segment 0 still
    n = 24
    t = np.arange(n) / 24.0
    angle = 0.5 * np.sin(2 * np.pi * t)                              # one full cycle: a loop
    from usd_retarget.geometry.rigid import vertex_labels_from_triangles
    vlab = vertex_labels_from_triangles(tri, lab, len(p))
    hinge = np.array([0.4, 0.1, 0.1])
    c_, s_ = np.cos(angle), np.sin(angle)
    rot = np.zeros((n, 3, 3))
    rot[:, 0, 0], rot[:, 0, 1], rot[:, 1, 0], rot[:, 1, 1], rot[:, 2, 2] = c_, -s_, s_, c_, 1
    frames = np.repeat(p[None], n, axis=0)
    moving = vlab == 1
    frames[:, moving] = np.einsum("fij,nj->fni", rot, p[moving] - hinge) + hinge
    c = com_curves(frames, tri, lab, model, t, method="rigid")
    assert c.periodic                                                # detected loop
    # the carried cubes of rigid segments move exactly as the rigid carry; the rule's closure
    # shift (the same for both) then puts their weighted mean on the solid's COM
    carried = com_curves(frames, tri, lab, model, t)
    assert_allclose(carried.com - carried.closure[:, None], c.com, atol=1e-9)
    from usd_retarget.geometry.com import body_moments
    assert_allclose(carried.body_com, body_moments(frames, tri)[1], atol=1e-12)
    expected = np.einsum("fij,j->fi", rot, model.coms[1] - hinge) + hinge
    assert_allclose(c.com[:, 1], expected, atol=1e-9)
    assert_allclose(c.com[:, 0], np.broadcast_to(model.coms[0], (n, 3)), atol=1e-9)
    # analytic velocity of the swinging COM: omega x r, omega = d(angle)/dt about z
    omega = 0.5 * 2 * np.pi * np.cos(2 * np.pi * t)
    r = expected - hinge
    v_true = omega[:, None] * np.stack([-r[:, 1], r[:, 0], 0 * r[:, 0]], axis=1)
    assert_allclose(c.velocity[:, 1], v_true, atol=2e-3 * np.abs(v_true).max())
    assert_allclose(c.velocity[:, 0], 0.0, atol=1e-9)


def test_horse_curves_few_frames():
    import pathlib

    import pytest
    shared = pathlib.Path(__file__).resolve().parents[1].parent / "shared" / "stages"
    if not shared.is_dir():
        pytest.skip("../shared/stages is absent")
    from usd_retarget.geometry import mass
    from usd_retarget.usd import reading
    from usd_retarget.motion.curves import com_curves

    anim = reading.read_animation(shared / "horse_gallop.usdc")
    pts = anim.points_m[:6]
    tri = anim.triangles
    cen = pts[0][tri].mean(axis=1)
    labels = np.digitize(cen[:, 2], np.quantile(cen[:, 2], [0.25, 0.5, 0.75]))
    model = mass.segment_masses(pts[0], anim.topology, labels, voxel_size=0.02)
    carried = com_curves(pts, anim.topology, labels, model, anim.seconds[:6])
    assert_allclose(carried.com[0] - carried.closure[0], model.coms, atol=1e-9)
    assert_allclose(carried.body_momentum, carried.momentum.sum(axis=1), rtol=1e-12, atol=1e-12)
    c = com_curves(pts, anim.topology, labels, model, anim.seconds[:6], method="rigid")
    assert not c.periodic                                            # 6 of 48 frames: no loop
    assert c.com.shape == (6, 4, 3) and c.body_momentum.shape == (6, 3)
    assert_allclose(c.com[0], model.coms, atol=1e-9)
    assert_allclose(c.body_com[0], model.body_com, atol=1e-9)
    assert_allclose(c.body_momentum, c.momentum.sum(axis=1), rtol=1e-12, atol=1e-12)
    assert_allclose(c.body_momentum, model.total_mass * c.body_velocity, rtol=1e-9, atol=1e-12)
    assert np.isfinite(c.acceleration).all()
    assert c.speed.max() < 20.0                                      # m/s: a galloping horse


def test_spline_basis_is_banded_and_gives_the_dense_operators():
    from usd_retarget.motion.splines import SplineBasis

    rng = np.random.default_rng(3)
    t = np.sort(rng.uniform(0, 2, 40))
    x = rng.normal(size=(40, 5, 3))
    for periodic in (False, True):
        b = SplineBasis.of(t, periodic)
        assert max(np.diff(m.indptr).max() for m in (b.B, b.B1, b.B2)) <= 4      # k + 1 entries a row
        for order in (1, 2):
            dense = velocity_operator(t, periodic, order)
            assert_allclose(b.derivative(x, order), (dense @ x.reshape(40, -1)).reshape(x.shape), atol=1e-8)
        c = b.coefficients(x)
        assert_allclose((b.B @ c.reshape(40, -1)).reshape(x.shape), x, atol=1e-10)


def test_travel_of_a_repeated_cycle_is_exact_and_it_loops_in_its_co_moving_frame():
    from usd_retarget.motion.loops import co_moving_loop, loop_velocity, travel_of

    t = np.arange(48) / 24.0
    rng = np.random.default_rng(5)
    base = rng.normal(size=(30, 3))
    wave = 0.1 * np.sin(2 * np.pi * t / 1.0)[:, None, None] * rng.normal(size=(1, 30, 3))
    still = base[None] + wave                                    # a 24-frame cycle played twice
    v = np.array([0.0, 0.0, 2.0])
    moving = still + t[:, None, None] * v
    assert_allclose(loop_velocity(moving.mean(axis=1), t), v, atol=1e-9)
    assert co_moving_loop(still, t) == (True, False)
    assert co_moving_loop(moving, t) == (True, True)
    assert not is_looping(moving)
    tr = travel_of(moving.mean(axis=1), t, True)
    assert_allclose(tr.velocity, v, atol=1e-9)
    # a ballistic arc is not a loop, drift or not
    arc = base[None] + (t * 1.5)[:, None, None] * [1.0, 0, 0] + (-4.9 * t ** 2)[:, None, None] * [0, 1.0, 0]
    assert co_moving_loop(arc, t)[0] is False


def test_step_measures_are_the_same_in_any_block_size(monkeypatch):
    """frame_steps and co_moving_loop work a block of frames at a time (issue 13: no temporary of
    the clip's size); one frame per block gives the same answers as the whole clip at once."""
    from usd_retarget.motion import loops as kinematics

    t = np.arange(48) / 24.0
    rng = np.random.default_rng(0)
    base = rng.normal(size=(50, 3))
    cycle = np.sin(2 * np.pi * t)[:, None, None] * rng.normal(size=(1, 50, 3))
    travelling = (base[None] + cycle + t[:, None, None] * np.array([0.0, 0.0, 1.5])).astype(np.float32)
    whole = kinematics.frame_steps(travelling), kinematics.co_moving_loop(travelling, t)
    monkeypatch.setattr(kinematics, "STEP_BLOCK_ELEMENTS", 1)
    blocked = kinematics.frame_steps(travelling), kinematics.co_moving_loop(travelling, t)
    assert np.allclose(blocked[0][0], whole[0][0], rtol=1e-12) and blocked[0][1] == whole[0][1]
    assert blocked[1] == whole[1] == (True, True)                  # a travelling loop, found either way


def test_step_moments_give_the_shifted_steps_of_one_pass():
    """The drifting loop test's steps, second differences and closing step with a shift removed
    come from one pass's moments (kinematics.StepMoments); they equal removing the shift from
    every frame first and measuring directly, here with a shift far larger than the motion."""
    from usd_retarget.motion import loops as kinematics

    rng = np.random.default_rng(3)
    p = rng.normal(size=(30, 40, 3)).astype(np.float32)
    shift = np.cumsum(rng.normal(scale=50.0, size=(30, 3)), axis=0)
    q = p.astype(np.float64) - shift[:, None, :]

    def rms(d):
        return np.sqrt((d ** 2).sum(axis=-1).mean(axis=-1))

    m = kinematics.step_moments(p)
    assert_allclose(m.centroid, q.mean(axis=1) + shift, rtol=1e-12, atol=1e-12)
    assert_allclose(m.steps(shift), rms(q[1:] - q[:-1]), rtol=1e-9)
    assert_allclose(m.second(shift), rms(q[2:] - 2 * q[1:-1] + q[:-2]), rtol=1e-9)
    assert_allclose(m.closing(shift), rms(q[0] - q[-1]), rtol=1e-9)
    assert_allclose(m.steps(), rms(np.diff(p.astype(np.float64), axis=0)), rtol=1e-12)

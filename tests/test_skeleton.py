"""The articulated model: a jointed chain's joints, forward kinematics, COM Jacobian, angular momentum."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal
from scipy.spatial.transform import Rotation

from usd_retarget.models import skeleton as sk
from usd_retarget.motion.splines import SplineBasis
from usd_retarget.geometry.rigid import fit_groups

# ------------------------------------------------------------------------------------------------
# a chain of four boxes along X, joined at x = 1, 2, 3


def box_surface(n=(16, 2, 2), lo=(0.0, -0.2, -0.15), hi=(4.0, 0.2, 0.15)):
    """Closed triangulated surface of the box [lo, hi], n cells per axis: points (V, 3), triangles (T, 3)."""
    axes = [np.linspace(a, b, k + 1) for a, b, k in zip(lo, hi, n)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
    ids = np.arange(grid[..., 0].size).reshape(grid.shape[:-1])
    quads = []
    for axis in range(3):
        for side in (0, n[axis]):
            face = np.take(ids, side, axis=axis)
            corners = [face[:-1, :-1], face[1:, :-1], face[1:, 1:], face[:-1, 1:]]
            quads.append(np.stack(corners, axis=-1).reshape(-1, 4))
    used, inverse = np.unique(np.concatenate(quads), return_inverse=True)
    quads = inverse.reshape(-1, 4)
    return grid.reshape(-1, 3)[used], np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])


REST_JOINTS = np.array([[1.0, 0.0, 0.0], [2.0, 0.0, 0.0], [3.0, 0.0, 0.0]])
PARENTS = np.array([1, -1, 1, 2])            # segment 1 is the heaviest: the root
MASSES = np.array([2.0, 5.0, 3.0, 1.0])


def turn(x, y, z):
    """Rotation matrices (F, 3, 3) of the rotation vectors (x, y, z), each (F,) rad."""
    return Rotation.from_rotvec(np.stack([x, y, z], axis=1)).as_matrix()


def about(rot, centre):
    """x ↦ rot (x − centre) + centre as (rotations (F, 3, 3), translations (F, 3))."""
    return rot, centre - rot @ centre


def then(a, b):
    """The motion a ∘ b (b first), each (rotations (F, 3, 3), translations (F, 3))."""
    return a[0] @ b[0], np.einsum("fij,fj->fi", a[0], b[1]) + a[1]


def chain_clip(frames=30):
    """The chain animated: root motion, a hinge about Z at x = 1 (segment 0), a ball joint at x = 2
    (segment 2) and a hinge about Y at x = 3 (segment 3). Frame 0 is not the rest pose.
    Returns rest (V, 3), triangles, labels (V,), points (F, V, 3), true frame-0 joints (3, 3) and the
    segments' motions from the rest pose (rotations (F, 4, 3, 3), translations (F, 4, 3))."""
    rest, tri = box_surface()
    labels = np.searchsorted(REST_JOINTS[:, 0], rest[:, 0] + 1e-9)
    s = 2 * np.pi * np.linspace(0.0, 1.0, frames, endpoint=False)
    zero = np.zeros_like(s)
    root = (turn(0.2 * np.sin(s), 0.3 * np.cos(s), 0.1 + 0.2 * np.sin(2 * s)),
            np.stack([0.5 * s, 0.1 * np.sin(s), 0.05 * np.cos(s)], axis=1))
    hinge_z = turn(zero, zero, 0.8 * np.sin(s + 0.2))
    ball = turn(0.4 * np.sin(s), 0.5 * np.cos(2 * s), 0.3 * np.sin(3 * s + 1))
    hinge_y = turn(zero, 0.7 * np.sin(s + 1.0), zero)
    m0 = then(root, about(hinge_z, REST_JOINTS[0]))
    m2 = then(root, about(ball, REST_JOINTS[1]))
    m3 = then(m2, about(hinge_y, REST_JOINTS[2]))
    rot = np.stack([m0[0], root[0], m2[0], m3[0]], axis=1)                  # (F, 4, 3, 3)
    trans = np.stack([m0[1], root[1], m2[1], m3[1]], axis=1)
    points = np.einsum("fnij,nj->fni", rot[:, labels], rest) + trans[:, labels]
    parents = PARENTS[[0, 2, 3]]
    truth = np.einsum("jik,jk->ji", rot[0, parents], REST_JOINTS) + trans[0, parents]
    return rest, tri, labels, points, truth, (rot, trans)


ADJACENCY = np.array([[0, 1], [1, 2], [2, 3], [0, 3]])       # (0, 3) shares no boundary: not in the tree


def test_joints_of_a_hinged_and_ball_jointed_chain():
    rest, tri, labels, points, truth, _ = chain_clip()
    skel = sk.skeleton_from_segments(points.astype(np.float32), labels, ADJACENCY, MASSES, triangles=tri,
                                     names=["hand", "arm", "fore", "tip"])
    assert skel.root == 1
    assert_array_equal(skel.parents, PARENTS)
    assert_array_equal(skel.joint_child, [0, 2, 3])
    assert_array_equal(skel.joint_parent, [1, 1, 2])
    assert_array_equal(skel.joint_of_segment, [0, -1, 1, 2])
    place = np.argsort(skel.order)                                    # parents come before children
    assert skel.order[0] == 1 and np.all(place[PARENTS[[0, 2, 3]]] < place[[0, 2, 3]])
    assert skel.names == ("arm-hand", "arm-fore", "fore-tip")
    # float32 points: positions to ~1e-7 m
    assert np.all(np.linalg.norm(skel.joints - truth, axis=1) <= 1e-5)
    skel64 = sk.skeleton_from_segments(points, labels, ADJACENCY, MASSES, triangles=tri)
    assert np.all(np.linalg.norm(skel64.joints - truth, axis=1) <= 1e-6)             # bone lengths are 1 m
    assert np.all(skel64.fit_residuals <= 1e-6)
    assert skel64.names[0] == "segment_01-segment_00"
    # without triangles: every pair weighs 1, so give the true adjacency; b is the centroid midpoint
    plain = sk.skeleton_from_segments(points, labels, ADJACENCY[:3], MASSES)
    assert_array_equal(plain.parents, PARENTS)
    assert np.all(np.linalg.norm(plain.joints - truth, axis=1) <= 0.01)
    # noise: 2 mm per coordinate moves the joints well under 1 % of a bone
    noisy = points + 2e-3 * np.random.default_rng(0).normal(size=points.shape)
    rough = sk.skeleton_from_segments(noisy, labels, ADJACENCY, MASSES, triangles=tri)
    assert_array_equal(rough.parents, PARENTS)
    assert np.all(np.linalg.norm(rough.joints - truth, axis=1) <= 0.01)
    assert np.all(rough.fit_residuals > 1e-5) and np.all(rough.fit_residuals < 0.01)


def test_a_strong_pull_puts_the_joints_on_the_childs_boundary_centre():
    """b is the centroid of the child's vertices on triangles that also touch the parent."""
    rest, tri, labels, points, truth, (rot, trans) = chain_clip()
    firm = sk.skeleton_from_segments(points, labels, ADJACENCY, MASSES, triangles=tri, regularisation=1e8)
    ring = np.array([[0.75, 0.0, 0.0], [2.0, 0.0, 0.0], [3.0, 0.0, 0.0]])   # rest rings of segments 0, 2, 3
    child = [0, 2, 3]
    assert_allclose(firm.joints, np.einsum("jik,jk->ji", rot[0, child], ring) + trans[0, child], atol=1e-6)
    assert firm.fit_residuals[0] > 1e-2                 # the ring of segment 0 is 0.25 m from its joint
    assert np.all(firm.fit_residuals[1:] < 1e-9)        # the others are on theirs


def test_disconnected_adjacency_raises():
    _, tri, labels, points, _, _ = chain_clip(frames=4)
    with pytest.raises(ValueError, match="2 components"):
        sk.skeleton_from_segments(points, labels, [[0, 1], [2, 3]], MASSES, triangles=tri)
    with pytest.raises(ValueError, match=r"segments \[3\]"):
        sk.skeleton_from_segments(points, labels, [[0, 1], [1, 2]], MASSES)


def test_from_parents_rejects_what_is_not_a_tree():
    with pytest.raises(ValueError, match="one root"):
        sk.Skeleton.from_parents([-1, -1, 0], np.zeros((1, 3)))
    with pytest.raises(ValueError, match="one tree"):
        sk.Skeleton.from_parents([-1, 2, 1], np.zeros((2, 3)))


# ------------------------------------------------------------------------------------------------
# forward kinematics


def random_variables(frames, joints, seed=0):
    """Root rotation (F, 3), root translation (F, 3) and joint rotations (F, J, 3), about 1 rad and 1 m."""
    rng = np.random.default_rng(seed)
    return rng.normal(size=(frames, 3)), rng.normal(size=(frames, 3)), rng.normal(size=(frames, joints, 3))


def test_forward_round_trip_through_the_mesh_and_constant_bones():
    rest, _, labels, _, _, _ = chain_clip(frames=2)
    skel = sk.Skeleton.from_parents(PARENTS, REST_JOINTS)
    coms = np.stack([rest[labels == s].mean(axis=0) for s in range(4)])
    rr, rt, jr = random_variables(6, 3)
    rot, trans = sk.forward(skel, rr, rt, jr, coms[skel.root])
    # the root's COM is displaced by the root translation
    assert_allclose(sk.segment_coms(rot, trans, coms)[:, skel.root], coms[skel.root] + rt, atol=1e-12)
    moved = np.einsum("fnij,nj->fni", rot[:, labels], rest) + trans[:, labels]
    fits = fit_groups(rest, moved, labels)
    assert_allclose(fits.rotations, rot, atol=1e-10)
    assert_allclose(fits.translations, trans, atol=1e-10)
    # the parent and the child carry each joint to the same place
    world = sk.joint_positions(skel, rot, trans)
    by_child = np.einsum("fjik,jk->fji", rot[:, skel.joint_child], skel.joints) + trans[:, skel.joint_child]
    assert_allclose(by_child, world, atol=1e-12)
    # bones: joint to joint along the chain, and each joint to its two segments' COMs
    c = sk.segment_coms(rot, trans, coms)
    for a, b, a0, b0 in [(world[:, 1], world[:, 2], skel.joints[1], skel.joints[2]),
                         *[(world[:, j], c[:, s], skel.joints[j], coms[s])
                           for j in range(3) for s in (skel.joint_parent[j], skel.joint_child[j])]]:
        assert_allclose(np.linalg.norm(a - b, axis=1), np.linalg.norm(a0 - b0), rtol=1e-9)
    # zero variables are the reference pose
    r0, t0 = sk.forward(skel, np.zeros((1, 3)), np.zeros((1, 3)), np.zeros((1, 3, 3)), coms[1])
    assert_allclose(r0, np.broadcast_to(np.eye(3), r0.shape), atol=1e-15)
    assert_allclose(t0, 0.0, atol=1e-15)


def test_motion_rates_are_the_time_derivatives_of_forward():
    """motion's COM and angular velocities (pose, then rates: every joint's turn summed down the
    tree) are the central differences in time of forward's COMs and rotations along a path
    q(τ) = q + τ q̇, on a branching tree (the root has two children, one of them a chain)."""
    rest, _, labels, _, _, _ = chain_clip(frames=2)
    skel = sk.Skeleton.from_parents(PARENTS, REST_JOINTS)
    coms = np.stack([rest[labels == s].mean(axis=0) for s in range(4)])
    rr, rt, jr = random_variables(5, 3, seed=3)
    q = np.concatenate([rr, rt, jr.reshape(5, -1)], axis=1)
    q_dot = np.random.default_rng(4).normal(size=q.shape)
    rot, _, com, vel, omega = sk.motion(skel, coms[skel.root], coms, q, q_dot)
    h = 1e-6
    plus, minus = (sk.motion(skel, coms[skel.root], coms, q + s * h * q_dot, q_dot) for s in (1.0, -1.0))
    assert_allclose(vel, (plus[2] - minus[2]) / (2 * h), atol=1e-6)
    spin = (plus[0] - minus[0]) / (2 * h) @ np.swapaxes(rot, -1, -2)          # Ṙ Rᵀ = [ω]×
    assert_allclose(omega, np.stack([spin[..., 2, 1], spin[..., 0, 2], spin[..., 1, 0]], axis=-1), atol=1e-6)
    assert np.abs(omega[:, skel.joint_child] - omega[:, skel.joint_parent]).max() > 0.1     # the joints turn


def test_cross_is_numpys_to_the_bit():
    rng = np.random.default_rng(0)
    for sa, sb in (((7, 3), (7, 3)), ((4, 5, 3), (5, 3)), ((2, 1, 3), (1, 6, 3)), ((3,), (9, 3))):
        a, b = rng.normal(size=sa), rng.normal(size=sb)
        assert_array_equal(sk.cross(a, b), np.cross(a, b))


def test_com_jacobian_matches_central_differences():
    rng = np.random.default_rng(3)
    parents = np.array([-1, 0, 1, 1, 0])                          # a branch at segment 1
    skel = sk.Skeleton.from_parents(parents, rng.normal(size=(4, 3)))
    coms = rng.normal(size=(5, 3))
    pivot = coms[0]
    rr, rt, jr = random_variables(3, 4, seed=4)
    rr[1] *= 1e-4                                                  # small and zero angles
    rr[2] = 0.0
    jr[0, 1] *= 1e-7
    jr[1, 2] = 0.0
    jr[2, 0] *= 2.8 / np.linalg.norm(jr[2, 0])                     # near π

    def coms_of(x):
        f = 3
        x = x.reshape(f, -1)
        rot, trans = sk.forward(skel, x[:, :3], x[:, 3:6], x[:, 6:].reshape(f, 4, 3), pivot)
        return sk.segment_coms(rot, trans, coms).ravel()

    x0 = np.concatenate([rr, rt, jr.reshape(3, -1)], axis=1).ravel()
    rot, trans = sk.forward(skel, rr, rt, jr, pivot)
    jac = sk.com_jacobian(skel, rr, jr, rot, trans, coms, pivot)
    assert jac.shape == (3 * 5 * 3, 3 * (6 + 12))
    h = 1e-6
    fd = np.stack([(coms_of(x0 + h * e) - coms_of(x0 - h * e)) / (2 * h) for e in np.eye(x0.size)], axis=1)
    dense = jac.toarray()
    assert np.abs(dense - fd).max() <= 1e-6 * np.abs(fd).max()
    # block-diagonal over frames, and a segment does not depend on joints elsewhere in the tree
    assert not dense[:15, 18:].any() and not dense[15:30, :18].any()
    moved = skel.moved_by()                                        # (J, S): joints by child 1, 2, 3, 4
    assert_array_equal(moved, [[0, 1, 1, 1, 0], [0, 0, 1, 0, 0], [0, 0, 0, 1, 0], [0, 0, 0, 0, 1]])
    blocks = np.abs(dense[:15, 6:18]).reshape(5, 3, 4, 3).sum(axis=(1, 3)) > 0  # (S, J) in frame 0
    assert_array_equal(blocks, moved.T)


def test_left_jacobian_is_the_derivative_of_exp():
    """[J_l(r) e_k]_× = (∂ exp(r) / ∂r_k) exp(r)ᵀ, on both sides of the series' threshold and past π."""
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    h = 1e-6

    def exp(v):
        return Rotation.from_rotvec(v).as_matrix()

    for size in (0.0, 1e-8, 5e-3, 0.0099, 0.0101, 1.0, 3.0, 7.0):
        r = size * axis
        cols = [(exp(r + h * e) - exp(r - h * e)) / (2 * h) @ exp(r).T for e in np.eye(3)]
        fd = np.stack([[c[2, 1], c[0, 2], c[1, 0]] for c in cols], axis=1)
        assert_allclose(sk.left_jacobian(r), fd, atol=1e-9)


# ------------------------------------------------------------------------------------------------
# angular velocity


def spin(axis, angle, start=np.eye(3)):
    """Rotations (F, 3, 3) exp(angle(t) axis) @ start."""
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    return Rotation.from_rotvec(np.asarray(angle)[:, None] * axis).as_matrix() @ start


def test_lift_unwraps_two_turns_and_returns_their_winding():
    axis = np.array([0.2, -0.4, 0.9]) / np.linalg.norm([0.2, -0.4, 0.9])
    angle = 4 * np.pi * np.arange(40) / 40
    principal = Rotation.from_rotvec(angle[:, None] * axis).as_rotvec()[:, None]     # |r| <= π
    lifted, winding = sk._lift(principal, True, np.zeros((1, 3)))
    assert_allclose(lifted[:, 0], angle[:, None] * axis, atol=1e-12)
    assert_allclose(winding[0], 4 * np.pi * axis, atol=1e-12)
    lifted, winding = sk._lift(principal, False, 2 * np.pi * axis[None])          # starts a turn up
    assert_allclose(lifted[:, 0], (angle + 2 * np.pi)[:, None] * axis, atol=1e-12)
    assert_array_equal(winding, 0.0)


def test_constant_spin_is_exact_periodic_or_not():
    tilted = np.array([1.0, -2.0, 0.5]) / np.linalg.norm([1.0, -2.0, 0.5])
    start = Rotation.from_rotvec([0.3, 0.2, -1.0]).as_matrix()
    # periodic: one and two full turns over a loop of 48 frames (the loop closes with a normal step)
    t = np.arange(48) / 24.0
    period = 2.0
    rates = np.array([2 * np.pi / period, -4 * np.pi / period])
    rot = np.stack([spin(tilted, rates[0] * t, start), spin([0, 0, 1], rates[1] * t)], axis=1)
    omega = sk.angular_velocity(rot, SplineBasis.of(t, periodic=True))
    assert_allclose(omega[:, 0], np.broadcast_to(rates[0] * tilted, (48, 3)), atol=1e-6)
    assert_allclose(omega[:, 1], np.broadcast_to([0, 0, rates[1]], (48, 3)), atol=1e-6)
    # not periodic: three turns in 60 frames, past π many times
    t = np.linspace(0.0, 3.0, 60)
    rot = spin(tilted, 2 * np.pi * t, start)[:, None]
    omega = sk.angular_velocity(rot, SplineBasis.of(t, periodic=False))
    assert_allclose(omega[:, 0], np.broadcast_to(2 * np.pi * tilted, (60, 3)), atol=1e-6)


def wobble(t, alpha, alpha_dot, beta, beta_dot):
    """R = Rz(α) Rx(β) and its world angular velocity α̇ z + β̇ Rz(α) x."""
    rz = spin([0, 0, 1], alpha)
    rot = rz @ spin([1, 0, 0], beta)
    omega = alpha_dot[:, None] * [0.0, 0.0, 1.0] + beta_dot[:, None] * rz[:, :, 0]
    return rot, omega


def test_angular_velocity_of_a_wandering_axis():
    # not periodic: the axis wanders while the body turns past π
    t = np.linspace(0.0, 2.0, 120)
    rot, truth = wobble(t, 1.6 * t + 0.5 * np.sin(2 * t), 1.6 + np.cos(2 * t),
                        0.4 * np.sin(3 * t), 1.2 * np.cos(3 * t))
    omega = sk.angular_velocity(rot[:, None], SplineBasis.of(t, periodic=False))[:, 0]
    assert np.abs(omega - truth).max() <= 1e-3 * np.abs(truth).max()
    # periodic and winding once over the loop, with a wobble: the turning base keeps it periodic
    n, period = 100, 2.0
    t = np.arange(n) * period / n
    w = 2 * np.pi / period
    rot, truth = wobble(t, w * t + 0.3 * np.sin(w * t), w + 0.3 * w * np.cos(w * t),
                        0.4 * np.sin(2 * w * t), 0.8 * w * np.cos(2 * w * t))
    omega = sk.angular_velocity(rot[:, None], SplineBasis.of(t, periodic=True))[:, 0]
    assert np.abs(omega - truth).max() <= 1e-4 * np.abs(truth).max()


def test_angular_velocity_through_a_turn_and_a_half_and_back():
    """No net turn over the loop, so the base stays fixed; the rotation about it passes π both ways,
    and about frame 0 it would pass 2π (where a moving axis makes the rotation vector jump)."""
    n, period = 120, 2.0
    t = np.arange(n) * period / n
    w = 2 * np.pi / period
    alpha, alpha_dot = 1.5 * np.pi * (1 - np.cos(w * t)), 1.5 * np.pi * w * np.sin(w * t)
    rot, truth = wobble(t, alpha, alpha_dot, 0.3 * np.sin(w * t), 0.3 * w * np.cos(w * t))
    omega = sk.angular_velocity(rot[:, None], SplineBasis.of(t, periodic=True))[:, 0]
    assert np.abs(omega - truth).max() <= 1e-5 * np.abs(truth).max()


# ------------------------------------------------------------------------------------------------
# angular momentum


def pendulum(t, l1=1.0, l2=0.6, w=2 * np.pi / 2.0):
    """A two-link planar pendulum (thin rods along X in the reference pose, hinged at the origin
    and at x = l1, turning about Z): θ1, θ2 and their rates at times t."""
    th1, th2 = 0.6 * np.sin(w * t), 0.8 * np.sin(2 * w * t + 0.3)
    return th1, th2, 0.6 * w * np.cos(w * t), 1.6 * w * np.cos(2 * w * t + 0.3)


def pendulum_momentum(th2, d1, d2, m1, m2, l1, l2):
    """Textbook L_z about the system COM: the two rods' spins plus the reduced mass μ = m1 m2 / (m1 + m2)
    times (c2 − c1) × (v2 − v1), with c2 − c1 = (l1/2) e(θ1) + (l2/2) e(θ1 + θ2)."""
    mu = m1 * m2 / (m1 + m2)
    rel = l1 ** 2 / 4 * d1 + l2 ** 2 / 4 * (d1 + d2) + l1 * l2 / 4 * np.cos(th2) * (2 * d1 + d2)
    return mu * rel + m1 * l1 ** 2 / 12 * d1 + m2 * l2 ** 2 / 12 * (d1 + d2)


def test_two_link_pendulum_angular_momentum():
    m1, m2, l1, l2 = 3.0, 1.5, 1.0, 0.6
    skel = sk.Skeleton.from_parents([-1, 0], [[l1, 0.0, 0.0]])
    coms0 = np.array([[l1 / 2, 0.0, 0.0], [l1 + l2 / 2, 0.0, 0.0]])
    inertia = np.array([m * l ** 2 / 12 * np.diag([0.0, 1.0, 1.0]) for m, l in ((m1, l1), (m2, l2))])
    masses = np.array([m1, m2])
    t = np.arange(200) * 2.0 / 200                                   # one period of θ1, two of θ2
    th1, th2, d1, d2 = pendulum(t)
    z = np.array([0.0, 0.0, 1.0])
    rot, trans = sk.forward(skel, th1[:, None] * z, np.zeros((200, 3)), (th2[:, None] * z)[:, None], np.zeros(3))
    coms = sk.segment_coms(rot, trans, coms0)
    e1 = np.stack([np.cos(th1), np.sin(th1), 0 * t], axis=1)
    e12 = np.stack([np.cos(th1 + th2), np.sin(th1 + th2), 0 * t], axis=1)
    assert_allclose(coms, np.stack([l1 / 2 * e1, l1 * e1 + l2 / 2 * e12], axis=1), atol=1e-12)
    perp1, perp12 = np.cross(z, e1), np.cross(z, e12)
    vel = np.stack([l1 / 2 * d1[:, None] * perp1,
                    l1 * d1[:, None] * perp1 + l2 / 2 * (d1 + d2)[:, None] * perp12], axis=1)
    omega = np.stack([d1[:, None] * z, (d1 + d2)[:, None] * z], axis=1)
    truth = pendulum_momentum(th2, d1, d2, m1, m2, l1, l2)
    exact = sk.angular_momentum(coms, vel, rot, omega, masses, inertia)
    assert_allclose(exact[:, :2], 0.0, atol=1e-12)
    assert_allclose(exact[:, 2], truth, rtol=1e-9, atol=1e-12)
    # the same from the periodic spline through the 200 frames
    basis = SplineBasis.of(t, periodic=True)
    spline_w = sk.angular_velocity(rot, basis)
    assert_allclose(spline_w, omega, atol=1e-4 * np.abs(omega).max())
    spline = sk.angular_momentum(coms, basis.derivative(coms, 1), rot, spline_w, masses, inertia)
    assert np.abs(spline[:, 2] - truth).max() <= 1e-3 * np.abs(truth).max()


def test_translation_alone_has_no_angular_momentum_and_a_spin_has_i_omega():
    rng = np.random.default_rng(5)
    f, s = 7, 4
    a = rng.normal(size=(s, 3, 3))
    inertia = a @ np.swapaxes(a, 1, 2)                                 # symmetric positive definite
    masses = rng.random(s) + 0.5
    rot = np.broadcast_to(Rotation.random(s, random_state=6).as_matrix(), (f, s, 3, 3))
    coms = rng.normal(size=(s, 3)) + rng.normal(size=(f, 1, 3))
    vel = np.broadcast_to(rng.normal(size=(f, 1, 3)), (f, s, 3))       # all moving together
    assert_allclose(sk.angular_momentum(coms, vel, rot, np.zeros((f, s, 3)), masses, inertia), 0.0, atol=1e-12)
    # one body spinning at 3 rad/s about a principal axis q of its (rotated) inertia: L = I ω, constant
    q = Rotation.from_rotvec([0.4, -0.3, 0.8]).as_matrix()
    body = q @ np.diag([1.0, 2.0, 5.0]) @ q.T
    t = np.linspace(0.0, 1.0, f)
    spin_rot = spin(q[:, 2], 3.0 * t)[:, None]
    omega = np.broadcast_to(3.0 * q[:, 2], (f, 1, 3))
    got = sk.angular_momentum(np.zeros((f, 1, 3)), np.zeros((f, 1, 3)), spin_rot, omega, [2.0], body[None])
    assert_allclose(got, np.broadcast_to(15.0 * q[:, 2], (f, 3)), atol=1e-12)


def test_angular_momentum_equals_that_of_the_points_of_rigid_clouds():
    """Two rigid clouds of point masses, tumbling and drifting: Σ_k m_k (x_k − c) × (u_k − v) over
    every point equals the segment sum with reference-pose inertias."""
    rng = np.random.default_rng(7)
    t = np.linspace(0.0, 1.5, 9)
    start = Rotation.random(2, random_state=8).as_matrix()
    r0, w0 = wobble(t, 2.0 * t + 0.4 * np.sin(3 * t), 2.0 + 1.2 * np.cos(3 * t),
                    0.5 * np.sin(2 * t), np.cos(2 * t))
    r1, w1 = wobble(t, -1.0 * t, -np.ones_like(t), 0.9 * np.cos(t), -0.9 * np.sin(t))
    rot = np.stack([r0 @ start[0], r1 @ start[1]], axis=1)              # (F, 2, 3, 3)
    omega = np.stack([w0, w1], axis=1)
    path = np.stack([np.stack([np.sin(t), np.cos(2 * t), t], 1), np.stack([t ** 2, 0 * t, -np.sin(t)], 1)], axis=1)
    speed = np.stack([np.stack([np.cos(t), -2 * np.sin(2 * t), 1 + 0 * t], 1),
                      np.stack([2 * t, 0 * t, -np.cos(t)], 1)], axis=1)
    label = np.repeat([0, 1], 40)
    mass = rng.random(80) + 0.2
    ref = rng.normal(size=(80, 3)) * [0.5, 0.2, 0.1]                   # each cloud about its own COM
    masses = np.bincount(label, mass)
    for g in range(2):
        ref[label == g] -= np.average(ref[label == g], axis=0, weights=mass[label == g])
    inertia = np.stack([np.einsum("k,kij->ij", mass[label == g],
                                  (ref[label == g] ** 2).sum(1)[:, None, None] * np.eye(3)
                                  - np.einsum("ki,kj->kij", ref[label == g], ref[label == g])) for g in range(2)])
    arm = np.einsum("fkij,kj->fki", rot[:, label], ref)                  # x_k − c_i
    x = path[:, label] + arm
    u = speed[:, label] + np.cross(omega[:, label], arm)
    c = np.einsum("k,fki->fi", mass, x) / mass.sum()
    v = np.einsum("k,fki->fi", mass, u) / mass.sum()
    truth = np.einsum("k,fki->fi", mass, np.cross(x - c[:, None], u - v[:, None]))
    got = sk.angular_momentum(path, speed, rot, omega, masses, inertia)
    assert_allclose(got, truth, rtol=1e-10, atol=1e-10 * np.abs(truth).max())

"""The articulated model: its Jacobian, the joint limits, the start it keeps, skinning, and a run."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from conftest import SAMPLES
from test_skeleton import ADJACENCY, chain_clip
from usd_retarget.models import articulated as art
from usd_retarget.motion.splines import SplineBasis
from usd_retarget.geometry.rigid import fit_groups
from usd_retarget.models.skeleton import forward, skeleton_from_segments, virtual_seams


def chain_problem(limits=None, frames=24, seed=0, periodic=True, **options):
    """The hinged and ball-jointed chain of test_skeleton as an articulated problem, with goals
    that ask for a different motion (the input's momenta, changed)."""
    rest, tri, labels, points, _, _ = chain_clip(frames)
    masses = np.array([3.0, 5.0, 2.0, 1.0])
    skel = skeleton_from_segments(points, labels, ADJACENCY[:3], masses, triangles=tri)
    fits = fit_groups(points[0], points, labels, groups=4, residuals=False)
    reference = fits.reference_centroids
    pivot = reference[skel.root]
    seconds = np.arange(frames) / 24.0
    basis = SplineBasis.of(seconds, periodic)
    q0 = art.initial_variables(skel, fits.rotations, fits.translations, pivot, periodic)
    inertia = masses[:, None, None] * np.diag([0.02, 0.3, 0.3])[None]
    rng = np.random.default_rng(seed)
    rot, trans = forward(skel, q0[:, :3], q0[:, 3:6], q0[:, 6:].reshape(frames, -1, 3), pivot)
    com = np.einsum("fsij,sj->fsi", rot, reference) + trans
    p_mesh = masses[None, :, None] * basis.derivative(com)
    p_goal = p_mesh * 0.7 + rng.normal(scale=0.2, size=p_mesh.shape)
    L_goal = rng.normal(scale=0.5, size=(frames, 3))
    problem = art.build(skel, pivot, reference, basis, q0, masses, inertia, p_goal, p_goal.sum(axis=1), L_goal,
                        p_mesh, np.zeros((frames, 3)), c=1.0, weights=masses / masses.sum(),
                        regulariser=np.full(4, 1e-2), height=1.0, limits=limits, **options)
    return problem, (points, tri, labels, rot, trans)


@pytest.mark.parametrize("periodic", [True, False])
def test_jacobian_matches_central_differences(periodic):
    problem, _ = chain_problem(periodic=periodic)
    x = problem.basis.coefficients(problem.q0).ravel()
    x = x + np.random.default_rng(1).normal(scale=0.05, size=x.size)
    jac = problem.jacobian(x).toarray()
    eps = 1e-6
    cols = np.random.default_rng(2).choice(x.size, 40, replace=False)
    for k in cols:
        e = np.zeros_like(x)
        e[k] = eps
        fd = (problem.residuals(x + e) - problem.residuals(x - e)) / (2 * eps)
        assert np.abs(jac[:, k] - fd).max() <= 1e-5 * max(np.abs(fd).max(), 1.0), k


def test_the_model_starts_from_the_mesh_figures():
    """At the input the model's momenta and angular momentum are the mesh's own (it adds changes)."""
    problem, _ = chain_problem()
    q0 = problem.q0
    P, p, L, _, gap = problem.evaluate(q0, problem.basis.derivative(q0))
    np.testing.assert_allclose(p, problem.p_mesh, atol=1e-12)
    np.testing.assert_allclose(L, problem.L_mesh, atol=1e-12)
    assert np.abs(gap).max(initial=0.0) <= 1e-12


def test_limits_correct_a_hyperextended_joint():
    """The ball joint's x component goes to +0.4 rad in the input; limited to 0.2, the result stays
    within it at every frame (and without the limit the same goals take it beyond)."""
    free, _ = chain_problem(max_joint_change=np.inf, angular_weight=100.0)      # goals that push it out
    out = art.solve(free)
    ball = 1                                                              # joints numbered by child segment
    reached = out.x[:, 6 + 3 * ball]
    assert reached.max() > 0.25                                           # the goals push it out
    lower = np.full((3, 3), -np.pi)
    upper = np.full((3, 3), np.pi)
    upper[ball, 0] = 0.2
    limited, _ = chain_problem(limits=(lower, upper), max_joint_change=np.inf, angular_weight=100.0)
    res = art.solve(limited)
    assert res.success and res.max_joint_limit_violation <= 1e-9
    assert res.x[:, 6 + 3 * ball].max() <= 0.2 + 1e-9
    assert res.cost < res.initial_cost


def test_solve_lowers_the_cost_and_keeps_bones():
    problem, _ = chain_problem()
    res = art.solve(problem)
    assert res.success and res.cost < 0.5 * res.initial_cost
    bones = art.bone_lengths(problem.skeleton, res.rotations, res.translations, problem.reference_coms)
    assert np.abs(bones / bones[:1] - 1).max() <= 1e-9
    change = np.abs(res.x[:, 6:] - problem.q0[:, 6:]).max()
    assert change <= art.MAX_JOINT_CHANGE + 0.05                   # the bound (on control points)


def test_skin_is_rigid_inside_segments_and_the_identity_at_the_input():
    problem, (points, tri, labels, rot, trans) = chain_problem()
    from usd_retarget.geometry.deformation import blend_weights

    weights = blend_weights(tri, labels, 4, points=points[0], width=0.1)
    zero = np.zeros((points.shape[0], 3))
    assert np.abs(art.skin(points, weights, (rot, trans), (rot, trans), zero, zero) - points).max() <= 1e-12
    res = art.solve(problem)
    moved = art.skin(points, weights, (rot, trans), (res.rotations, res.translations), zero, zero)
    inside = np.asarray(weights.max(axis=1).todense()).ravel() > 1 - 1e-12
    for s in range(4):                                   # each segment's interior: a rigid motion
        v = np.flatnonzero(inside & (labels == s))
        assert v.size >= 4
        fit = fit_groups(points[0][v], moved[:, v], np.zeros(v.size, np.int64))
        assert np.sqrt(fit.residual_sq.max() / v.size) <= 1e-9
        before = fit_groups(points[0][v], points[:, v], np.zeros(v.size, np.int64))
        assert np.sqrt(before.residual_sq.max() / v.size) <= 1e-9


def test_joint_change_bounds_keep_the_skinned_edges_within_the_budget():
    """edge_sensitivity's first-order bound: every joint turned by its whole bound, each component
    either way in every frame, keeps every edge of the skinned mesh within the budget (to second
    order), and twice the bounds breaks it (the bound is not loose by more than that)."""
    from usd_retarget.geometry.deformation import blend_weights, edge_change_figures
    from usd_retarget.models.skeleton import joint_positions

    problem, (points, tri, labels, rot, trans) = chain_problem()
    skel, q0, f = problem.skeleton, problem.q0, problem.frames
    weights = blend_weights(tri, labels, 4, points=points[0], width=0.1)
    sensitivity = art.edge_sensitivity(skel, points, weights, tri, joint_positions(skel, rot, trans),
                                       block_elements=1 << 12)          # several frame blocks
    assert np.array_equal(np.unique(sensitivity[0]), np.arange(skel.joint_count))   # every joint has a band
    budget = 0.02
    bounds = art.joint_change_bounds(sensitivity, skel.joint_count, budget)
    assert np.all(bounds > 0) and np.all(np.isfinite(bounds))
    np.testing.assert_array_equal(art.joint_change_bounds(sensitivity, skel.joint_count, budget, cap=1e-4),
                                  np.full(skel.joint_count, 1e-4))

    def worst(scale, seed):
        sign = np.random.default_rng(seed).choice([-1.0, 1.0], size=(f, skel.joint_count, 3))
        joint = q0[:, 6:].reshape(f, -1, 3) + scale * sign * bounds[None, :, None]
        after = forward(skel, q0[:, :3], q0[:, 3:6], joint, problem.pivot)
        zero = np.zeros((f, 3))
        return edge_change_figures(points, art.skin(points, weights, (rot, trans), after, zero, zero), tri)[0]

    for seed in range(4):
        assert worst(1.0, seed) <= budget * 1.02
    assert max(worst(2.0, seed) for seed in range(4)) > budget


def test_articulated_run_on_the_sample_quadruped(tmp_path):
    from usd_retarget import pipeline
    from usd_retarget.usd.writing import validate

    out = tmp_path / "out.usda"
    res = pipeline.retarget(str(SAMPLES / "quadruped_gallop.usdc"), str(SAMPLES / "camel_gallop.usdc"), str(out),
                            pipeline.RetargetOptions(model="articulated"), progress=False)
    r = res.report
    assert r["model"] == "articulated" and r["objective"]["method"] == "lm"
    assert r["objective"]["success"] and res.output
    assert r["constraints"]["max_joint_limit_violation"] <= 1e-9
    assert r["skeleton"]["max_bone_length_change"] <= 1e-6
    assert len(r["skeleton"]["joints"]) == r["segments"]["count"] - 1
    assert r["momentum"]["after"]["total_rms"] < 0.5 * r["momentum"]["before"]["total_rms"]
    assert r["angular_momentum"]["after"]["total_rms"] < r["angular_momentum"]["before"]["total_rms"]
    assert r["deformation"]["max_edge_change"] <= 0.05
    g = r["ground"]                                      # measured on the written mesh, not enforced
    assert g["enforced"] == [] and g["constraints"] == {} and g["terms"] == {}
    assert g["after"].keys() == g["before"].keys() and g["after"] != g["before"]
    assert validate(str(out)) == []
    _skeleton_moves_with_the_mesh(out, r)
    # the generator turns every leg joint about +X only: hinges about X
    legs = {n: f for n, f in r["skeleton"]["joint_freedoms"].items() if n.split("-")[1].endswith(("_upper", "_foot"))}
    assert len(legs) == 8
    for name, f in legs.items():
        assert f["kind"] == "hinge" and f["explained"] >= 0.99 and abs(f["axes"][0][0]) >= 0.99, (name, f)


def _skeleton_moves_with_the_mesh(path, report):
    """The layer's guide UsdSkel skeleton, as UsdSkel poses it, puts every joint where the written
    mesh's own segment (its rigid fit from the first frame) carries the joint's rest position."""
    from pxr import Usd, UsdGeom, UsdSkel

    from usd_retarget.usd import schema
    from usd_retarget.usd.reading import read_animation, read_subset_family
    from usd_retarget.geometry.rigid import vertex_labels_from_triangles

    stage = Usd.Stage.Open(str(path))
    skel = UsdSkel.Skeleton(stage.GetPrimAtPath(report["skeleton"]["usd"]))
    assert skel and not UsdSkel.BindingAPI(stage.GetPrimAtPath(report["target"]["prim"])).GetSkeletonRel().GetTargets()
    cache = UsdSkel.Cache()
    cache.Populate(UsdSkel.Root(skel.GetPrim().GetParent()), Usd.TraverseInstanceProxies())
    query = cache.GetSkelQuery(skel)
    segments = list(schema.attribute(skel.GetPrim(), schema.JOINT_SEGMENTS).Get())
    # the joints' change bounds as the report gives them (the root, first, has none)
    bounds = list(schema.attribute(skel.GetPrim(), schema.JOINT_CHANGE_BOUNDS).Get())
    by_child = {j.split("-")[1]: b for j, b in report["skeleton"]["joint_change_bounds"].items()}
    assert bounds[0] == 0.0 and np.allclose(bounds[1:], [by_child[s] for s in segments[1:]])
    assert 0 < min(bounds[1:]) and max(bounds[1:]) <= art.MAX_JOINT_CHANGE
    anim = read_animation(path)
    names, labels = read_subset_family(path, anim.prim_path, "retargetSegments")
    vlab = vertex_labels_from_triangles(anim.triangles, anim.topology.triangle_labels_from_faces(labels),
                                        anim.vertex_count)
    fits = fit_groups(anim.points[0], anim.points, vlab, groups=len(names))
    rest = np.array([np.array(m.ExtractTranslation()) for m in skel.GetBindTransformsAttr().Get()])
    height = np.ptp(anim.points[0][:, anim.up_index])
    for f in (0, anim.frame_count // 3, anim.frame_count - 1):
        world = query.ComputeJointWorldTransforms(UsdGeom.XformCache(float(anim.time_codes[f])))
        got = np.array([np.array(m.ExtractTranslation()) for m in world])
        seg = [list(names).index(n) for n in segments]
        want = np.einsum("jik,jk->ji", fits.rotations[f, seg], rest) + fits.translations[f, seg]
        assert np.abs(got - want).max() <= 0.02 * height, f


def test_bad_joint_limits_file_is_one_line_and_status_2(tmp_path, capsys):
    from usd_retarget.cli import main

    limits = tmp_path / "limits.json"
    limits.write_text(json.dumps({"no_such_joint": {"lower": [0, 0, 0], "upper": [1, 1, 1]}}))
    out = tmp_path / "out.usda"
    code = main(["run", str(SAMPLES / "quadruped_gallop.usdc"), str(SAMPLES / "camel_gallop.usdc"), "-o", str(out),
                 "--model", "articulated", "--joint-limits", str(limits), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and not out.exists()
    assert len(err) == 1 and str(limits) in err[0] and "no_such_joint" in err[0]


def test_virtual_seam_points_cost_what_the_points_cost():
    rng = np.random.default_rng(4)
    pairs = np.array([[0, 1]] * 7 + [[1, 2]] * 3)
    points = rng.normal(size=(10, 3))
    unique, virtual = virtual_seams(pairs, points)
    assert unique.tolist() == [[0, 1], [1, 2]] and virtual.shape == (2, 4, 4)
    for k, pair in enumerate(unique):
        g_rot, g_trans = rng.normal(size=(3, 3)), rng.normal(size=3)
        mine = (pairs == pair).all(axis=1)
        direct = (((points[mine] @ g_rot.T) + g_trans) ** 2).sum()
        via = (((virtual[k, :, :3] @ g_rot.T) + virtual[k, :, 3:] * g_trans) ** 2).sum()
        assert abs(direct - via) <= 1e-9 * direct


def test_default_limits_cover_both_motions_and_skip_unmatched_joints():
    target = np.zeros((4, 6 + 3 * 2))
    target[:, 6:9] = np.array([[0.0], [0.2], [0.4], [0.1]]) * np.ones((1, 3))
    source = np.full((4, 2, 3), np.nan)
    source[:, 0] = np.array([[-0.2], [0.0], [0.1], [0.0]]) * np.ones((1, 3))   # joint 0 matched, joint 1 not
    lower, upper = art.joint_limits(target, source, margin=0.1, fraction=0.25)
    np.testing.assert_allclose(lower[0], -0.2 - 0.15)                   # range 0.6: 0.15 each side
    np.testing.assert_allclose(upper[0], 0.4 + 0.15)
    np.testing.assert_allclose(lower[1], -0.1)                          # the target alone: 0, widened 0.1
    np.testing.assert_allclose(upper[1], 0.1)
    assert np.isfinite(lower).all() and np.isfinite(upper).all()


def test_limits_that_hold_the_input_do_not_move_it():
    """Limits at exactly the input's own range: the input is feasible, though its spline's control
    points overshoot that range, so with (almost) no room to change nothing moves."""
    problem, _ = chain_problem()
    lower, upper = art.joint_limits(problem.q0, margin=0.0, fraction=0.0)
    held, _ = chain_problem(limits=(lower, upper), max_joint_change=1e-6)
    c0 = held.basis.coefficients(held.q0)[:, 6:]
    assert (c0 > upper.reshape(1, -1) + 1e-6).any()                 # the overshoot is there
    res = art.solve(held)
    assert np.abs(res.x[:, 6:] - held.q0[:, 6:]).max() <= 1e-5
    # where the input touches a limit, its kept control points let a frame past it by no more than
    # their own allowed change (1e-6 here), never by the overshoot's size
    assert res.max_joint_limit_violation <= 1e-6 + 1e-12


def test_the_articulated_problem_is_a_program_the_lm_backend_holds():
    """Its residual blocks by name and its box: the lm backend holds them and the COM model's
    backends do not; the blocks' values add up to the cost, and the result names what it held."""
    from usd_retarget.solvers.backends import optimise, unheld

    problem, _ = chain_problem()
    program = problem.program()
    assert [t.name for t in program.terms] == ["total", "segment", "angular", "regulariser",
                                               "rotation_regulariser", "seams"]      # no ground rows: no between
    assert program.terms[-1].stop == problem.residuals(program.x0).size // problem.frames
    assert unheld(program, "lm") == [] and len(unheld(program, "admm")) == len(program.terms) + 1
    r = problem.residuals(program.x0)
    assert sum(program.term_values(program.x0).values()) == pytest.approx(float(r @ r), rel=1e-12)
    res = optimise(problem, "lm")
    assert res.enforced == ("joint_limits",) and res.violations["joint_limits"] <= 0.0
    assert res.cost == pytest.approx(0.5 * sum(res.terms.values()), rel=1e-9)
    with pytest.raises(Exception, match="--method socp cannot hold"):
        optimise(problem, "socp")


def _chain_contacts(kinds=("penetration",), frames=24, periodic=True, push=0.0, float_weight=0.0, stretch=False,
                    max_stretch=0.05):
    """The chain problem with its tip segment (3) on a ground: the ground plane at the tip's lowest
    height over the clip plus a third of its swing, so the tip goes under it in some frames.
    push: m/s down added to every segment's goal velocity (the goal then sinks the body)."""
    import scipy.sparse as sp

    from usd_retarget.ground.analysis import Ground
    from usd_retarget.models import articulated_ground as ag

    problem, (points, tri, labels, rot, trans) = chain_problem(frames=frames, periodic=periodic)
    up = 1
    tip = points[:, labels == 3, up]
    height = float(tip.min() + 0.3 * (tip.max() - tip.min()))
    contact = np.zeros((frames, 4), bool)
    contact[:, 3] = True
    ground = Ground(up, (0, 2), height, np.zeros(3), contact, sp.csr_matrix((frames, points.shape[1]), dtype=bool),
                    np.zeros(frames, bool), tuple(np.zeros((0, 3)) for _ in range(frames)), 1.0,
                    {"height": 0.05, "speed": 0.5, "min_points": 3})
    blend = sp.csr_matrix((np.ones(labels.size), (np.arange(labels.size), labels)), shape=(labels.size, 4))
    path = np.zeros((frames, 3))
    pivot = problem.pivot
    contacts = ag.select_contacts(ground, points, blend, (rot, trans), path, path, np.zeros(3), problem.basis,
                                  meters_per_unit=1.0, skate="skate" in kinds, masses=problem.masses,
                                  float_weight=float_weight)
    assert set(contacts.segments[:, 0]) == {3}
    p_goal = problem.p_goal.copy()
    p_goal[..., up] -= push * problem.masses[None, :]
    built = art.build(problem.skeleton, pivot, problem.reference_coms, problem.basis, problem.q0, problem.masses,
                      problem.inertia, p_goal, p_goal.sum(axis=1), problem.L_goal, problem.p_mesh,
                      problem.L_mesh, c=1.0, weights=problem.masses / problem.masses.sum(),
                      regulariser=problem.regulariser, height=1.0, contacts=contacts,
                      stretch=_tip_leg(problem) if stretch else None, max_stretch=max_stretch)
    return built, points, height


def _tip_leg(problem):
    """A Stretch of the chain's limb down to its tip (segment 3): the root's child on its way."""
    from usd_retarget.models.skeleton import stretch_of

    skel = problem.skeleton
    top = 3
    while skel.parents[top] != skel.root:
        top = int(skel.parents[top])
    return stretch_of(skel, problem.reference_coms, [top])


def _without_contacts(problem):
    """The same problem built without contact rows: no rows, and the start not lifted."""
    q0 = problem.q0.copy()
    q0[:, 3:6] -= problem.lift
    return dataclasses.replace(problem, contacts=None, q0=q0, lift=np.zeros(3), _start={})


def _assert_jacobian_matches(problem, x, columns=40, eps=1e-6):
    """problem.jacobian(x) against central differences of its residuals in `columns` random columns."""
    jac = problem.jacobian(x).toarray()
    for k in np.random.default_rng(3).choice(x.size, columns, replace=False):
        e = np.zeros_like(x)
        e[k] = eps
        fd = (problem.residuals(x + e) - problem.residuals(x - e)) / (2 * eps)
        assert np.abs(jac[:, k] - fd).max() <= 1e-4 * max(np.abs(fd).max(), 1.0), k


@pytest.mark.parametrize("periodic", [True, False])
def test_contact_rows_jacobian_matches_central_differences(periodic):
    """The ground's rows, slides from a frame to its next included (the third input, q(t + 1))."""
    problem, _, _ = _chain_contacts(("penetration", "skate"), periodic=periodic, float_weight=0.01)
    assert problem.between_weight == 1.0 and chain_problem()[0].between_weight == 0.0   # on with contact rows
    problem = dataclasses.replace(problem, between_weight=0.0, _start={})     # q(t + 1) for the slides alone
    assert len(problem._matrices()) == 3
    assert problem.contacts.kinds == ("skate", "stance_height", "penetration", "lowest", "float")
    x = problem.basis.coefficients(problem.q0).ravel()
    _assert_jacobian_matches(problem, x + np.random.default_rng(1).normal(scale=0.02, size=x.size))


def test_contact_points_are_carried_as_the_mesh_is_and_never_go_deeper():
    """At the start the contact points are the mesh's own vertices; the solve keeps each no deeper
    below the ground than it was (and on or above it where it was), by the lm backend's augmented
    Lagrangian; without the rows the same goals sink the tip further."""
    from usd_retarget.models import articulated_ground as ag

    problem, points, height = _chain_contacts(periodic=False, push=0.5)
    c = problem.contacts
    rot, trans = problem.start()["rot"], problem.start()["trans"]
    here = ag.positions(c, rot, trans, np.arange(problem.frames))
    assert c.lift > 0 and np.allclose(problem.lift, [0, c.lift, 0])                 # the start is lifted
    np.testing.assert_allclose(here, points[:, c.vertices] + problem.lift, atol=1e-9)
    res = art.solve(problem, max_iter=100)
    assert res.success and "penetration" in res.raw.enforced, res.message
    after = ag.positions(c, res.rotations, res.translations, np.arange(problem.frames))[..., 1]
    before = points[:, c.vertices, 1]                                               # the mesh's own
    allowed = np.minimum(before, height)                    # at or above the ground, or no deeper
    assert (after >= allowed - ag.HELD_TOLERANCE).all()
    assert res.raw.violations["penetration"] <= ag.HELD_TOLERANCE
    free = art.solve(_without_contacts(problem), max_iter=100)
    sunk = ag.positions(c, free.rotations, free.translations, np.arange(problem.frames))[..., 1]
    assert (sunk < allowed - 10 * ag.HELD_TOLERANCE).any()              # the rows were needed


def test_each_frames_lowest_vertex_is_brought_up_to_the_ground():
    """The "lowest" row: every frame's lowest vertex ends at or above the ground, though the start
    has it below in some frames (the ground is cut through the tip's swing); the lift is the
    start's deepest depth, and the stance rows allow it. Without contact rows it stays below."""
    from usd_retarget.models import articulated_ground as ag

    problem, points, height = _chain_contacts(("penetration", "skate"), periodic=True)
    c = problem.contacts
    frames = np.arange(problem.frames)
    mesh = points[:, :, c.up].min(axis=1)                                           # the mesh's lowest
    assert mesh.min() < height - 0.05                                               # deep in the input
    assert c.lift == pytest.approx(height - mesh.min())
    start = ag.lowest_positions(c, problem.start()["rot"], problem.start()["trans"], frames)[:, c.up]
    np.testing.assert_allclose(start, mesh + c.lift, atol=1e-9)                     # lifted by a constant
    assert start.min() == pytest.approx(height)
    res = art.solve(problem, max_iter=100)
    assert res.success and "lowest" in res.raw.enforced, res.message
    after = ag.lowest_positions(c, res.rotations, res.translations, frames)[:, c.up]
    assert after.min() >= height - ag.HELD_TOLERANCE
    assert res.raw.violations["lowest"] <= ag.HELD_TOLERANCE
    free = art.solve(_without_contacts(problem), max_iter=100)
    assert ag.lowest_positions(c, free.rotations, free.translations, frames)[:, c.up].min() < height - 0.05


def test_the_float_term_brings_floating_frames_down():
    """--float-weight: the "float" term (each frame's lowest vertex above the ground, as a
    momentum) is a term of the program, and it lowers the frames that float: after the solve the
    mean height of the lowest vertex over the ground is well under the run's without it, every
    frame still on or above the ground. With the goals pushing the body up (push < 0) the frames
    float without it."""
    from usd_retarget.models import articulated_ground as ag

    def run(weight):
        problem, _, height = _chain_contacts(("penetration", "skate"), periodic=False, push=-0.3, float_weight=weight)
        res = art.solve(problem, max_iter=100)
        assert res.success, res.message
        c = problem.contacts
        low = ag.lowest_positions(c, res.rotations, res.translations, np.arange(problem.frames))[:, c.up] - height
        return problem, res, low

    without, res0, low0 = run(0.0)
    held, res1, low1 = run(0.05)
    assert "float" not in without.contacts.kinds and "float" in held.contacts.kinds
    assert [t.name for t in held.program().terms if t.name == "float"] == ["float"]
    assert low1.min() >= -ag.HELD_TOLERANCE and low0.min() >= -ag.HELD_TOLERANCE
    assert low0.mean() > 0.02 and low1.mean() < 0.5 * low0.mean(), (low0.mean(), low1.mean())
    assert res1.raw.terms["float"] < 0.25 * held.program().term_values(res0.raw.x)["float"]   # the term, at each end


def test_float_weight_needs_contacts_stance():
    from usd_retarget import pipeline
    from usd_retarget.errors import OptionError

    with pytest.raises(OptionError, match="--float-weight needs --contacts stance"):
        pipeline.RetargetOptions(model="articulated", contacts="penetration", float_weight=0.01)
    with pytest.raises(OptionError, match="does not use --float-weight"):
        pipeline.RetargetOptions(model="com", float_weight=0.01)


def test_articulated_run_holds_penetration_on_the_sample_with_contacts(tmp_path):
    """--contacts penetration: the report names the rows, their worst excess and the segments, and
    says they were enforced; the written mesh goes no deeper under the initial target's ground than
    the run without them (measured outside, every vertex near the ground)."""
    from usd_retarget import pipeline

    source, target = str(SAMPLES / "quadruped_gallop.usdc"), str(SAMPLES / "camel_gallop.usdc")
    plain = pipeline.retarget(source, target, str(tmp_path / "plain.usdc"),
                              pipeline.RetargetOptions(model="articulated"), progress=False).report
    held = pipeline.retarget(source, target, str(tmp_path / "held.usdc"),
                             pipeline.RetargetOptions(model="articulated", contacts="penetration"),
                             progress=False).report
    c = held["contacts"]
    rows = ["penetration", "lowest"]
    assert c["constraints"] == rows and c["points"] > 0 and c["segments"]
    assert all(c["violations_m"][k] <= c["tolerance_m"] for k in rows) and c["lift_m"] >= 0.0
    assert held["ground"]["enforced"] == rows and set(rows) <= set(held["constraints"]["enforced"])
    assert "contacts" not in plain and plain["ground"]["enforced"] == []
    depth = [r["ground"]["outside"]["after"]["penetration_p95_mm"] for r in (plain, held)]
    assert depth[1] <= min(depth[0], 1.0), depth            # every frame's lowest vertex: on or above
    with pytest.raises(Exception, match="need --contacts with --model articulated"):
        pipeline.retarget(source, target, str(tmp_path / "y.usdc"),
                          pipeline.RetargetOptions(model="articulated", ballistic=False), progress=False)
    with pytest.raises(Exception, match="needs the target's ground"):
        pipeline.retarget(source, target, str(tmp_path / "x.usdc"),
                          pipeline.RetargetOptions(model="articulated", contacts="penetration", ground=False),
                          progress=False)
    assert not (tmp_path / "x.usdc").exists()


def test_joint_freedoms_tell_a_hinge_a_universal_joint_and_a_ball():
    """Rotation vectors with a known spread: about one axis (plus 2 % noise), about two, about
    all three; and a joint that does not move. The kind, the axis and the explained share follow,
    pooling two motions and leaving out NaN rows (no source partner)."""
    from usd_retarget.models.joints import joint_freedoms

    rng = np.random.default_rng(0)
    t = np.linspace(0.0, 2.0 * np.pi, 48, endpoint=False)
    axis = np.array([0.6, 0.8, 0.0])
    hinge = 0.5 * np.sin(t)[:, None] * axis + 0.01 * rng.normal(size=(48, 3))
    universal = np.stack([0.4 * np.sin(t), 0.3 * np.cos(2 * t), 0.005 * rng.normal(size=48)], axis=1)
    ball = 0.3 * rng.normal(size=(48, 3))
    still = np.zeros((48, 3))
    target = np.stack([hinge, universal, ball, still], axis=1)               # (F, J, 3)
    source = target + 0.001 * rng.normal(size=target.shape)
    source[:, 3] = 0.0                                                       # still in both
    source[:10] = np.nan
    f = joint_freedoms(target, source)
    assert [j.kind for j in f] == ["hinge", "universal", "ball", "hinge"]
    assert [j.dof for j in f] == [1, 2, 3, 1] and f[0].frames == 48 + 38
    assert abs(abs(f[0].axes[0] @ axis) - 1.0) < 1e-3 and f[0].explained > 0.99
    assert f[1].explained >= 0.9 and abs(f[1].axes[2, 2]) > 0.99                # the still axis is z
    assert f[2].explained == pytest.approx(1.0) and f[3].explained == 1.0
    assert f[0].spread[0] == pytest.approx(0.5 / np.sqrt(2), rel=0.05)         # RMS of 0.5 sin


def test_fitted_joints_turn_only_about_their_axes():
    """--joints fitted on the test chain (a hinge about Z, a ball joint, a hinge about Y): the
    fit finds them; the reduced program's Jacobian is the full one times the axes map (central
    differences); its solve changes each hinge only about its axis, keeps the joint-limit box on
    the control points, and still lowers the cost."""
    from usd_retarget.models.joints import joint_freedoms
    from usd_retarget.solvers.nonlinear import solve_lm

    problem, _ = chain_problem()
    f = problem.frames
    freedoms = joint_freedoms(problem.q0[:, 6:].reshape(f, -1, 3))
    kinds = [j.kind for j in freedoms]
    assert kinds.count("hinge") == 2 and kinds.count("ball") + kinds.count("universal") == 1, kinds
    reduced = dataclasses.replace(problem, axes=tuple(j.axes[:j.dof].T for j in freedoms), _start={})
    program = reduced.program()
    z = np.random.default_rng(4).normal(scale=0.01, size=program.x0.size)
    jac = program.jacobian(z).toarray()
    for k in np.random.default_rng(5).choice(z.size, 25, replace=False):
        e = np.zeros_like(z)
        e[k] = 1e-6
        fd = (program.residuals(z + e) - program.residuals(z - e)) / 2e-6
        assert np.abs(jac[:, k] - fd).max() <= 1e-5 * max(np.abs(fd).max(), 1.0)
    res = solve_lm(reduced, program, max_iter=60)
    assert res.cost < res.initial_cost
    c = reduced.controls(res.x).reshape(problem.q0.shape)
    assert (c >= problem.lower - 1e-9).all() and (c <= problem.upper + 1e-9).all()
    change = (c - problem.basis.coefficients(problem.q0))[:, 6:].reshape(f, -1, 3)
    for j, fr in enumerate(freedoms):
        if fr.kind == "hinge":
            off_axis = change[:, j] - np.outer(change[:, j] @ fr.axes[0], fr.axes[0])
            assert np.abs(off_axis).max() <= 1e-12 and np.abs(change[:, j]).max() > 1e-4


@pytest.mark.parametrize("periodic", [True, False])
def test_ballistic_rows_jacobian_matches_central_differences(periodic):
    """The flight steps compare a frame with its next (q and q̇ there: the fourth input)."""
    problem, _, _ = _chain_contacts(("penetration", "skate"), periodic=periodic)
    flight = np.zeros(problem.frames, bool)
    flight[5:9] = True
    problem = dataclasses.replace(problem, flight=flight, ballistic_weight=0.1, gravity=np.array([0.0, -9.8, 0.0]),
                                  between_weight=0.0, _start={})
    assert len(problem._matrices()) == 4
    names = [t.name for t in problem.program().terms]
    assert names[-1] == "ballistic"
    x = problem.basis.coefficients(problem.q0).ravel()
    x = x + np.random.default_rng(1).normal(scale=0.02, size=x.size)
    _assert_jacobian_matches(problem, x)
    r = problem.residuals(x).reshape(problem.frames, -1)[:, -6:]
    assert np.all(r[~flight] == 0.0) and np.abs(r[flight]).max() > 0


@pytest.mark.parametrize("periodic", [True, False])
def test_between_rows_see_an_alternation_the_frames_velocities_do_not(periodic):
    """The between term (the COM model's, in the articulated model's rows): its Jacobian matches
    central differences; it is 0 at the start; a change that alternates from frame to frame, which
    the frames' momentum rows barely see, costs in it; a smooth change costs little; no step
    follows the last frame of a clip that does not loop."""
    problem, _ = chain_problem(frames=24, periodic=periodic, between_weight=1.0)
    program = problem.program()
    term = next(t for t in program.terms if t.name == "between")
    assert term.stop - term.start == 3 + 3 * problem.masses.size
    x0 = problem.basis.coefficients(problem.q0)
    rows = lambda x: problem.residuals(x.ravel()).reshape(problem.frames, -1)[:, term.start:term.stop]
    assert np.abs(rows(x0)).max() <= 1e-9
    _assert_jacobian_matches(problem, x0.ravel() + np.random.default_rng(1).normal(scale=0.02, size=x0.size))
    f = problem.frames
    sign = np.where(np.arange(f) % 2 == 0, 1.0, -1.0)[:, None]
    q_alt = problem.q0.copy()
    q_alt[:, 3:6] += 0.01 * sign                                     # the root moves 1 cm, alternating
    q_smooth = problem.q0.copy()
    q_smooth[:, 3:6] += 0.01 * np.sin(2 * np.pi * np.arange(f) / f)[:, None]
    alt, smooth = rows(problem.basis.coefficients(q_alt)), rows(problem.basis.coefficients(q_smooth))
    total = slice(0, 3)
    frame_total = lambda q: problem.residuals(problem.basis.coefficients(q).ravel()).reshape(f, -1)[:, :3]
    inner = slice(3, f - 4)                                          # away from a clip's two ends
    seen = np.abs(frame_total(q_alt) - frame_total(problem.q0))[inner].max()
    assert np.abs(alt[inner, total]).max() > 10 * max(seen, 1e-12)   # the frames' rows barely see it
    assert np.abs(alt[inner, total]).max() > 20 * np.abs(smooth[inner, total]).max()
    if not periodic:
        assert np.abs(alt[-1]).max() == 0.0


def test_no_contact_rows_without_a_segment_on_the_ground():
    """select_contacts gives None (and the run's report says why) when no segment touches the
    ground or no row is asked for."""
    import scipy.sparse as sp

    from usd_retarget.ground.analysis import Ground
    from usd_retarget.models import articulated_ground as ag

    problem, (points, tri, labels, rot, trans) = chain_problem()
    f = problem.frames
    ground = Ground(1, (0, 2), float(points[..., 1].min()), np.zeros(3), np.zeros((f, 4), bool),
                    sp.csr_matrix((f, points.shape[1]), dtype=bool), np.ones(f, bool),
                    tuple(np.zeros((0, 3)) for _ in range(f)), 1.0, {"height": 0.05, "speed": 0.5, "min_points": 3})
    blend = sp.csr_matrix((np.ones(labels.size), (np.arange(labels.size), labels)), shape=(labels.size, 4))
    path = np.zeros((f, 3))
    args = (ground, points, blend, (rot, trans), path, path, np.zeros(3), problem.basis)
    assert ag.select_contacts(*args, meters_per_unit=1.0) is None
    touching = dataclasses.replace(ground, contact=np.ones((f, 4), bool))
    assert ag.select_contacts(touching, *args[1:], meters_per_unit=1.0, skate=False, penetration=False) is None
    assert ag.select_contacts(touching, *args[1:], meters_per_unit=1.0).count > 0


def test_stances_come_from_the_source_through_the_match():
    """A source segment stands where at least three of its vertices are still contact points; a
    target segment takes its partner's stances, or its own contacts without a partner."""
    import scipy.sparse as sp

    from usd_retarget.models.articulated_ground import source_stances

    frames, labels = 6, np.array([0, 0, 0, 1, 1, 1, 1])
    points = np.zeros((frames, labels.size), bool)
    points[0:3, 3:7] = True                        # segment 1 stands in frames 0-2 (4 points)
    points[3:5, 3:5] = True                        # two points only: not standing
    points[4, 0:3] = True                          # segment 0 stands in frame 4
    ground = type("G", (), {"points": sp.csr_matrix(points), "frames": frames})()
    own = np.zeros((frames, 3), bool)
    own[:, 2] = True                               # the unmatched target segment's own contacts
    got = source_stances(ground, labels, 2, np.array([1, 0, -1]), own)
    assert got[:, 0].tolist() == [True, True, True, False, False, False]
    assert got[:, 1].tolist() == [False, False, False, False, True, False]
    assert got[:, 2].all()


def test_a_stretch_is_exact_in_its_rates_and_continuous_across_its_joints():
    """skeleton.Stretch: the COM velocities of rates are the exact time derivative of pose's COMs with
    strains among the variables; inside a group the parent carries each joint (stretched) where the
    child turns about it, and with unchanged rotations a group's segments share one map (one
    affine field over the leg); zero strains are the model without a stretch, to the bit."""
    from usd_retarget.models.skeleton import Skeleton, pose, rates, stretch_of, stretched_joints

    rng = np.random.default_rng(0)
    skel = Skeleton.from_parents([-1, 0, 1, 2, 0, 4], rng.normal(size=(5, 3)))
    coms = rng.normal(size=(6, 3))
    stretch = stretch_of(skel, coms, [1, 4], origins=rng.normal(size=(2, 3)))
    assert stretch.count == 2 and stretch.slot.tolist() == [-1, 0, 0, 0, 1, 1]
    with pytest.raises(ValueError, match="overlap"):
        stretch_of(skel, coms, [1, 2])
    f, n = 5, 6 + 3 * 5 + 2
    q, q_dot = 0.3 * rng.normal(size=(f, n)), rng.normal(size=(f, n))
    at = pose(skel, coms[0], coms, q, stretch)
    vel, _ = rates(skel, coms[0], q, q_dot, at, stretch)
    h = 1e-6
    fd = (pose(skel, coms[0], coms, q + h * q_dot, stretch)[2] - pose(skel, coms[0], coms, q - h * q_dot, stretch)[2]) / (2 * h)
    assert np.abs(fd - vel).max() <= 1e-8 * np.abs(vel).max()
    rot, trans, lin, off = at[0], at[1], at[5], at[6]
    x = stretched_joints(skel, stretch, q[:, 21:], f)
    for j, (p, c) in enumerate(zip(skel.joint_parent, skel.joint_child)):
        if stretch.slot[p] >= 0:
            carried = np.einsum("fik,k->fi", lin[:, p], skel.joints[j]) + off[:, p]
            np.testing.assert_allclose(carried, np.einsum("fik,fk->fi", rot[:, c], x[:, j]) + trans[:, c], atol=1e-12)
    still = q.copy()
    still[:, 6:21] = 0.0                                                    # joints as in the reference
    a = pose(skel, coms[0], coms, still, stretch)
    for s in (2, 3):
        np.testing.assert_allclose(a[5][:, s], a[5][:, 1], atol=1e-12)
        np.testing.assert_allclose(a[6][:, s], a[6][:, 1], atol=1e-12)
    assert not np.allclose(a[5][:, 1], a[0][:, 1])                          # and it does stretch
    zero = q.copy()
    zero[:, 21:] = 0.0
    with_zero, without = pose(skel, coms[0], coms, zero, stretch), pose(skel, coms[0], coms, zero[:, :21])
    assert np.array_equal(with_zero[2], without[2]) and np.array_equal(with_zero[5], without[0])


@pytest.mark.parametrize("periodic", [True, False])
def test_strain_columns_jacobian_matches_central_differences(periodic):
    """With a stretch, the strains are columns of the program (after the joints'), within
    ±max_stretch of the input's, and the Jacobian still matches the residuals."""
    problem, _, _ = _chain_contacts(("penetration", "skate"), periodic=periodic, stretch=True, max_stretch=0.05)
    jn = problem.skeleton.joint_count
    assert problem.q0.shape[1] == 6 + 3 * jn + 1 and np.all(problem.q0[:, -1] == 0.0)
    c0 = problem.basis.coefficients(problem.q0)
    np.testing.assert_allclose(problem.upper[:, -1] - c0[:, -1], 0.05)
    np.testing.assert_allclose(c0[:, -1] - problem.lower[:, -1], 0.05)
    x = c0.ravel()
    _assert_jacobian_matches(problem, x + np.random.default_rng(1).normal(scale=0.02, size=x.size))


def test_a_stretched_solve_holds_its_bounds_and_rows():
    """The chain's limb may change length: the solve holds the strains within their bound and the
    ground's rows as without the stretch, and the result's maps are its strains' (linear, offsets)."""
    from usd_retarget.models import articulated_ground as ag

    problem, points, height = _chain_contacts(periodic=False, push=0.5, stretch=True, max_stretch=0.03)
    res = art.solve(problem, max_iter=100)
    assert res.success, res.message
    strains = res.strains
    assert strains.shape == (problem.frames, 1) and np.abs(strains).max() <= 0.03 + 1e-9
    assert np.abs(strains).max() > 1e-4                                     # it was used
    assert res.raw.violations["penetration"] <= ag.HELD_TOLERANCE
    assert not np.allclose(res.linear, res.rotations)
    after = ag.positions(problem.contacts, res.linear, res.offsets, np.arange(problem.frames))[..., 1]
    assert (after >= np.minimum(points[:, problem.contacts.vertices, 1], height) - ag.HELD_TOLERANCE).all()


def test_max_stretch_needs_contacts():
    from usd_retarget import pipeline
    from usd_retarget.errors import OptionError

    with pytest.raises(OptionError, match="--max-stretch needs --contacts"):
        pipeline.RetargetOptions(model="articulated", max_stretch=0.02)
    with pytest.raises(OptionError, match="does not use --max-stretch"):
        pipeline.RetargetOptions(model="com", max_stretch=0.02)
    assert pipeline.RetargetOptions(model="articulated", contacts="stance", max_stretch=0.02).max_stretch == 0.02


def test_strain_bounds_keep_the_edges_within_the_budget():
    """edge_bounds.strain_bounds: a leg strained to its bound in every frame changes the skinned
    mesh's edges by the budget (first order, tight: the worst edge reaches it), twice the bound by
    about twice; the cap applies when it is the smaller."""
    from usd_retarget.geometry.deformation import blend_weights, edge_change_figures, skin
    from usd_retarget.models.edge_bounds import strain_bounds
    from usd_retarget.models.skeleton import pose

    problem, (points, tri, labels, rot, trans) = chain_problem()
    skel, q0, f = problem.skeleton, problem.q0, problem.frames
    stretch = _tip_leg(problem)
    weights = blend_weights(tri, labels, 4, points=points[0], width=0.1)
    zero = np.zeros((f, 3))
    args = (skel, stretch, problem.pivot, problem.reference_coms, q0, points, weights, tri, (rot, trans), zero)
    budget = 0.02
    bound = strain_bounds(*args, budget, 1.0)
    assert bound.shape == (1,) and 0 < bound[0] < 1.0
    assert strain_bounds(*args, budget, 1e-4)[0] == 1e-4

    def worst(strain):
        q = np.concatenate([q0, np.full((f, 1), strain)], axis=1)
        at = pose(skel, problem.pivot, problem.reference_coms, q, stretch)
        return edge_change_figures(points, skin(points, weights, (rot, trans), (at[5], at[6]), zero, zero), tri)[0]

    assert budget * 0.9 <= worst(bound[0]) <= budget * 1.05
    assert worst(-bound[0]) <= budget * 1.05
    assert worst(2 * bound[0]) > 1.8 * budget

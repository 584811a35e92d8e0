"""The articulated model: joint rotations over the segments' tree as the variables, with angular momentum and joint limits."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry.mesh import MeshAnimation, body_height_m
from ..segmentation.partition import Segmentation
from ..solvers.backends import methods_for
from .base import Model, Solution, angular_goal_scale, rms_norm


class ArticulatedModel(Model):
    name = "articulated"
    methods = methods_for("nonlinear")
    options = ("angular_weight", "joint_limits", "max_joint_change", "max_edge_change", "seam_weight",
               "blend_width", "contacts", "joints", "ballistic", "ballistic_weight", "float_weight", "max_stretch",
               "plant")

    def solve(self, shot, options, body) -> Solution:
        run = _articulated(shot.source, shot.target, shot.source_analysis, shot.initial, shot.source_segments,
                           shot.target_segments, shot.target_to_source, shot.weights, shot.plan, shot.goal, options,
                           ground=shot.ground, new_travel=shot.new_travel, source_ground=shot.source_ground,
                           retime=shot.retime)
        return Solution(shot.goal, _articulated_optimum(shot.goal, run), variables=run.problem.size, state=run)

    def carry(self, shot, solution, body, options):
        target, ini = shot.target, shot.initial
        moved, planting = _articulated_mesh(target, solution.state, body.vertex_labels, body.closed, ini,
                                            solution.result.x + shot.new_travel[:, None, :],
                                            shot.plan.target.offset(), shot.new_travel, body.measure)
        solution.measured["planting"] = planting
        solution.measured["angular_momentum"] = _solid_L(target, solution.state.target_surface,   # on the mesh
                                                         bool(ini.curves.periodic), moved.points)  # as written
        return moved

    def report(self, shot, solution, moved) -> dict:
        blocks = _articulated_report(solution.state, solution.measured["angular_momentum"],
                                     shot.target_segments.names)
        blocks["constraints"] = {"max_joint_limit_violation": blocks.pop("max_joint_limit_violation")}
        contacts = solution.state.problem.contacts
        if solution.state.contacts_note:
            blocks["contacts"] = {"points": 0, "constraints": [], "terms": [], "note": solution.state.contacts_note}
        if contacts is not None:
            from .articulated_ground import HELD_TOLERANCE

            raw = solution.state.result.raw
            rows = [k for k in contacts.kinds if k not in ("skate", "float")]
            names = shot.target_segments.names
            blocks["contacts"] = {
                "points": contacts.count,
                "segments": sorted({names[i] for i in contacts.segments[:, 0]}),
                "constraints": rows, "terms": [k for k in contacts.kinds if k in ("skate", "float")]
                + (["ballistic"] if "ballistic" in raw.terms else []),
                "tolerance_m": HELD_TOLERANCE, "lift_m": float(contacts.lift),
                "violations_m": {k: raw.violations[k] for k in rows},
                "skate_term": raw.terms.get("skate"), "ballistic_term": raw.terms.get("ballistic"),
                "float_term": raw.terms.get("float"),
                "flight_steps": int(np.sum(solution.state.problem.flight)) if solution.state.problem.flight is not None
                else 0}
            st = solution.state.stances
            if st is not None:
                blocks["contacts"]["stance_from_source"] = {
                    names[k]: "".join("#" if c else "." for c in st[:, k]) for k in range(st.shape[1]) if st[:, k].any()}
            blocks["ground"] = {"enforced": [k for k in rows if k in raw.enforced]}
            planted = solution.measured.get("planting")
            if planted is not None:
                plan = solution.state.planting
                blocks["contacts"]["planting"] = {
                    "cap_m": float(plan.cap), "offset_m": planted.offset,
                    "legs": {n[0]: {"segments": n, "vertices": int(v.size),
                                    "max_correction_m": float(np.abs(planted.corrections[:, k]).max(initial=0.0))}
                             for k, (v, n) in enumerate(zip(plan.legs, plan.names))},
                    "frames_solved": planted.frames_solved, "max_field_strain": planted.max_strain,
                    "edge_budget": float(plan.budget), "frames_limited": list(planted.limited),
                    "rule": "after the solve: every leg on or above the ground and each stance frame's lowest leg at "
                            "most cap_m above it, by a vertical field over the legs' vertices (ground.planting); "
                            "the body COM held frame by frame, the one constant offset_m aside; a leg whose displacement "
                            "would take an edge's change against the input past edge_budget (--max-edge-change, to "
                            "first order) planted only that far (frames_limited)"}
        return blocks

    def rig_joints(self, shot, solution):
        """Its own skinning weights and joint tree."""
        skel = solution.state.problem.skeleton
        return solution.state.weights, np.asarray(skel.parents), np.asarray(skel.order)

    def write(self, layer, shot, solution, report) -> None:
        from ..usd.layers import write_skeleton_layer

        report["skeleton"]["usd"] = write_skeleton_layer(layer, shot.target, shot.target_segments, solution.state,
                                                         shot.new_travel, solution.measured["angular_momentum"])


@dataclass(frozen=True)
class PlantPlan:
    """What --plant asks of the carry (ground.planting.plant): legs, K vertex index arrays; names,
    each leg's segments, top first; floor m, the ground's height; stance (F,) bool, the frames not
    in flight; cap m; budget, the edge change the planted mesh may take against the input."""

    legs: list
    names: list
    floor: float
    stance: np.ndarray
    cap: float
    budget: float


@dataclass(frozen=True)
class ArticulatedRun:
    """What the articulated model adds to a run: its problem, the initial and optimised transforms,
    the solve, and the figures of the report's `skeleton` and `angular_momentum` blocks."""

    problem: object
    before: tuple
    result: object
    source_L: np.ndarray
    target_L: np.ndarray
    weights: object                       # (V, S) sparse blend weights the mesh is skinned with
    change_bounds: np.ndarray             # (J,) rad: each joint's bound (articulated.joint_change_bounds)
    freedoms: tuple = ()                  # joints.JointFreedom per joint, fitted from both motions
    contacts_note: str | None = None      # why --contacts added no rows (None: it did, or was not asked)
    stances: np.ndarray | None = None     # (F, S) the stance frames the contacts follow (the source's, carried)
    target_surface: tuple | None = None   # _solid_surface of the target: the angular figures before and after
    stretch_note: str | None = None       # why --max-stretch stretched no leg (None: it did, or was not asked)
    planting: PlantPlan | None = None     # --plant: what the carry plants


def _segment_fits(anim: MeshAnimation, seg: Segmentation):
    """Each segment's rigid fit from the first frame (rigid.RigidFits, metres) and the vertex labels."""
    from ..geometry.rigid import fit_groups, vertex_labels_from_triangles

    vlab = vertex_labels_from_triangles(anim.triangles, seg.triangle_labels, anim.vertex_count)
    return fit_groups(anim.frame_m(0), anim.points_m, vlab, groups=seg.count, residuals=False), vlab


def _articulated(source, target, src, ini, src_seg, tgt_seg, target_to_source, weights, plan, problem,
                 o, ground=None, new_travel=None, source_ground=None, retime=None) -> ArticulatedRun:
    """The articulated model's problem on the run's goals (articulated module docstring), with the
    target's ground as inequality rows when the run has it (articulated_ground), solved."""
    from ..models import articulated as art
    from ..motion.splines import SplineBasis
    from ..geometry.deformation import blend_weights
    from ..models.skeleton import _lift, _log, forward, joint_positions, skeleton_from_segments, stretch_of

    from ..errors import OptionError

    if source.frame_count != target.frame_count:
        raise OptionError(f"--model articulated needs the same frame count in the source ({source.frame_count}, "
                          f"{source.stage_path}) and the target ({target.frame_count})", target.stage_path,
                          target.prim_path)
    fits_t, vlab = _segment_fits(target, tgt_seg)
    rot_t, trans_t = fits_t.rotations, fits_t.translations
    rot_s = _segment_fits(source, src_seg)[0].rotations
    skel = skeleton_from_segments(target.points_m, vlab, tgt_seg.adjacency, ini.mass.masses,
                                  triangles=target.triangles, names=tgt_seg.names, fits=fits_t)
    path = plan.target.offset()                                              # (F, 3) m since frame 0
    reference = ini.curves.com[0] - path[0]
    pivot = reference[skel.root]
    periodic = bool(ini.curves.periodic)
    q0 = art.initial_variables(skel, rot_t, trans_t - path[:, None, :], pivot, periodic)
    basis_t = SplineBasis.of(target.seconds, periodic)
    target_surface = _solid_surface(target, ini)
    source_L = _solid_L(source, _solid_surface(source, src), bool(src.curves.periodic))
    target_L = _solid_L(target, target_surface, periodic)
    h_t = body_height_m(target)
    scale = angular_goal_scale(src, ini, body_height_m(source), h_t, retime)
    relative = np.full((source.frame_count, skel.joint_count, 3), np.nan)
    ms_p, ms_c = target_to_source[skel.joint_parent], target_to_source[skel.joint_child]
    both = (ms_p >= 0) & (ms_c >= 0) & (ms_p != ms_c)
    if both.any():
        rel = np.swapaxes(rot_s[:, ms_p[both]], -1, -2) @ rot_s[:, ms_c[both]]
        relative[:, both] = _lift(_log(rel), bool(src.curves.periodic), np.zeros((int(both.sum()), 3)))[0]
    lower, upper = art.joint_limits(q0, relative)
    from .joints import joint_freedoms

    freedoms = tuple(joint_freedoms(q0[:, 6:].reshape(q0.shape[0], -1, 3), relative))
    seams = _seam_points(target, tgt_seg, vlab)
    if o.joint_limits:
        lower, upper = art.read_joint_limits(o.joint_limits, skel.names, lower, upper)
    p_mesh = problem.masses[None, :, None] * problem.operator.derivative(problem.x0)
    f = q0.shape[0]
    before = forward(skel, q0[:, :3], q0[:, 3:6], q0[:, 6:].reshape(f, -1, 3), pivot)
    blend = blend_weights(target.triangles, vlab, skel.segment_count, points=target.frame_m(0),
                          width=o.blend_width * h_t)
    change = o.max_joint_change
    if np.isfinite(o.max_edge_change):
        joints = joint_positions(skel, *before) + path[:, None, :]
        change = art.joint_change_bounds(art.edge_sensitivity(skel, target.points_m, blend, target.triangles, joints),
                                         skel.joint_count, o.max_edge_change, o.max_joint_change)
    contacts, flight, note, stances = None, None, None, None
    if o.contacts != "none":                      # RetargetOptions has checked that the run has the ground
        from .articulated_ground import select_contacts, source_stances

        if source_ground is not None:
            from ..geometry.rigid import vertex_labels_from_triangles

            src_lab = vertex_labels_from_triangles(source.triangles, src_seg.triangle_labels, source.vertex_count)
            stances = source_stances(source_ground, src_lab, src_seg.count, target_to_source, ground.contact)
        contacts = select_contacts(ground, target.points_m, blend, before, path,
                                   path if new_travel is None else new_travel, plan.target.velocity, basis_t,
                                   meters_per_unit=target.meters_per_unit, skate=o.contacts == "stance",
                                   masses=ini.mass.masses, stance_segments=stances, float_weight=o.float_weight)
        if contacts is None:
            import warnings

            note = f"--contacts {o.contacts}: no segment of the target touches the ground, so no contact rows"
            warnings.warn(f"{target.stage_path}: {target.prim_path}: {note}", stacklevel=2)
        if o.ballistic and ground.flight.any():
            nxt = basis_t.next_frames()
            flight = ground.flight & ground.flight[nxt] & (nxt != np.arange(f))
    stretch, stretch_note, max_stretch = None, None, o.max_stretch
    if contacts is not None and o.max_stretch > 0:
        tops, ends = _legs(skel, contacts.segments[:, 0], reference)
        if tops.size:
            stretch = stretch_of(skel, reference, tops, ends, _boundary_centres(skel, seams)[tops])
            from .edge_bounds import strain_bounds

            max_stretch = strain_bounds(skel, stretch, pivot, reference, q0, target.points_m, blend,
                                        target.triangles, before, path, o.max_edge_change, o.max_stretch)
        else:
            import warnings

            stretch_note = (f"--max-stretch {o.max_stretch:g}: no segment in contact ends a limb (a chain of single "
                    "children), so no leg may stretch")
            warnings.warn(f"{target.stage_path}: {target.prim_path}: {stretch_note}", stacklevel=2)
    a_problem = art.build(skel, pivot, reference, basis_t, q0, ini.mass.masses, ini.mass.inertia, problem.p_goal,
                          problem.P_goal, source_L * scale, p_mesh, target_L, c=problem.c, weights=problem.weights,
                          regulariser=problem.regulariser, height=h_t, angular_weight=o.angular_weight,
                          limits=(lower, upper), max_joint_change=change, seams=seams,
                          seam_weight=o.seam_weight, contacts=contacts,
                          axes=None if o.joints == "ball" else [j.axes[:j.dof].T for j in freedoms],
                          flight=flight, ballistic_weight=o.ballistic_weight,
                          gravity=-9.80665 * np.eye(3)[target.up_index], stretch=stretch,
                          max_stretch=max_stretch)
    result = art.solve(a_problem)
    planting = None
    if contacts is not None and o.plant is not None:
        legs, names = _leg_vertices(skel, _legs(skel, contacts.segments[:, 0], reference)[0], vlab, tgt_seg.names)
        planting = PlantPlan(legs, names, ground.height * target.meters_per_unit, ~np.asarray(ground.flight, bool),
                             o.plant, o.max_edge_change)
    return ArticulatedRun(a_problem, before, result, source_L * scale, target_L, blend,
                          np.broadcast_to(np.asarray(change, np.float64), (skel.joint_count,)).copy(), freedoms, note,
                          stances if contacts is not None else None, target_surface, stretch_note, planting)


def _leg_vertices(skel, tops, vlab, names) -> tuple[list, list]:
    """Each leg's vertices (the segments of the chain under each of _legs' tops, with the foot's
    own children) and its segments' names, top first."""
    legs, leg_names = [], []
    for t in tops:                                                       # a loop over legs
        chain, s = [int(t)], int(t)
        while True:
            below = np.flatnonzero(skel.parents == s)
            if below.size != 1:
                chain += [int(b) for b in below]
                break
            s = int(below[0])
            chain.append(s)
        legs.append(np.flatnonzero(np.isin(vlab, chain)))
        leg_names.append([str(names[i]) for i in chain])
    return legs, leg_names


def _boundary_centres(skel, seams) -> np.ndarray:
    """(S, 3) m, in the first frame as the joints: the centre of each segment's boundary with its parent (the
    first of _seam_points' points for the pair), its joint where they share no seam points."""
    pairs, points = seams
    out = np.zeros((skel.segment_count, 3))
    out[skel.joint_child] = skel.joints
    key = {(int(a), int(b)): i for i, (a, b) in reversed(list(enumerate(np.sort(pairs, axis=1))))}  # first row of a pair
    for j, (p, c) in enumerate(zip(skel.joint_parent, skel.joint_child)):
        i = key.get((min(p, c), max(p, c)))
        if i is not None:
            out[c] = points[i]
    return out


def _legs(skel, contact_segments, reference_coms) -> tuple[np.ndarray, np.ndarray]:
    """The legs: from each segment in contact, up its chain of single children (a limb: foot, lower,
    upper) to the segment whose parent branches or is the root (tops (K,)), and the mean reference
    COM of the contact segments of each (ends (K, 3) m), the way its length runs (articulated
    build's stretch). Contact segments on a branch that has other branches below are left out."""
    children = np.bincount(skel.joint_parent, minlength=skel.segment_count)
    feet = np.unique(np.asarray(contact_segments, np.int64))
    feet = feet[(feet != skel.root) & (children[feet] <= 1)]
    top = feet.copy()
    while True:                                                          # up a level at a time
        p = skel.parents[top]
        up = (p != skel.root) & (children[np.maximum(p, 0)] == 1)
        if not up.any():
            break
        top = np.where(up, p, top)
    tops = np.unique(top)
    ends = np.array([reference_coms[feet[top == t]].mean(axis=0) for t in tops]).reshape(-1, 3)
    return tops, ends


#: _solid_L decimates the surface (com.analysis_surface) only for clips this long: pymeshlab's
#: collapse of 269 488 triangles takes about 8.5 s, a full pass 0.06 s a frame against 0.01 s
DECIMATE_FRAMES = 150


def _solid_surface(anim: MeshAnimation, analysis) -> tuple:
    """(vertices (k,) into the mesh, triangles (T, 3) into them, density kg/m³) for _solid_L: the
    closed surface of the mass step, decimated to at most com.ANALYSIS_FACES triangles of its own
    vertices (com.analysis_surface, as the COM model's angular figures) when the clip is long enough
    for that to save time (DECIMATE_FRAMES; at 134 782 vertices × 480 frames a run's three full
    passes took about 70 s, and the decimated L differs by 3e-6 of its RMS there), else whole; at
    the density that gives it the analysis's mass."""
    from ..geometry.com import ANALYSIS_FACES, analysis_solid, body_triangles

    closed = body_triangles(anim.triangles, analysis.mass.exact, anim.vertex_count)
    return analysis_solid(anim.frame_m(0), closed, analysis.mass.total_mass,
                          decimate=len(closed) > ANALYSIS_FACES and anim.frame_count >= DECIMATE_FRAMES)


def _solid_L(anim: MeshAnimation, surface: tuple, periodic: bool, points: np.ndarray | None = None) -> np.ndarray:
    """The angular momentum about the COM (F, 3) kg·m²/s of a body's solid (com.solid_angular_momentum)
    on its _solid_surface. points: (F, V, 3) m, default the animation's own."""
    from ..geometry.com import solid_angular_momentum

    keep, tri, density = surface
    p = np.asarray(anim.points_m if points is None else points)
    return solid_angular_momentum(p[:, keep] if keep.size < p.shape[1] else p, tri, anim.seconds, periodic,
                                  density=density)


def _articulated_mesh(target, run: ArticulatedRun, vlab, closed, ini, goal_com, path_before, path_after,
                      measure):
    """The target mesh moved by the articulated optimum (articulated.skin, every segment rigid inside,
    blended across its boundary), translated per frame onto the goal's body COM, and measured."""
    from ..models.articulated import skin
    from ..geometry.com import body_moments
    from ..geometry.deformation import CarriedDeformation

    p = target.points_m
    m = ini.mass.masses
    res = run.result
    moved = skin(p, run.weights, run.before, (res.linear, res.offsets), path_before, path_after)
    goal_body = np.einsum("s,fsi->fi", m / m.sum(), goal_com)
    moved += (goal_body - body_moments(moved, closed)[1])[:, None, :]
    planting = None
    if run.planting is not None:                     # --plant: the feet by the legs, the body COM held
        from ..ground.planting import plant

        plan = run.planting
        moved, planting = plant(moved, closed, target.triangles, plan.legs, target.up_index, plan.floor, plan.stance,
                                plan.cap, budget=plan.budget, in_place=True, reference=p)
        lift = planting.offset * np.eye(3)[target.up_index]          # a constant: no momentum
        goal_body, goal_com = goal_body + lift, goal_com + lift
    measured = measure(moved)
    return CarriedDeformation(moved, measured, 0, np.linalg.norm(goal_body - measured.body_com, axis=-1),
                              np.linalg.norm(goal_com - measured.com, axis=-1)), planting


def _seam_points(anim: MeshAnimation, seg: Segmentation, vlab):
    """Points along every shared boundary: (pairs (P', 2), points (P', 3) m, first frame). For each
    adjacent segment pair, the vertices on triangles that have vertices of both: their mean and
    the two ends of the boundary along each of its principal axes (7 points), so that a seam can
    neither open nor turn about one point."""
    from ..models.skeleton import boundary_vertices

    pairs = np.asarray(seg.adjacency, dtype=np.int64).reshape(-1, 2)
    ref = anim.frame_m(0)
    out_pairs, out_points = [], []
    for (a, b), v in zip(pairs, boundary_vertices(pairs, vlab, anim.triangles)):   # a loop over segment pairs
        pts = ref[v] if v.size else 0.5 * (ref[vlab == a].mean(axis=0) + ref[vlab == b].mean(axis=0))[None]
        centre = pts.mean(axis=0)
        _, _, axes = np.linalg.svd(pts - centre, full_matrices=False)
        along = (pts - centre) @ axes.T                                      # (n, ≤3)
        ends = pts[np.unique(np.r_[along.argmin(axis=0), along.argmax(axis=0)])]
        chosen = np.vstack([centre[None], ends])
        out_points.append(chosen)
        out_pairs.append(np.repeat([[a, b]], len(chosen), axis=0))
    if not out_pairs:
        return np.zeros((0, 2), np.int64), np.zeros((0, 3))
    return np.concatenate(out_pairs), np.concatenate(out_points)


def _articulated_optimum(problem, run: ArticulatedRun):
    """The articulated solve as the COM model's OptimisationResult: x = the initial COMs plus the
    model's change, so every COM-model figure (J, violations, momenta) reads it the same way."""
    from ..solvers.backends import OptimisationResult

    res = run.result
    x = problem.x0 + res.com
    lv, sv, ov = problem.violations(x)
    return OptimisationResult(x=x, success=res.success, message=res.message, nit=res.nit, nfev=res.nfev,
                              fun=problem.J(x), initial_fun=problem.J(problem.x0), max_length_violation=lv,
                              max_speed_violation=sv, max_offset_violation=ov, method="lm", outer=1,
                              raw=res.raw, timings=res.timings,
                              violations={"joint_limits": float(res.max_joint_limit_violation)},
                              enforced=tuple(res.raw.enforced))              # the backend's own accounting


def _articulated_report(run: ArticulatedRun, after_L: np.ndarray, names) -> dict:
    """The report's `skeleton`, `angular_momentum` and joint-limit figures of an articulated run."""
    p, res = run.problem, run.result
    skel = p.skeleton
    goal = run.source_L

    from ..models.articulated import bone_lengths

    bones = bone_lengths(skel, res.linear, res.offsets, p.reference_coms)
    strains = {}
    if p.stretch is not None:
        strains = {names[s]: float(np.max(np.abs(res.strains[:, k]), initial=0.0))
                   for k, s in enumerate(p.stretch.segments.tolist())}
    return {
        "skeleton": {"root": names[skel.root], "joints": list(skel.names),
                     "fit_residuals": {n: float(r) for n, r in zip(skel.names, skel.fit_residuals)},
                     "max_bone_length_change": float(np.max(np.abs(bones / bones[:1] - 1.0), initial=0.0)),
                     "joint_change_bounds": {n: float(b) for n, b in zip(skel.names, run.change_bounds)},
                     "joint_freedoms": {n: f.summary() for n, f in zip(skel.names, run.freedoms)},
                     "max_strain": strains,
                     "stretch_bounds": {} if p.stretch is None else {
                         names[s]: float(b) for s, b in zip(p.stretch.segments.tolist(), np.max(
                             p.upper[:, 6 + 3 * skel.joint_count:] - p.basis.coefficients(p.q0)[:, 6 + 3 * skel.joint_count:],
                             axis=0))},
                     **({"stretch_note": run.stretch_note} if run.stretch_note else {})},
        "angular_momentum": {"units": "kg*m^2/s", "goal_rms": rms_norm(goal),
                             "before": {"total_rms": rms_norm(run.target_L - goal)},
                             "after": {"total_rms": rms_norm(after_L - goal)},
                             "weight": p.angular_weight},
        "max_joint_limit_violation": float(res.max_joint_limit_violation),
    }

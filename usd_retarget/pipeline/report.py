"""The figures of a stage or a run: segments, masses, the ground, momentum errors, motion, and the run's plots."""

from __future__ import annotations

import numpy as np

from ..geometry.mesh import MeshAnimation
from ..segmentation.partition import Segmentation
from ..models.base import Analysis
from .options import RetargetOptions


def segment_summary(seg: Segmentation) -> dict:
    """Report figures of a segmentation."""
    return {
        "count": int(seg.count),
        "method": seg.method,
        "selection": seg.selection,
        "names": list(seg.names),
        "faces_per_segment": {n: int(c) for n, c in zip(seg.names, seg.face_counts)},
        "frames_used": [int(f) for f in seg.frames_used],     # empty: the method saw every frame
        "rigid_fit_residual": float(seg.rigid_residual),
        "rigid_fit_residual_percent": 100.0 * float(seg.rigid_residual),
        "segment_residuals": {n: float(r) for n, r in zip(seg.names, seg.segment_residuals)},
        "adjacency": [[seg.names[a], seg.names[b]] for a, b in np.asarray(seg.adjacency).reshape(-1, 2)],
    }


def mass_summary(analysis: Analysis) -> dict:
    m, c, seg = analysis.mass, analysis.curves, analysis.segmentation
    ex = m.exact
    speed = c.speed
    return {
        "units": {"mass": "kg", "volume": "m^3", "speed": "m/s"},
        "method": m.method,
        "density": float(m.density),
        "voxel_size": float(m.voxel_size),
        "total_mass": float(m.total_mass),
        "exact_volume": float(ex.volume),
        "voxel_volume": float(m.voxel_volume),
        "voxel_volume_error": float(m.volume_error),
        "mass_sum_error": float(abs(m.masses.sum() - m.total_mass) / max(m.total_mass, 1e-300)),
        "surface": {"closed": bool(ex.closed), "boundary_edges": int(ex.boundary_edges),
                    "nonmanifold_edges": int(ex.nonmanifold_edges), "holes": int(ex.holes),
                    "holes_closed_for_volume": bool(ex.holes_closed), "notes": list(ex.messages)},
        "segments": {n: {"mass": float(m.masses[k]), "volume": float(m.volumes[k]),
                         "voxel_count": int(m.voxel_counts[k]),
                         "com_speed_range": [float(speed[:, k].min()), float(speed[:, k].max())]}
                     for k, n in enumerate(seg.names)},
        "com_speed_range": [float(speed.min()), float(speed.max())],
        "body_com_speed_range": [float(c.body_speed.min()), float(c.body_speed.max())],
        "periodic": bool(c.periodic),
        "com_method": c.method,
        "closure_max": float(np.linalg.norm(c.closure, axis=-1).max()) if c.closure is not None else 0.0,
    }


def motion_measures(anim: MeshAnimation, points: np.ndarray) -> tuple:
    """(loops, drifting, body COM (F, 3) in the points' units) of points (F, V, 3) on the
    animation's triangles: what the ground figures and the outside figures of one motion both
    take (motion.loops.co_moving_loop, com.body_moments), measured once."""
    from ..geometry.com import body_moments
    from ..motion.loops import co_moving_loop

    loops, drifting = co_moving_loop(points, anim.seconds)
    return loops, drifting, body_moments(points, anim.triangles)[1]


def _ground_motion(anim: MeshAnimation, points: np.ndarray, ground, measures: tuple | None = None) -> dict:
    """Ground figures of one motion against a ground analysis: skate, penetration, stance float
    (m), the body COM's ballistic residual in flight (g) and support_inside (share of frames).
    measures: motion_measures of the points, when already taken."""
    from ..ground.analysis import ballistic_residual, figures, support_inside

    loops, drifting, body_com = motion_measures(anim, points) if measures is None else measures
    out = figures(points, ground, anim.meters_per_unit)
    out["ballistic_residual"] = ballistic_residual(body_com, anim.seconds, ground, periodic=loops,
                                                   meters_per_unit=anim.meters_per_unit, drifting=drifting)
    out["support_inside"] = support_inside(body_com, ground)
    return out


def ground_summary(anim: MeshAnimation, seg: Segmentation, ground, after: np.ndarray | None = None,
                   planting=None, measures: dict | None = None) -> dict:
    """The report's `ground` block: the analysis, and the motion's figures before (and after).
    measures: {"before", "after"} motion_measures already taken."""
    mpu = anim.meters_per_unit
    timeline = {name: "".join("#" if c else "." for c in ground.contact[:, k])
                for k, name in enumerate(seg.names) if ground.contact[:, k].any()}
    out = {
        "units": {"height": "m", "belt_speed": "m/s", "skate": "m per frame", "penetration": "m",
                  "ballistic_residual": "g", "support_inside": "share of frames with 3+ support corners"},
        "height": float(ground.height * mpu),
        "up_axis": "XYZ"[ground.up],
        "belt_velocity": (ground.belt * mpu).tolist(),
        "belt_speed": float(np.linalg.norm(ground.belt) * mpu),
        "contact_frames": ground.contact_frames,
        "flight_frames": ground.flight_frames,
        "flight_time_codes": [float(t) for t in anim.time_codes[ground.flight]],
        "contact_points": int(ground.points.nnz),
        "tolerances": {"height": float(ground.tolerances["height"] * mpu),
                       "speed": float(ground.tolerances["speed"] * mpu),
                       "min_points": ground.tolerances["min_points"]},
        "timeline": timeline,
        "before": _ground_motion(anim, anim.points, ground, (measures or {}).get("before")),
    }
    if after is not None:
        out["after"] = _ground_motion(anim, after, ground, (measures or {}).get("after"))
    if planting is not None:
        v = planting.velocity * mpu
        out["travel_velocity"] = v.tolist()
        out["travel_speed"] = float(np.linalg.norm(v))
    return out


def _rms(a: np.ndarray) -> float:
    """sqrt(mean over frames of the squared norm), for (F, 3) or (F, S, 3) (mean over segments too)."""
    a = np.asarray(a)
    return float(np.sqrt(np.mean(np.sum(a ** 2, axis=-1))))


def momentum_errors(goal_total, goal_segment, total, segment) -> dict:
    """RMS over frames of the momentum difference from the goal, absolute (kg·m/s) and relative."""
    t_rms, s_rms = _rms(goal_total - total), _rms(goal_segment - segment)
    return {"total_rms": t_rms, "segment_rms": s_rms,
            "total_relative": t_rms / max(_rms(goal_total), 1e-300),
            "segment_relative": s_rms / max(_rms(goal_segment), 1e-300)}


def motion_figures(curves, height_m: float) -> dict:
    """Movement amplitude and COM speeds of an animation (the paper's observation)."""
    com = curves.com
    amplitude = np.linalg.norm(com.max(axis=0) - com.min(axis=0), axis=-1)     # (S,) m
    speed = curves.speed
    return {"mean_com_speed": float(speed.mean()), "max_com_speed": float(speed.max()),
            "body_com_speed_mean": float(curves.body_speed.mean()),
            "amplitude_mean": float(amplitude.mean()),
            "amplitude_relative_to_height": float(amplitude.mean() / max(height_m, 1e-300)),
            "speed_relative_to_height": float(speed.mean() / max(height_m, 1e-300))}


#: the re-measured momentum error and the optimiser's may differ by this fraction
AGREEMENT = 0.05


def _agreement(after: dict, optimiser: dict, goal_rms: float) -> dict:
    """Whether the written mesh's momentum errors agree with the optimiser's within AGREEMENT.

    Each of total_rms and segment_rms: after − optimiser ≤ AGREEMENT × max(optimiser, 1 % of
    the goal's RMS momentum) (the floor keeps a near-zero optimum from demanding agreement to
    rounding). A written mesh better than the optimiser's figure is not refused (issue 25: where
    the mesh and the model disagree, a result better on the mesh is kept); the figure given is
    |after − optimiser| over that reference either way."""
    out = {"tolerance": AGREEMENT}
    ok = True
    for name in ("total_rms", "segment_rms"):
        ref = max(optimiser[name], 0.01 * goal_rms, 1e-300)
        out[name] = float(abs(after[name] - optimiser[name]) / ref)
        ok &= (after[name] - optimiser[name]) / ref <= AGREEMENT
    out["agree"] = bool(ok)
    return out


def segment_motion_table(names, t2s, src_names, src_curves, ini_curves, after_curves) -> dict:
    """The paper's observation per segment pair: mean COM speed (m/s) and path size (m, the
    diagonal of the COM path's box) of the source segment, the initial and the optimised target."""
    def figures(curves, i):
        com = curves.com[:, i]
        return {"speed": float(curves.speed[:, i].mean()),
                "path": float(np.linalg.norm(com.max(axis=0) - com.min(axis=0)))}

    table = {}
    for i, name in enumerate(names):
        j = int(t2s[i])
        table[name] = {"source_segment": src_names[j] if j >= 0 else None,
                       "source": figures(src_curves, j) if j >= 0 else None,
                       "initial": figures(ini_curves, i), "optimised": figures(after_curves, i)}
    return table


def _about(curves, velocity):
    """(body momentum, segment momenta) about a travel velocity (3,): P − M V, p_i − m_i V."""
    m = curves.masses
    return (curves.body_momentum - m.sum() * velocity[None, :],
            curves.momentum - m[None, :, None] * velocity[None, None, :])


def outside_block(target: MeshAnimation, g, new_points: np.ndarray, measures: dict | None = None) -> dict:
    """The run's `ground.outside` block: ground.outside figures over every vertex near the
    initial target's ground (its height, belt and flight frames), of the initial target mesh and
    of the written one (new_points, stage units), both against that same ground. measures:
    {"before", "after"} motion_measures already taken (the body COM of the solid, in stage units)."""
    from ..geometry.mesh import body_height_m
    from ..ground.outside import TOLERANCE, outside_figures

    mpu = target.meters_per_unit
    height = body_height_m(target)
    measures = measures or {}

    def of(points, points_m, measured):
        loops, drifting, body_com = motion_measures(target, points) if measured is None else measured
        return outside_figures(points_m, target.seconds, g.up, g.height * mpu, g.belt * mpu, height,
                               flight=g.flight, body_com=np.asarray(body_com, np.float64) * mpu,
                               periodic=loops, drifting=drifting, tolerance=TOLERANCE)

    return {"tolerance_m": TOLERANCE * height,
            "ground": {"height_m": float(g.height * mpu), "belt_velocity_m_s": (g.belt * mpu).tolist()},
            "initial": of(target.points, target.points_m, measures.get("before")),
            "after": of(new_points, np.asarray(new_points, dtype=np.float64) * mpu, measures.get("after"))}


def _run_ground_report(target, tgt_seg, g, new_points, problem, opt, o: RetargetOptions) -> dict:
    """The report's `ground` block of a run: the target's ground, its motion's figures before and
    after measured on the written mesh, and each ground constraint's worst normalised violation
    in the optimiser's model (≤ 0: met); `outside`: the figures over every vertex near that
    ground (outside_block). `enforced` names the ground constraints the solver held
    (its own accounting, OptimisationResult.enforced): empty when the model only measures them."""
    measures = {"before": motion_measures(target, target.points), "after": motion_measures(target, new_points)}
    out = ground_summary(target, tgt_seg, g, new_points, measures=measures)
    out["outside"] = outside_block(target, g, new_points, measures)
    ground_names = {c.name for c in problem.extra}
    out["enforced"] = [name for name in opt.enforced if name in ground_names]
    z0, z = (problem.operator.coefficients(x).ravel() for x in (problem.x0, opt.x))
    out["constraints"] = {c.name: float(np.max(c.violation(z), initial=-np.inf)) for c in problem.extra}
    out["terms"] = {t.name: {"before": t.value(z0), "after": t.value(z)} for t in problem.extra_terms}
    out["options"] = {"skate": o.skate, "penetration": o.penetration, "ballistic": o.ballistic,
                      "balance": o.balance, "skate_tolerance": o.skate_tolerance,
                      "ballistic_weight": o.ballistic_weight}
    return out


def write_plots(folder: str, shot, after, new_points, report: dict) -> dict:
    """The run's plots as PNG files in folder; returns {plot: path}. With the target's ground
    also its contact timeline and, when the ground has flight frames, the body COM height against
    free fall in flight; last the paper's observation (viz.plots.motion_summary of the report's
    motion block).
    after: the written mesh's COM curves; new_points: the written points (stage units)."""
    import os

    from ..viz import plots

    target, src, ini = shot.target, shot.source_analysis, shot.initial
    plan, ground, names = shot.plan, shot.ground, shot.target_segments.names
    p_goal, P_goal = shot.goal.p_goal, shot.goal.P_goal
    os.makedirs(folder, exist_ok=True)
    seconds = target.seconds
    before_total, before_seg = _about(ini.curves, plan.target.velocity)
    after_total, after_seg = _about(after, after.travel.velocity)
    err_before = np.linalg.norm(p_goal - before_seg, axis=-1)
    err_after = np.linalg.norm(p_goal - after_seg, axis=-1)
    diff = np.linalg.norm(new_points - target.points, axis=-1).max(axis=1)
    frame = int(np.argmax(diff))
    out = {
        "total_momentum": plots.total_momentum(seconds, P_goal, before_total, after_total,
                                               os.path.join(folder, "total_momentum.png")),
        "segment_momentum_error": plots.segment_momentum_error(seconds, err_before, err_after, names,
                                                               os.path.join(folder, "segment_momentum_error.png")),
        "com_trajectories": plots.com_trajectories(src.curves.com, ini.curves.com, after.com, target.up_index,
                                                   os.path.join(folder, "com_trajectories.png"), names=names,
                                                   source_names=shot.source_segments.names,
                                                   target_to_source=shot.target_to_source,
                                                   travel=(src.curves.travel.path(), ini.curves.travel.path(),
                                                           after.travel.path())),
        "overlay": plots.overlay(target.points[frame], new_points[frame], target.topology.triangles,
                                 target.up_index, os.path.join(folder, "overlay.png"),
                                 title=f"time code {target.time_codes[frame]:g}: initial target (green), "
                                       f"optimised (grey); largest vertex shift "
                                       f"{diff[frame] * target.meters_per_unit:.4f} m"),
    }
    if ground is not None:
        out["contact_timeline"] = plots.contact_timeline(target.time_codes, ground.contact, names, ground.flight,
                                                         os.path.join(folder, "contact_timeline.png"),
                                                         title="Contact timeline of the target")
        if np.asarray(ground.flight, dtype=bool).any():  # without a flight there is no free fall to draw
            out["flight_height"] = plots.flight_height(seconds, ini.curves.body_com, after.body_com, ground.flight,
                                                       target.up_index, os.path.join(folder, "flight_height.png"))
    out["motion"] = plots.motion_summary(report["motion"], os.path.join(folder, "motion.png"))
    return out


def run_report(shot, solution, moved, new_points, edge: tuple, o: RetargetOptions, transfer_report) -> dict:
    """The report of a run: inputs, segments, masses, the objective, travel, momentum (measured on
    the written mesh, beside the optimiser's), constraints, the deformation, motion, the ground.

    moved: the carried deformation (its measured curves and COM errors); new_points: the written
    points (stage units); edge: (max, p99) relative edge change."""
    from ..geometry.mesh import body_height_m

    source, target, src, ini = shot.source, shot.target, shot.source_analysis, shot.initial
    problem, opt = solution.problem, solution.result
    src_seg, tgt_seg, t2s = shot.source_segments, shot.target_segments, shot.target_to_source
    after = moved.measured
    height = body_height_m(target)
    before_err = momentum_errors(problem.P_goal, problem.p_goal, *_about(ini.curves, shot.plan.target.velocity))
    after_err = momentum_errors(problem.P_goal, problem.p_goal, *_about(after, after.travel.velocity))
    opt_err = momentum_errors(problem.P_goal, problem.p_goal, *reversed(problem.momenta(opt.x)))
    return {
        "source": {"stage": source.stage_path, "prim": source.prim_path},
        "target": {"stage": target.stage_path, "prim": target.prim_path},
        "output": None,
        "frames": target.frame_count,
        "periodic": bool(ini.curves.periodic),
        "options": o.stamp(),
        "segments": {"count": tgt_seg.count, "source_count": src_seg.count,
                     "target": segment_summary(tgt_seg), "source": segment_summary(src_seg),
                     "pairing": shot.pairing,
                     "match": {tgt_seg.names[i]: (src_seg.names[j] if j >= 0 else None) for i, j in enumerate(t2s)},
                     "pair_distance": shot.pair_distance,
                     "match_rule": shot.match.rule},
        "mass": {"units": "kg", "source_total": float(src.mass.total_mass),
                 "target_total": float(ini.mass.total_mass),
                 "ratio": float(ini.mass.total_mass / src.mass.total_mass),
                 "source": mass_summary(src), "target": mass_summary(ini),
                 "weights": {n: float(w) for n, w in zip(tgt_seg.names, problem.weights)}},
        "objective": {"initial": float(opt.initial_fun), "final": float(opt.fun), "iterations": int(opt.nit),
                      "success": bool(opt.success), "message": str(opt.message), "method": opt.method,
                      "c": o.c, "goal": o.goal, "variables": int(solution.variables),
                      "solve_seconds": float(opt.timings.get("solve", float("nan")))},
        "travel": shot.plan.summary(after.travel.velocity),
        "momentum": {"units": "kg*m/s", "measured_by": o.com, "about": "the travel path of each body",
                     "before": before_err, "after": after_err, "optimiser": opt_err,
                     "agreement": _agreement(after_err, opt_err, _rms(problem.P_goal))},
        "constraints": {"epsilon": o.epsilon, "offset_bound": o.offset,
                        "enforced": list(opt.enforced), "violations": dict(opt.violations),
                        "max_length_violation": float(opt.max_length_violation),
                        "max_speed_violation": float(opt.max_speed_violation),
                        "max_offset_violation": float(opt.max_offset_violation),
                        "speed_bounds": {n: [float(a), float(b)] for n, a, b in
                                         zip(tgt_seg.names, problem.v_min, problem.v_max)}},
        "deformation": {"method": o.deform, "max_edge_change": float(edge[0]),
                        "edge_change_p99": float(edge[1]), "com_passes": int(moved.passes),
                        "body_com_error_max": float(moved.body_error.max()),
                        "body_com_error_relative_to_height": float(moved.body_error.max() / height),
                        "segment_com_error_max": float(moved.segment_error.max(initial=0.0)),
                        "segment_com_error_relative_to_height":
                            float(moved.segment_error.max(initial=0.0) / height),
                        **({"blend_rings": o.rings} if o.deform == "blend" else {})},
        "motion": {"source": motion_figures(src.curves, body_height_m(source)),
                   "initial_target": motion_figures(ini.curves, height),
                   "optimised_target": motion_figures(after, height),
                   "segments": segment_motion_table(tgt_seg.names, t2s, src_seg.names, src.curves, ini.curves,
                                                    after)},
        "transfer": transfer_report,
        "retime": retime_report(shot, after),
        "ground": (_run_ground_report(target, tgt_seg, shot.ground, new_points, problem, opt, o)
                   if shot.ground is not None else None),
        "timings": {},
        "model": o.model,
    }


def retime_report(shot, after) -> dict:
    """The report's `retime` block (motion.retime): the mode, both lengths (m), k, and the Froude
    figures of the source (on its own timeline) and of the written output (on the run's)."""
    from ..geometry.mesh import body_height_m
    from ..motion.retime import froude_numbers

    r, src = shot.retime, shot.source_analysis
    ls = r.length_source if r.active else body_height_m(shot.source)
    lt = r.length_target if r.active else body_height_m(shot.target)
    up = shot.target.up_index
    own = r.start_seconds + (shot.source.seconds - r.start_seconds) / r.k           # the source's own seconds
    periodic = bool(shot.initial.curves.periodic)
    return {**r.block(), "length_source": ls, "length_target": lt,
            "froude_source": froude_numbers(src.curves.body_com, own, up, ls,
                                            r.k * float(np.linalg.norm(src.curves.travel.velocity)),
                                            bool(src.curves.periodic)),
            "froude_output": froude_numbers(after.body_com, shot.target.seconds, up, lt,
                                            float(np.linalg.norm(after.travel.velocity)), periodic),
            "rule": "t' = t0 + k (t - t0), k = sqrt(L_target / L_source); goals at t': P = M_t V_s(t) k, "
                    "L = L_s(t) (M_t / M_s) k^3, travel speed k times the source's" if r.active else
                    "the paper's: the target plays the source's frame times (k = 1)"}


def merge_model_blocks(report: dict, blocks: dict) -> None:
    """Put a model's own report blocks (Model.report) into the run's report; its `constraints`
    join the run's, and its `ground` figures the run's ground block (when the run has one)."""
    for key, value in blocks.items():
        if key == "constraints" or (key == "ground" and isinstance(report.get("ground"), dict)):
            report[key].update(value)
        else:
            report[key] = value


def problems_of(report: dict, new_points) -> list:
    """What makes a finished run unfit to write: NaN points, or a written mesh whose momentum
    error disagrees with the optimiser's (the deformation did not carry the optimum)."""
    out = []
    if not np.isfinite(new_points).all():
        out.append("NaN in the result")
    m = report["momentum"]
    if not m["agreement"]["agree"]:
        a, o = m["after"], m["optimiser"]
        out.append(f"the written mesh's momentum error (total {a['total_rms']:.4g}, segments "
                   f"{a['segment_rms']:.4g} kg*m/s) differs from the optimiser's (total "
                   f"{o['total_rms']:.4g}, segments {o['segment_rms']:.4g}) by more than "
                   f"{AGREEMENT:.0%}: the deformation did not carry the optimum")
    return out

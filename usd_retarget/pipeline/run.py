"""`usd-retarget run`: the paper's method from two animated stages to a layer over the target."""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass

import numpy as np

from ..errors import StageError
from ..models.base import Analysis, TargetBody
from ..models.registry import MODELS
from ..usd.writing import OverrideLayer, check_output_path
from .options import RetargetOptions
from .report import merge_model_blocks, problems_of, run_report, write_plots
from .shot import build_shot, target_ground
from .stages import Timer, _check_plotting, ground_of, transfer_stage


@dataclass(frozen=True)
class RetargetResult:
    """The outcome of `usd-retarget run`: the optimised target animation and its figures.

    points: (frames, vertices, 3) float64 optimised target points, world space, stage units
    optimisation: solvers.backends.OptimisationResult (scipy vocabulary: x, success, message, nit, fun)
    output: the written layer (None when nothing was written)
    report: the JSON-able figures
    """

    points: np.ndarray
    source: Analysis
    initial: Analysis
    optimised_curves: object
    match: object
    optimisation: object
    output: str | None
    report: dict


def retarget(source_path: str, target_path: str | None, output: str, options: RetargetOptions | None = None, *,
             source_prim: str | None = None, target_prim: str | None = None,
             target_rest: str | None = None, markers: str | None = None, source_rest: str | None = None,
             force: bool = False, plots: str | None = None, progress: bool = False, say=None,
             cache: str | None = None) -> RetargetResult:
    """`usd-retarget run`: the paper's method from two animated stages to a layer over the target.

    Read (after the transfer, given a target rest mesh; cache: its correspondence cache), segment
    both bodies, measure masses and COM curves, match segments, solve the model on the motion
    about the travel path (models.registry), carry the solution onto the mesh with the requested
    travel, measure the written points (the report's "after" figures), write.
    """
    o = options or RetargetOptions()
    model = MODELS[o.model]
    say = say or (lambda text: None)
    timer = Timer(progress, ("transfer",) * bool(target_rest) + ("read", "segment", "mass_and_curves", "match",
                                                                  "optimise", "deform", "write")
                  + ("plots",) * bool(plots), "run")
    inputs = {"target_rest": target_rest, "markers": markers}
    out = check_output_path(output, inputs=[p for p in (source_path, target_path, target_rest, markers, source_rest)
                                            if p], force=force)
    if o.write == "both":                            # the rig beside the points: refused before any work too
        check_output_path(rig_path(out), inputs=[p for p in (source_path, target_path) if p], force=force)
    if plots:
        _check_plotting(plots)                           # before any work, not after the write
    transfer_report = None
    if target_rest:                  # the shortcut: the target animation first, beside the output
        target_path = os.path.splitext(out)[0] + ".target.usdc"
        say(f"transfer: {source_path} -> {target_rest} -> {target_path}")
        with timer("transfer"):
            transfer_report = transfer_stage(source_path, source_rest, target_rest, target_path, markers_path=markers,
                                             source_prim=source_prim, progress=progress, force=force,
                                             ground=o.ground, cache=cache, retime=o.retime,
                                             froude_length=o.froude_length).report
    if not target_path:
        raise StageError("no target: give a TARGET stage or --target-rest", out)

    shot = build_shot(source_path, target_path, o, source_prim=source_prim, target_prim=target_prim,
                      timer=timer, say=say)
    with timer("optimise"):
        if o.ground:
            with timer("ground"):
                shot = dataclasses.replace(shot, ground=target_ground(shot),
                                           source_ground=ground_of(shot.source, shot.source_segments)
                                           if o.contacts != "none" else None)
        body = target_body(shot, o)
        solution = model.solve(shot, o, body)
    say(f"optimise ({solution.result.method}): J {solution.result.initial_fun:.6g} -> {solution.result.fun:.6g} "
        f"in {solution.result.nit} iterations, success {solution.result.success}: {solution.result.message}")
    with timer("deform"):
        moved, new_points, edge = carried(model, shot, solution, body, o)

    report = run_report(shot, solution, moved, new_points, edge, o, transfer_report)
    merge_model_blocks(report, model.report(shot, solution, moved))
    opt = checked(solution.result, report, new_points)
    written = None
    if opt.success or o.allow_unconverged:
        with timer("write"):
            written = write_outputs(out, model, shot, solution, moved.measured, new_points, report, o, inputs, force)
    elif transfer_report is not None and os.path.exists(target_path):
        os.unlink(target_path)      # not converged: leave nothing behind, not even the transfer
        report["transfer"]["output"] = None
    report["timings"] = timer.seconds
    if plots:
        with timer("plots"):
            report["plots"] = write_plots(plots, shot, moved.measured, new_points, report)
    timer.close()
    return RetargetResult(new_points, shot.source_analysis, shot.initial, moved.measured, shot.match, opt, written,
                          report)


def rig_path(out: str) -> str:
    """Where `--write both` puts the rig: beside the output, NAME.rig.EXT."""
    stem, ext = os.path.splitext(out)
    return f"{stem}.rig{ext or '.usda'}"


def write_outputs(out, model, shot, solution, after, new_points, report: dict, o: RetargetOptions, inputs: dict,
                  force: bool) -> str:
    """The run's layers (--write): the points at out, or the rig there, or both (the rig at
    rig_path(out)). Returns the main output's path; the report's `output` and `rig.output` say
    where each went."""
    offset = shot.retime.layer_offset() if shot.retime.here else None      # the target's own samples, retimed
    layers = {"points": [("points", out)], "rig": [("rig", out)], "both": [("points", out), ("rig", rig_path(out))]}
    for kind, path in layers[o.write]:
        with OverrideLayer(shot.target.stage_path, path, delta_only=o.delta_only, offset=offset) as layer:
            write_run_layer(layer, shot, solution, after, new_points, report, o, inputs,
                            rig=model.rig_joints if kind == "rig" else None)
            model.write(layer, shot, solution, report)
            saved = layer.save(force=force)
        if kind == "rig":
            report["rig"]["output"] = saved
        if path == out:
            report["output"] = saved
    return report["output"]


def carried(model, shot, solution, body, o: RetargetOptions):
    """The model's solution on the target mesh: (the carried deformation, the points as written in
    stage units, (max, p99) relative edge change against the initial target)."""
    from ..geometry.deformation import edge_change_figures

    moved = model.carry(shot, solution, body, o)
    new_points = moved.points                            # measured as stored: float32 values
    if shot.target.meters_per_unit != 1.0:
        new_points /= shot.target.meters_per_unit
    return moved, new_points, edge_change_figures(shot.target.points, new_points, shot.target.topology.triangles)


def checked(opt, report: dict, new_points):
    """The solver's result, unsuccessful (with the reasons in its message and the report's) when
    the written mesh is unfit (report.problems_of)."""
    problems = problems_of(report, new_points)
    if not problems:
        return opt
    opt = dataclasses.replace(opt, success=False, message="; ".join([opt.message] + problems))
    report["objective"].update(success=False, message=opt.message)
    return opt


def target_body(shot, o: RetargetOptions) -> TargetBody:
    """The target mesh as the models carry a solution onto it (models.base.TargetBody): its vertex
    labels, its mass step's closed surface, the COM rule's cubes (made once) and the measure of
    the points as the stage stores them (float32, in place)."""
    from ..geometry.com import body_triangles, carried_cubes
    from ..geometry.rigid import vertex_labels_from_triangles
    from ..motion.curves import com_curves
    from ..usd.writing import stored_precision

    target, ini = shot.target, shot.initial
    tri, tri_lab = target.topology.triangles, shot.target_segments.triangle_labels
    vlab = vertex_labels_from_triangles(tri, tri_lab, target.vertex_count)
    reference = target.frame_m(0)
    cubes = carried_cubes(ini.mass, reference, vlab)

    def measure(points_m):
        return com_curves(stored_precision(points_m, target.meters_per_unit, out=points_m), tri, tri_lab, ini.mass,
                          target.seconds, periodic=ini.curves.periodic, reference=reference, method=o.com,
                          cubes=cubes)

    return TargetBody(vlab, body_triangles(tri, ini.mass.exact, target.vertex_count), cubes, measure)


def write_run_layer(layer, shot, solution, after, new_points, report: dict, o: RetargetOptions, inputs: dict,
                    rig=None) -> None:
    """The run's layer: its metadata and stamp (inputs, options, the headline figures), then the
    points with both bodies' analyses (usd.layers.write_retarget_layer; after: the written mesh's
    COM curves); with rig (the model's rig_joints), the points as a UsdSkel rig instead: the
    target's own when it is skinned (usd.rig.write_target_animation), else ours
    (usd.layers.write_rig_layer); the report's `rig` block."""
    from ..usd.layers import write_retarget_layer, write_rig_layer

    target, ini, plan, problem = shot.target, shot.initial, shot.plan, solution.problem
    c, m = report["constraints"], report["momentum"]
    layer.set_metadata(target)
    layer.stamp({"source": shot.source.stage_path, "target": target.stage_path, **inputs}, o.stamp(),
                extra={"objective": {k: v for k, v in report["objective"].items() if k != "solve_seconds"},  # a timing:
                       "travel": report["travel"],                                         # not deterministic
                       "momentum": {"before_total_rms": m["before"]["total_rms"],
                                    "after_total_rms": m["after"]["total_rms"],
                                    "optimiser_total_rms": m["optimiser"]["total_rms"]},
                       "constraints": {k: c[k] for k in ("max_length_violation", "max_speed_violation",
                                                         "max_offset_violation")},
                       "deformation": {"max_edge_change": report["deformation"]["max_edge_change"]},
                       **({"retime": report["retime"]} if shot.retime.active else {})})
    goal_written = problem.P_goal + ini.mass.total_mass * plan.new_velocity[None, :]   # absolute, the new travel
    write_retarget_layer(layer, shot.source, target, shot.source_analysis, ini, after, new_points,
                         shot.target_to_source, problem, goal_written,
                         source_offset=shot.retime.layer_offset() if shot.retime.active else None,
                         points=rig is None)
    if rig is not None and target.rig is not None:       # the target's own rig, driven by a new animation
        from ..usd.rig import write_target_animation

        report["rig"] = write_target_animation(layer.stage, target.prim_path, new_points, target.time_codes)
    elif rig is not None:
        report["rig"] = write_rig_layer(layer, target, shot.target_segments, new_points, *rig(shot, solution))

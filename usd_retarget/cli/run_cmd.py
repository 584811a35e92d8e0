"""Retarget with physics: the paper's momentum optimisation from a source to a target animation.

SOURCE and TARGET are animated stages with the same frame times (the target usually made by
`usd-retarget transfer`); `--target-rest REST --markers M` runs the transfer first and writes
the target animation beside the output as OUT.target.usdc. The output layer composes over
the target. A run that does not converge writes nothing (the report says success: false, exit
status 1) unless --allow-unconverged.
"""

from __future__ import annotations


from .. import pipeline
from ..models.articulated import (
    BLEND_WIDTH,
    DEFAULT_ANGULAR_WEIGHT,
    MAX_EDGE_CHANGE,
    MAX_JOINT_CHANGE,
    SEAM_WEIGHT,
)
from ..geometry.deformation import DEFAULT_METHOD as DEFAULT_DEFORM
from ..geometry.deformation import METHODS as DEFORM_METHODS
from ..models.momentum import DEFAULT_C, DEFAULT_EPSILON, DEFAULT_OFFSET, DEFAULT_SPEED_FACTORS, GOAL_MODES
from .common import (
    add_com_arg,
    add_output_args,
    check_report_path,
    finish,
    non_negative_float,
    positive_float,
    positive_int,
    say,
)


def add_args(parser) -> None:
    parser.add_argument("source", help="the source animation stage")
    parser.add_argument("target", nargs="?", help="the target animation stage (omit with --target-rest)")
    parser.add_argument("--source-prim", help="mesh prim of the source")
    parser.add_argument("--target-prim", help="mesh prim of the target")
    parser.add_argument("--target-rest", help="target rest mesh: run the transfer first")
    parser.add_argument("--source-rest", help="source rest mesh for the transfer (default: the source's first frame)")
    parser.add_argument("--markers", help="marker pairs JSON for the transfer (default: named markers on the stages)")
    parser.add_argument("--segments", type=positive_int, metavar="K", help="segments (default: automatic)")
    parser.add_argument("--c", type=non_negative_float, default=DEFAULT_C, help=f"weight of the segment-momentum term (default {DEFAULT_C})")
    parser.add_argument("--epsilon", type=positive_float, default=DEFAULT_EPSILON,
                        help=f"allowed relative change of adjacent COM distances (default {DEFAULT_EPSILON})")
    parser.add_argument("--offset", type=positive_float, default=DEFAULT_OFFSET, metavar="DELTA",
                        help=f"allowed change of adjacent COMs' relative vector, fraction of their distance "
                             f"(default {DEFAULT_OFFSET}; inf: the paper's constraints only)")
    parser.add_argument("--speed-factors", type=non_negative_float, nargs=2, metavar=("LOW", "HIGH"),
                        default=DEFAULT_SPEED_FACTORS,
                        help=f"speed bounds as factors of the goal's slowest and fastest COM speed per segment "
                             f"(default {DEFAULT_SPEED_FACTORS[0]:g} {DEFAULT_SPEED_FACTORS[1]:g})")
    parser.add_argument("--travel", choices=pipeline.TRAVEL_MODES, default="keep",
                        help="the optimised target's travel: keep its own (default), the source's scaled by "
                             "the body heights, or none (in place)")
    methods = pipeline.MODEL_METHODS
    parser.add_argument("--method", choices=sorted({m for ms in methods.values() for m in ms}),
                        help="the solver: " + "; ".join(f"with --model {model}, {', '.join(ms)} (default {ms[0]})"
                                                        for model, ms in methods.items())
                             + "; bfgs is the paper's, for its problem (with --no-ground)")
    parser.add_argument("--time-limit", type=positive_float, metavar="SECONDS",
                        help="stop the optimiser after this long: an unfinished run writes nothing and says "
                             "which constraint, segment and frames it was still working on")
    parser.add_argument("--goal", choices=GOAL_MODES, default="velocity",
                        help="match COM velocities (source momentum scaled by M_t/M_s; default) or raw momentum")
    parser.add_argument("--density", type=positive_float, default=1000.0, help="kg/m^3 for both bodies")
    parser.add_argument("--voxel-size", type=positive_float, metavar="M", help="voxel cube edge in metres")
    parser.add_argument("--mapping", metavar="JSON",
                        help="{target segment: source segment or {source, weight}} overriding the match/weights")
    parser.add_argument("--deform", choices=sorted(DEFORM_METHODS), default=DEFAULT_DEFORM,
                        help="how COM changes reach the vertices (default: smooth, exact segment means)")
    parser.add_argument("--rings", type=positive_int, default=3, help="blend band half-width, with --deform blend")
    add_com_arg(parser)
    parser.add_argument("--resegment", action="store_true", help="ignore authored retargetSegments families")
    parser.add_argument("--allow-unconverged", action="store_true", help="write the layer even if not converged")
    parser.add_argument("--plots", metavar="DIR", help="write PNG plots into DIR (needs matplotlib)")
    art = parser.add_argument_group("the articulated model (--model articulated: joint rotations as the variables)")
    art.add_argument("--model", choices=pipeline.MODELS, default="com",
                     help="com: free segment COMs (the paper's method, default); articulated: a joint tree "
                          "over the segments, with angular momentum and joint limits")
    art.add_argument("--angular-weight", type=non_negative_float, default=DEFAULT_ANGULAR_WEIGHT, metavar="A",
                     help="weight of the angular-momentum term, |dL|^2/H^2 against |dP|^2 "
                          f"(default {DEFAULT_ANGULAR_WEIGHT:g})")
    art.add_argument("--joint-limits", metavar="JSON",
                     help='per-joint limits {"joint": {"lower": [x,y,z], "upper": [x,y,z]}} in rad, '
                          "overriding the defaults (the ranges both motions reach, widened)")
    art.add_argument("--max-edge-change", type=positive_float, default=MAX_EDGE_CHANGE, metavar="FRACTION",
                     help="the relative edge change the skinned mesh may take, to first order: each joint's "
                          "bound on its change follows from its blend band (default "
                          f"{MAX_EDGE_CHANGE:g}; inf: --max-joint-change alone)")
    art.add_argument("--max-joint-change", type=positive_float, default=MAX_JOINT_CHANGE, metavar="RAD",
                     help="the most any joint rotation component may move from the input, whatever "
                          f"--max-edge-change allows (default {MAX_JOINT_CHANGE:g} rad)")
    art.add_argument("--seam-weight", type=non_negative_float, default=SEAM_WEIGHT, metavar="W",
                     help=f"weight of keeping adjacent segments' shared boundaries together (default {SEAM_WEIGHT:g})")
    art.add_argument("--blend-width", type=positive_float, default=BLEND_WIDTH, metavar="FRACTION",
                     help="half-width of the skinning band across each boundary, of the body height "
                          f"(default {BLEND_WIDTH:g})")
    ground = parser.add_argument_group("ground contact (on by default when the target touches the ground)")
    ground.add_argument("--no-ground", dest="ground", action="store_false",
                        help="no ground terms, and a --target-rest transfer without grounding")
    ground.add_argument("--no-skate", dest="skate", action="store_false",
                        help="let stance contacts slide (default: within --skate-tolerance)")
    ground.add_argument("--skate-tolerance", type=positive_float, default=0.005, metavar="M",
                        help="how far a stance contact may slide per frame, in metres (default 0.005)")
    ground.add_argument("--no-penetration", dest="penetration", action="store_false",
                        help="let the mesh go below the ground")
    ground.add_argument("--no-ballistic", dest="ballistic", action="store_false",
                        help="no free-fall term for the body COM in flight frames")
    ground.add_argument("--ballistic-weight", type=non_negative_float, default=0.1, metavar="W",
                        help="weight of the free-fall term against the momentum terms: at 1 the momentum a "
                             "flight frame gains from forces other than gravity counts like a momentum "
                             "error (default 0.1)")
    ground.add_argument("--balance", action="store_true",
                        help="keep the body COM over the support polygon in frames with three or more "
                             "support corners (walking; off by default, for gallops)")
    add_output_args(parser)


def run(args) -> int:
    if not args.target and not args.target_rest:
        from ..errors import StageError

        raise StageError("give a TARGET stage or --target-rest REST", args.source)
    check_report_path(args, [p for p in (args.source, args.target) if p])
    from ..errors import OptionError

    try:
        options = pipeline.RetargetOptions(
            segments=args.segments, c=args.c, epsilon=args.epsilon, offset=args.offset,
            speed_factors=tuple(args.speed_factors), method=args.method, goal=args.goal, travel=args.travel,
            density=args.density, voxel_size=args.voxel_size, mapping=args.mapping, deform=args.deform,
            rings=args.rings, com=args.com, resegment=args.resegment, delta_only=args.delta_only,
            allow_unconverged=args.allow_unconverged, ground=args.ground, skate=args.skate,
            penetration=args.penetration, ballistic=args.ballistic, balance=args.balance,
            skate_tolerance=args.skate_tolerance, ballistic_weight=args.ballistic_weight,
            model=args.model, angular_weight=args.angular_weight, joint_limits=args.joint_limits,
            max_joint_change=args.max_joint_change, max_edge_change=args.max_edge_change,
            seam_weight=args.seam_weight, blend_width=args.blend_width,
            solver={"time_limit": args.time_limit} if args.time_limit else ())
    except ValueError as exc:
        raise OptionError(str(exc).replace("RetargetOptions: ", "--").replace("speed_factors", "speed-factors"),
                          args.output) from None
    result = pipeline.retarget(
        args.source, args.target, args.output, options, source_prim=args.source_prim,
        target_prim=args.target_prim, target_rest=args.target_rest, source_rest=args.source_rest,
        markers=args.markers, force=args.force, plots=args.plots, progress=not args.quiet,
        say=lambda t: say(args, t))
    finish(args, result.report)
    summarise(args, result.report)
    if not result.output:          # even with --quiet: a failed run says why
        import sys

        print(f"usd-retarget run: nothing written: {result.report['objective']['message']}", file=sys.stderr)
    return 0 if result.output else 1


def summarise(args, r: dict) -> None:
    m, o = r["momentum"], r["objective"]
    say(args, f"J {o['initial']:.6g} -> {o['final']:.6g} ({o['iterations']} iterations, "
              f"{'converged' if o['success'] else 'NOT converged: ' + o['message']}); total momentum RMS "
              f"{m['before']['total_rms']:.4g} -> {m['after']['total_rms']:.4g} kg*m/s measured on the mesh "
              f"(optimiser {m['optimiser']['total_rms']:.4g}); max edge change "
              f"{100 * r['deformation']['max_edge_change']:.2f} %")
    if "angular_momentum" in r:
        a = r["angular_momentum"]
        say(args, f"articulated: {len(r['skeleton']['joints'])} joints, angular momentum error RMS "
                  f"{a['before']['total_rms']:.4g} -> {a['after']['total_rms']:.4g} kg*m^2/s on the mesh; "
                  f"joint limits exceeded by {r['constraints']['max_joint_limit_violation']:.3g} rad")
    say(args, f"wrote {r['output']}" if r["output"] else "nothing written (use --allow-unconverged)")

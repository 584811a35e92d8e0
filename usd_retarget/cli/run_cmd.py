"""Retarget with physics: the paper's momentum optimisation from a source to a target animation.

SOURCE and TARGET are animated stages with the same frame times (the target usually made by
`usd-retarget transfer`); `--target-rest REST --markers M` runs the transfer first and writes
the target animation beside the output as OUT.target.usdc. The output layer composes over
the target. A run that does not converge writes nothing (the report says success: false, exit
status 1) unless --allow-unconverged.
"""

from __future__ import annotations


from .. import pipeline
from ..pipeline.options import GROUPS, option_fields
from .common import add_output_args, check_report_path, finish, non_negative_float, positive_float, positive_int, say

#: the argparse types an option's metadata names
TYPES = {"positive_int": positive_int, "positive_float": positive_float, "non_negative_float": non_negative_float}


def add_args(parser) -> None:
    parser.add_argument("source", help="the source animation stage")
    parser.add_argument("target", nargs="?", help="the target animation stage (omit with --target-rest)")
    parser.add_argument("--prim", nargs="+", metavar="PRIM",
                        help="the mesh prim of the source, then (optionally) of the target (default: the stage's "
                             "one animated mesh)")
    parser.add_argument("--target-rest", help="target rest mesh: run the transfer first")
    parser.add_argument("--source-rest", help="source rest mesh for the transfer (default: the source's first frame)")
    parser.add_argument("--markers", help="marker pairs JSON for the transfer (default: named markers on the stages)")
    parser.add_argument("--plots", metavar="DIR", help="write PNG plots into DIR (needs matplotlib)")
    add_option_args(parser)
    add_output_args(parser)


def add_option_args(parser) -> None:
    """One argument group per options group (pipeline.options.GROUPS), one flag per option that has
    one, with the option's own help and default."""
    groups = {name: parser.add_argument_group(f"{name}: {cls.__doc__.splitlines()[0].rstrip('.')}")
              for name, cls in GROUPS.items()}
    for group, f in option_fields():
        flag = f.metadata["flag"]
        if not flag:
            continue
        kwargs = dict(f.metadata["argparse"])
        if "type" in kwargs:
            kwargs["type"] = TYPES[kwargs["type"]]
        groups[group].add_argument(flag, dest=f.name, default=f.default, help=f.metadata["help"], **kwargs)


def options_of(args) -> "pipeline.RetargetOptions":
    """The RetargetOptions of parsed arguments: every option the parser has (by its name)."""
    return pipeline.RetargetOptions(**{f.name: getattr(args, f.name) for _, f in option_fields()
                                       if hasattr(args, f.name)})


def run(args) -> int:
    if not args.target and not args.target_rest:
        from ..errors import StageError

        raise StageError("give a TARGET stage or --target-rest REST", args.source)
    from ..errors import OptionError

    prims = list(args.prim or ())
    if len(prims) > 2:
        raise OptionError(f"--prim takes the source's prim and at most the target's, got {len(prims)}")
    source_prim, target_prim = (prims + [None, None])[:2]
    try:
        options = options_of(args)
    except ValueError as exc:
        raise OptionError(str(exc).replace("RetargetOptions: ", "--").replace("speed_factors", "speed-factors")) \
            from None
    check_report_path(args, [p for p in (args.source, args.target) if p])
    result = pipeline.retarget(
        args.source, args.target, args.output, options, source_prim=source_prim, target_prim=target_prim,
        target_rest=args.target_rest, source_rest=args.source_rest, markers=args.markers, force=args.force,
        plots=args.plots, progress=not args.quiet, say=lambda t: say(args, t))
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
        change = f"{a['before']['total_rms']:.4g} -> {a['after']['total_rms']:.4g} kg*m^2/s on the mesh"
        if "skeleton" in r:
            say(args, f"articulated: {len(r['skeleton']['joints'])} joints, angular momentum error RMS {change}; "
                      f"joint limits exceeded by {r['constraints']['max_joint_limit_violation']:.3g} rad")
        else:
            say(args, f"angular momentum error RMS {change}")
    planted = r.get("contacts", {}).get("planting")
    if planted:
        held = planted["frames_limited"]
        say(args, f"planted by the legs: offset {1e3 * planted['offset_m']:.1f} mm, corrections up to "
                  f"{1e3 * max((leg['max_correction_m'] for leg in planted['legs'].values()), default=0.0):.1f} mm "
                  f"in {planted['frames_solved']} frames; "
                  + (f"the edge budget held a leg back in {len(held)} frames" if held else "every frame within the cap"))
    say(args, f"wrote {r['output']}" if r["output"] else "nothing written (use --allow-unconverged)")

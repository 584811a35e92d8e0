"""Make a target animation by deformation transfer (Sumner & Popović 2004) from a source animation.

The output is a complete stage: the target rest mesh with time-sampled points at every source
time code, the source's time codes and fps, and the target's units. The triangle
correspondence is cached beside the output (keyed by both rest meshes, the markers and the
options) and reused by later transfers between the same rest meshes.
"""

from __future__ import annotations

from .. import pipeline
from .common import add_output_args, check_report_path, finish, positive_float, say


def add_args(parser) -> None:
    parser.add_argument("source", help="the source animation stage")
    parser.add_argument("--source-rest", required=True, help="the source rest-mesh stage")
    parser.add_argument("--target-rest", required=True, help="the target rest-mesh stage")
    parser.add_argument("--markers", help="JSON list of [source_vertex, target_vertex] pairs (zero-based); "
                        "default: named markers authored on both rest meshes")
    parser.add_argument("--prim", help="the mesh prim of the source animation (default: its one animated mesh)")
    parser.add_argument("--source-rest-prim", help="mesh prim of the source rest stage")
    parser.add_argument("--target-rest-prim", help="mesh prim of the target rest stage")
    parser.add_argument("--cache", help="correspondence cache file (.npz); default beside the output")
    parser.add_argument("--no-cache", action="store_true", help="neither read nor write a cache")
    parser.add_argument("--preview", metavar="PNG", help="write a contact sheet: source above, target below")
    parser.add_argument("--no-ground", dest="ground", action="store_false",
                        help="keep the placement by centres of volume only (default: put the target on "
                             "the source's ground by one constant offset: its lowest point keeps the source's "
                             "clearance, scaled, on median over the frames in contact)")
    parser.add_argument("--retime", choices=("none", "froude"), default="none",
                        help="the target's timing: none (the source's frame times, default) or froude (times "
                             "scaled by k = sqrt(L_target / L_source): docs/method.md)")
    parser.add_argument("--froude-length", type=positive_float, nargs=2, metavar=("SOURCE", "TARGET"),
                        help="with --retime froude: both lengths in metres (default: each body's height)")
    add_output_args(parser, layer=False)


def run(args) -> int:
    check_report_path(args, [args.source, args.source_rest, args.target_rest])
    cache = False if args.no_cache else args.cache
    result = pipeline.transfer_stage(args.source, args.source_rest, args.target_rest, args.output,
                                     markers_path=args.markers, source_prim=args.prim,
                                     source_rest_prim=args.source_rest_prim,
                                     target_rest_prim=args.target_rest_prim, cache=cache,
                                     preview=args.preview, progress=not args.quiet, force=args.force,
                                     ground=args.ground, retime=args.retime, froude_length=args.froude_length)
    finish(args, result.report)
    r = result.report
    say(args, f"{r['frames']} frames x {r['target_vertices']} vertices, correspondence "
              f"{r['correspondence_size']} pairs ({'reused' if r['correspondence_reused'] else 'computed'}), "
              f"inverted {r['metric_ranges']['inverted_fraction'][1]:.4f}, volume ratio "
              f"{r['metric_ranges']['volume_ratio'][0]:.3f}..{r['metric_ranges']['volume_ratio'][1]:.3f}"
              f" -> {result.output}")
    return 0

"""Split a deforming mesh into near-rigid segments and write them as a GeomSubset partition layer.

An authored `retargetSegments` family on the stage is used as given (and validated) unless
--resegment is passed.
"""

from __future__ import annotations

from .. import pipeline
from ..segmentation.partition import DEFAULT_METHOD
from ..segmentation.segment import METHODS
from .common import add_output_args, check_report_path, finish, positive_int, say


def add_args(parser) -> None:
    parser.add_argument("stage", help="an animated USD stage")
    parser.add_argument("--prim", help="mesh prim path (default: the one animated mesh)")
    parser.add_argument("--segments", type=positive_int, metavar="K",
                        help="number of segments (default: automatic, by the rigid-fit residual)")
    parser.add_argument("--method", choices=sorted(METHODS), default=DEFAULT_METHOD,
                        help=f"the segmentation method (default {DEFAULT_METHOD}: Lee, Wang & Chen 2006)")
    parser.add_argument("--resegment", action="store_true",
                        help="ignore an authored retargetSegments family and segment anew")
    parser.add_argument("--segment-names", metavar="JSON",
                        help="{segment name: new name} renaming the body-part names given by default")
    add_output_args(parser)


def run(args) -> int:
    check_report_path(args, [args.stage])
    result = pipeline.segment_stage(args.stage, args.output, prim=args.prim, k=args.segments,
                                    method=args.method, resegment=args.resegment,
                                    delta_only=args.delta_only, force=args.force, progress=not args.quiet,
                                    names=args.segment_names)
    finish(args, result.report)
    seg = result.report["segments"]
    say(args, f"{seg['count']} segments ({seg['selection']}), rigid-fit residual "
              f"{seg['rigid_fit_residual_percent']:.3f} % of the diagonal -> {result.output}")
    return 0

"""Physical analysis: segment masses by voxel counting, COM curves by cubic B-splines, linear momentum.

Segments the mesh first when the stage has no retargetSegments family. Masses are in kg
(metersPerUnit is honoured), velocities in m/s, momenta in kg*m/s.
"""

from __future__ import annotations

from .. import pipeline
from .common import add_com_arg, add_output_args, check_report_path, finish, positive_float, positive_int, say


def add_args(parser) -> None:
    parser.add_argument("stage", help="an animated USD stage")
    parser.add_argument("--prim", help="mesh prim path (default: the one animated mesh)")
    dens = parser.add_mutually_exclusive_group()
    dens.add_argument("--density", type=positive_float, default=1000.0, help="kg/m^3 (default 1000)")
    dens.add_argument("--total-mass", type=positive_float, metavar="KG",
                      help="total body mass in kg; the density follows")
    parser.add_argument("--voxel-size", type=positive_float, metavar="M",
                        help="voxel cube edge in metres (default: fine enough for 0.5 %% volume error)")
    parser.add_argument("--segments", type=positive_int, metavar="K", help="segments, when segmenting")
    parser.add_argument("--resegment", action="store_true", help="ignore an authored retargetSegments family")
    loop = parser.add_mutually_exclusive_group()
    loop.add_argument("--loop", dest="periodic", action="store_true", default=None,
                      help="treat the animation as a loop (periodic splines)")
    loop.add_argument("--no-loop", dest="periodic", action="store_false",
                      help="not a loop (default: detected from the first and last frames)")
    add_com_arg(parser)
    add_output_args(parser)


def run(args) -> int:
    check_report_path(args, [args.stage])
    result = pipeline.analyze_stage(args.stage, args.output, prim=args.prim, k=args.segments,
                                    density=args.density if args.total_mass is None else 1000.0,
                                    total_mass=args.total_mass, voxel_size=args.voxel_size,
                                    periodic=args.periodic, resegment=args.resegment, com_method=args.com,
                                    delta_only=args.delta_only, force=args.force, progress=not args.quiet)
    finish(args, result.report)
    m = result.report["mass"]
    say(args, f"{result.report['segments']['count']} segments, total mass {m['total_mass']:.3f} kg, "
              f"voxel volume error {100 * m['voxel_volume_error']:+.2f} %, COM speeds "
              f"{m['com_speed_range'][0]:.3f}..{m['com_speed_range'][1]:.3f} m/s -> {result.output}")
    return 0

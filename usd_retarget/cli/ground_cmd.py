"""Find the ground: contacts, flight frames and support polygons, written as a layer over the stage.

The ground is a plane along the stage's up axis. Contacts are per segment and frame, and contact
points are points near the ground that do not slide along it (in the world, or at the belt speed
of an in-place clip). --plant adds the per-frame travel along the ground that keeps the stance
contacts still, with the height corrected so that they neither float nor sink, and writes
those travelling points. Segments come from an authored retargetSegments family, else they are
made first.
"""

from __future__ import annotations

from ..ground import analysis as ground
from .. import pipeline
from .common import add_output_args, check_report_path, finish, positive_float, positive_int, say


def add_args(parser) -> None:
    parser.add_argument("stage", help="an animated USD stage")
    parser.add_argument("--prim", help="mesh prim path (default: the one animated mesh)")
    parser.add_argument("--plant", action="store_true",
                        help="make an in-place clip travel on its planted feet, and write those points")
    parser.add_argument("--segments", type=positive_int, metavar="K", help="segments, when segmenting")
    parser.add_argument("--resegment", action="store_true", help="ignore an authored retargetSegments family")
    parser.add_argument("--contact-height", type=positive_float, metavar="FRACTION",
                        help=f"how far above the ground a contact may be, as a share of the body height "
                             f"(default {ground.HEIGHT_TOLERANCE})")
    parser.add_argument("--contact-speed", type=positive_float, metavar="HEIGHTS_PER_S",
                        help=f"how fast a contact point may slide along the ground, in body heights per "
                             f"second (default {ground.SPEED_TOLERANCE})")
    add_output_args(parser)


def run(args) -> int:
    check_report_path(args, [args.stage])
    result = pipeline.ground_stage(args.stage, args.output, prim=args.prim, k=args.segments, plant=args.plant,
                                   resegment=args.resegment, delta_only=args.delta_only, force=args.force,
                                   height_tolerance=args.contact_height, speed_tolerance=args.contact_speed,
                                   progress=not args.quiet)
    finish(args, result.report)
    g = result.report["ground"]
    text = (f"ground at {g['height']:.4g} m, belt {g['belt_speed']:.3g} m/s, {g['contact_frames']} contact / "
            f"{g['flight_frames']} flight frames, skate p95 {100 * g['before']['skate_p95']:.2f} cm/frame")
    if "after" in g:
        text += (f" -> {100 * g['after']['skate_p95']:.2f} planted (travel {g['travel_speed']:.3g} m/s, "
                 f"penetration {1000 * g['after']['penetration']:.1f} mm)")
    say(args, text + f" -> {result.output}")
    return 0

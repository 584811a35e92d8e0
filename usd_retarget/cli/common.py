"""Options and helpers shared by the subcommands."""

from __future__ import annotations

import sys

from ..usd.files import write_json_atomic


def add_output_args(parser, layer: bool = True) -> None:
    parser.add_argument("-o", "--output", required=True, help="the USD file to write")
    parser.add_argument("--force", action="store_true", help="replace an existing output")
    if layer:
        parser.add_argument("--delta-only", action="store_true",
                            help="write only the overrides (no sublayer), for a shot's layer stack")
    parser.add_argument("--report", metavar="FILE.json", help="write the figures as JSON")
    parser.add_argument("--quiet", action="store_true", help="no progress or summary on stderr")


def add_com_arg(parser) -> None:
    """--com: how segment COMs are measured in every frame (kinematics.COM_METHODS)."""
    from ..motion.curves import COM_METHODS, DEFAULT_COM_METHOD

    parser.add_argument("--com", choices=COM_METHODS, default=DEFAULT_COM_METHOD,
                        help="how segment COMs are measured in every frame: carried (the mass step's cubes "
                             "carried with the mesh, default), voxel (every frame voxelised anew) or rigid "
                             "(first-frame COMs carried by rigid fits)")


def _number(cast, accept, requirement: str, kind: str):
    """An argparse type: text -> cast(text), refused with a clear message unless accept(value)."""
    def parse(text: str):
        import argparse

        try:
            value = cast(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not {kind}: {text!r}") from None
        if not accept(value):
            raise argparse.ArgumentTypeError(f"must be {requirement}: {value}")
        return value
    return parse


positive_int = _number(int, lambda v: v >= 1, "at least 1", "a whole number")
positive_float = _number(float, lambda v: v > 0, "positive", "a number")
non_negative_float = _number(float, lambda v: v >= 0, "zero or more", "a number")


def check_report_path(args, inputs=()) -> None:
    """Fail early (before any work) when --report would overwrite something it must not."""
    if getattr(args, "report", None):
        from ..usd.writing import check_output_path

        check_output_path(args.report, inputs=inputs, force=True, usd=False)


def finish(args, report: dict) -> None:
    if getattr(args, "report", None):
        write_json_atomic(args.report, report)


def say(args, text: str) -> None:
    """A log line on stderr (not with --quiet), written through the progress bar's writer so that it
    never runs into a bar."""
    if not getattr(args, "quiet", False):
        from tqdm import tqdm

        tqdm.write(text, file=sys.stderr)

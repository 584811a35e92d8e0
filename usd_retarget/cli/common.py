"""Options and helpers shared by the subcommands."""

from __future__ import annotations

import sys

from ..writing import write_json_atomic


def add_output_args(parser, layer: bool = True) -> None:
    parser.add_argument("-o", "--output", required=True, help="the USD file to write")
    parser.add_argument("--force", action="store_true", help="replace an existing output")
    if layer:
        parser.add_argument("--delta-only", action="store_true",
                            help="write only the overrides (no sublayer), for a shot's layer stack")
    parser.add_argument("--report", metavar="FILE.json", help="write the figures as JSON")
    parser.add_argument("--quiet", action="store_true", help="no progress or summary on stderr")


def positive_int(text: str) -> int:
    import argparse

    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1: {value}")
    return value


def positive_float(text: str) -> float:
    import argparse

    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be positive: {value}")
    return value


def non_negative_float(text: str) -> float:
    import argparse

    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not value >= 0:
        raise argparse.ArgumentTypeError(f"must be zero or more: {value}")
    return value


def check_report_path(args, inputs=()) -> None:
    """Fail early (before any work) when --report would overwrite something it must not."""
    if getattr(args, "report", None):
        from ..writing import check_output_path

        check_output_path(args.report, inputs=inputs, force=True)


def finish(args, report: dict) -> None:
    if getattr(args, "report", None):
        write_json_atomic(args.report, report)


def say(args, text: str) -> None:
    if not getattr(args, "quiet", False):
        print(text, file=sys.stderr)

"""Command line: `usd-retarget SUBCOMMAND ...`; each subcommand is a module with add_args and run."""

from __future__ import annotations

import argparse
import importlib
import sys
import warnings

from ..version import __version__
from ..errors import RetargetError

# subcommand name -> module under usd_retarget.cli
COMMANDS = {
    "inspect": "inspect_cmd",
    "plugin-path": "plugin_path",
    "transfer": "transfer_cmd",
    "segment": "segment_cmd",
    "analyze": "analyze_cmd",
    "ground": "ground_cmd",
    "run": "run_cmd",
    "batch": "batch_cmd",
    "demo": "demo_cmd",
}


class _Parser(argparse.ArgumentParser):
    """argparse with a one-line error (no usage block): what is wrong, and where the help is."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="usd-retarget",
        description="Retarget mesh animation between USD characters and make it physically plausible.")
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, module_name in COMMANDS.items():
        module = importlib.import_module(f"{__name__}.{module_name}")
        p = sub.add_parser(name, help=module.__doc__.splitlines()[0].rstrip("."),
                           description=module.__doc__)
        module.add_args(p)
        p.add_argument("--verbose", action="store_true",
                       help="after an error's one line, the underlying library's own text (USD's), where there is one")
        p.set_defaults(_run=module.run)
    return parser


def main(argv=None) -> int:
    """Run the CLI; returns the exit status (2 for bad input, with one line on stderr).

    The command's process is tuned while it runs (usd_retarget.cli.process: glibc's heap kept;
    USD_RETARGET_TUNE_PROCESS=0 turns that off)."""
    from .process import tuned_process

    with tuned_process():
        return _main(argv)


def _main(argv) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("default")
            warnings.formatwarning = _format_warning
            return int(args._run(args) or 0)
    except RetargetError as exc:
        print(f"usd-retarget: error: {exc}", file=sys.stderr)
        if getattr(args, "verbose", False) and exc.detail:
            print(exc.detail, file=sys.stderr)
        return 2
    except BrokenPipeError:          # a reader that stopped early (`| head`): end quietly
        _silence_stdout()
        return 0
    except KeyboardInterrupt:        # outputs are written atomically: nothing partial is left
        print("usd-retarget: interrupted", file=sys.stderr)
        return 130


def _silence_stdout() -> None:
    """Point stdout at the null device, so that the interpreter's last flush of a closed pipe
    raises nothing (Python's documented way for SIGPIPE)."""
    import os

    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):
        pass


def _format_warning(message, category, filename, lineno, line=None):
    return f"usd-retarget: warning: {message}\n"


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

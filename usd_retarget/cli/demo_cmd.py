"""Run the whole method on the bundled sample stages: transfer, segment, analyse, optimise, write.

Writes into DIR (default ./demo_output): camel_retargeted.usdc (the layer over the transferred
camel, camel_retargeted.target.usdc), report.json and plots/.
"""

from __future__ import annotations

import os
import pathlib

from .. import pipeline
from ..pipeline import stages
from .common import say
from .run_cmd import summarise

def default_samples(say=None) -> pathlib.Path:
    """./sample_stages when run from a checkout, else the one beside the package source (an
    editable install), else the generated copy in the cache (usd_retarget.samples.ensure: made
    once, by the same generator, after a plain `pip install`)."""
    from ..samples import FILES, ensure

    for folder in _checkouts():
        if all((folder / name).exists() for name in FILES):
            return folder
    return ensure(say=say)


def _checkouts() -> list[pathlib.Path]:
    """Where a checkout's sample_stages may be: the working folder's, and the package source's."""
    return [pathlib.Path.cwd() / "sample_stages", pathlib.Path(__file__).resolve().parents[2] / "sample_stages"]


def add_args(parser) -> None:
    parser.add_argument("-o", "--output", default="demo_output", metavar="DIR", help="output folder (default: demo_output)")
    parser.add_argument("--samples", help="the sample stages folder (default: ./sample_stages in a checkout, "
                                          "else a copy generated once into $USD_RETARGET_CACHE, "
                                          "~/.cache/usd-retarget by default)")
    parser.add_argument("--force", action="store_true", help="replace earlier demo outputs")
    parser.add_argument("--no-plots", action="store_true", help="skip the plots")
    parser.add_argument("--quiet", action="store_true", help="no progress or summary on stderr")


def run(args) -> int:
    from ..errors import StageError
    from ..usd.files import write_json_atomic

    samples = pathlib.Path(args.samples) if args.samples else default_samples(lambda t: say(args, t))
    source = samples / "quadruped_gallop.usdc"
    rest = samples / "camel_rest.usdc"
    markers = samples / "quadruped_camel_markers.json"
    for p in (source, rest, markers):
        if not p.exists():
            raise StageError("sample stage missing (leave out --samples to use the generated ones)", str(p))
    plots = not args.no_plots
    if plots and not stages.plotting_available():
        plots = False
        say(args, "plots skipped: matplotlib is not installed (pip install matplotlib, or the plots extra: pip install '.[plots]' in a checkout)")
    os.makedirs(args.output, exist_ok=True)
    out = os.path.join(args.output, "camel_retargeted.usdc")
    result = pipeline.retarget(str(source), None, out, target_rest=str(rest),
                               source_rest=str(samples / "quadruped_rest.usdc"), markers=str(markers),
                               force=args.force, progress=not args.quiet,
                               plots=os.path.join(args.output, "plots") if plots else None,
                               say=lambda t: say(args, t))
    write_json_atomic(os.path.join(args.output, "report.json"), result.report)
    summarise(args, result.report)
    return 0 if result.output else 1

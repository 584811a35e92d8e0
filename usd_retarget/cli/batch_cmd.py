"""Retarget many shots from one manifest on Dask: a local cluster by default, or --scheduler.

MANIFEST is JSON: {"shots": [{"name", "source", "source_rest"?, "target" | "target_rest",
"markers"?, "options"?}]}, with paths relative to the manifest and `run`'s option names in
"options". Each shot writes into DIR/<name>/; a shot whose output and stamp (input hashes and
options) match is skipped unless --force. The exit status is 0 when every shot is ok or
skipped, 1 when any failed (the report and DIR/summary.md say which and why), 2 for a bad
manifest.
"""

from __future__ import annotations

from .. import batch
from .common import check_report_path, finish, positive_int, say


def add_args(parser) -> None:
    parser.add_argument("manifest", help="the batch manifest (JSON)")
    parser.add_argument("-o", "--output", required=True, metavar="DIR", help="the folder for the shots")
    parser.add_argument("--workers", type=positive_int, metavar="N",
                        help="worker processes of the local cluster (default: the core count)")
    parser.add_argument("--scheduler", metavar="ADDRESS",
                        help="run on an existing Dask cluster (tcp://host:port); its workers must see the "
                             "manifest's paths and DIR")
    parser.add_argument("--force", action="store_true", help="redo shots whose outputs are up to date")
    parser.add_argument("--report", metavar="FILE.json", help="write the batch report as JSON")
    parser.add_argument("--quiet", action="store_true", help="no progress bar or per-shot lines")


def run(args) -> int:
    check_report_path(args, [args.manifest])
    report = batch.run_batch(args.manifest, args.output, workers=args.workers, scheduler=args.scheduler,
                             force=args.force, progress=not args.quiet, say=lambda t: say(args, t))
    finish(args, report)
    failed = [r for r in report["shots"] if r["status"] == "failed"]
    say(args, f"{len(report['shots'])} shots, {len(failed)} failed -> {args.output}")
    return 1 if failed else 0

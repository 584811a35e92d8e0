"""The CLI's process switches, on and off, side by side: the same command run alternately.

    OPENBLAS_NUM_THREADS=1 python tests/benchmarks/bench_process.py [--frames 240]
        [--subdivisions 1] [--command run|transfer] [--model com|articulated]
        [--variants on,off] [--repeats 2] [--keep DIR]

The CLI's main tunes its process (usd_retarget.cli.process: glibc's heap kept while the command
runs). This runs one command of bench_scale.py's case (the shared gallop subdivided and tiled
long; `run` onto the same clip scaled, or `transfer` onto the subdivided horse reference scaled)
as `python -m usd_retarget.cli`, each time in a fresh process, cycling through the variants:

* on: the defaults (the heap kept);
* off: USD_RETARGET_TUNE_PROCESS=0 (the process as it started);
* nohint: the defaults and NumPy's huge-page hint off (NUMPY_MADVISE_HUGEPAGE=0), to see whether
  the hint costs anything on the machine (docs/scale.md, "The kernel's huge pages").

Per run it prints the wall seconds, the child's peak RSS (wait4's ru_maxrss) and the command's
stage timings from its report; then per variant the minimum and the median.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

HERE = pathlib.Path(__file__).resolve()
ROOT = HERE.parents[2]
sys.path.insert(0, str(HERE.parent))

VARIANTS = {
    "on": {},
    "off": {"USD_RETARGET_TUNE_PROCESS": "0"},
    "nohint": {"NUMPY_MADVISE_HUGEPAGE": "0"},
}
CLEARED = ("USD_RETARGET_TUNE_PROCESS", "NUMPY_MADVISE_HUGEPAGE", "MALLOC_MMAP_MAX_", "MALLOC_TRIM_THRESHOLD_",
           "MALLOC_MMAP_THRESHOLD_", "MALLOC_TOP_PAD_", "GLIBC_TUNABLES")


def command(kind: str, case: dict, out: pathlib.Path, report: pathlib.Path, model: str) -> list[str]:
    cli = [sys.executable, "-m", "usd_retarget.cli"]
    if kind == "run":
        return cli + ["run", str(case["source"]), str(case["target"]), "-o", str(out), "--model", model,
                      "--force", "--quiet", "--report", str(report)]
    return cli + ["transfer", str(case["source"]), "--source-rest", str(case["rest"]),
                  "--target-rest", str(case["target_rest"]), "--markers", str(case["markers"]),
                  "-o", str(out), "--force", "--quiet", "--report", str(report)]


def measure(argv: list[str], variant: str, report: pathlib.Path) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in CLEARED}
    env.update(VARIANTS[variant], PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    t0 = time.perf_counter()
    proc = subprocess.Popen(argv, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    stderr = proc.stderr.read()
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode:
        raise SystemExit(f"{variant}: exit {proc.returncode}: {stderr.decode(errors='replace')[-500:]}")
    timings = json.loads(report.read_text()).get("timings", {})
    return {"wall": wall, "peak_gb": usage.ru_maxrss / 2**20, "stages": timings}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--frames", type=int, default=240)
    parser.add_argument("--subdivisions", type=int, default=1)
    parser.add_argument("--command", choices=["run", "transfer"], default="run")
    parser.add_argument("--model", choices=["com", "articulated"], default="com")
    parser.add_argument("--variants", default="on,off", help=f"comma-separated, of {', '.join(VARIANTS)}")
    parser.add_argument("--repeats", type=int, default=2, help="rounds of the variants, alternating")
    parser.add_argument("--keep", help="folder for the generated stages (kept; reused when present)")
    args = parser.parse_args(argv)
    variants = args.variants.split(",")
    unknown = set(variants) - set(VARIANTS)
    if unknown:
        parser.error(f"unknown variant {sorted(unknown)[0]!r}")
    from bench_scale import SHARED, make_case

    if not SHARED.is_dir():
        print(f"skipped: {SHARED} is absent")
        return 0
    folder = pathlib.Path(args.keep or tempfile.mkdtemp(prefix="bench_process_"))
    folder.mkdir(parents=True, exist_ok=True)
    try:
        case = make_case(folder, args.subdivisions, args.frames)
        out, report = folder / f"{args.command}_out.usdc", folder / f"{args.command}_report.json"
        argv_ = command(args.command, case, out, report, args.model)
        label = f"{args.command}{' --model ' + args.model if args.command == 'run' else ''} at " \
                f"{case['vertices']} x {args.frames}"
        print(f"{label}; transparent_hugepage: " + ", ".join(
            f"{name} {_thp(name)}" for name in ("enabled", "defrag")), flush=True)
        results: dict = {v: [] for v in variants}
        for round_ in range(args.repeats):
            for variant in variants:
                r = measure(argv_, variant, report)
                results[variant].append(r)
                stages = "  ".join(f"{k} {v:.1f}" for k, v in r["stages"].items())
                print(f"  round {round_ + 1} {variant:6s} {r['wall']:7.1f} s  peak {r['peak_gb']:5.2f} GB | {stages}",
                      flush=True)
        for variant in variants:
            walls, peaks = [r["wall"] for r in results[variant]], [r["peak_gb"] for r in results[variant]]
            print(f"{variant:6s} wall min {min(walls):7.1f} s, median {statistics.median(walls):7.1f} s; "
                  f"peak RSS min {min(peaks):5.2f} GB, max {max(peaks):5.2f} GB")
    finally:
        if not args.keep:
            shutil.rmtree(folder, ignore_errors=True)
    return 0


def _thp(name: str) -> str:
    try:
        text = pathlib.Path(f"/sys/kernel/mm/transparent_hugepage/{name}").read_text()
    except OSError:
        return "?"
    return text.split("[", 1)[1].split("]", 1)[0] if "[" in text else text.strip()


if __name__ == "__main__":
    sys.exit(main())

"""Contacts benchmark: the articulated model's `--contacts` modes against the plain and grounded
transfer, measured outside on the written files.

    python tests/benchmarks/bench_contacts.py [--segments 14]

Horse -> camel from ../shared/stages. Both transfers (`transfer --no-ground` and the default),
then `run --model articulated` on the grounded transfer with `--contacts none`, `penetration`
and `stance`, each in a fresh child process (its own peak RSS). Printed per output: P and L
(tests/physics_check.py: divergence-theorem COM, the written mesh, against the mass-scaled
source), the outside ground figures over every vertex near the initial target's ground (slide
p50/p90, penetration p95, stance float p95 in mm, flight residual in g), the optimiser's seconds
and the whole run's, and peak RSS.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import pathlib
import resource
import sys
import tempfile
import time

HERE = pathlib.Path(__file__).resolve()
sys.path.insert(0, str(HERE.parents[1]))
ROOT = HERE.parents[2]
SHARED = ROOT.parent / "shared" / "stages"


def _child(queue, args: dict) -> None:
    from usd_retarget import pipeline

    t0 = time.perf_counter()
    res = pipeline.retarget(str(SHARED / "horse_gallop.usdc"), args["target"], args["out"],
                            pipeline.RetargetOptions(segments=args["segments"], model="articulated",
                                                     contacts=args["contacts"]), progress=False)
    r = res.report
    queue.put((time.perf_counter() - t0, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
               {"optimise": r["timings"]["optimise"], "success": r["objective"]["success"],
                "outside": r["ground"]["outside"]}))


def _run(**args):
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    proc = ctx.Process(target=_child, args=(queue, args))
    proc.start()
    out = queue.get()
    proc.join()
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--segments", type=int, default=14)
    args = parser.parse_args()
    if not SHARED.exists():
        print(f"skipped: {SHARED} is absent")
        return
    from physics_check import angular_momentum_error, momentum_error, outside_figures_of_files
    from usd_retarget.cli import main as cli

    src = str(SHARED / "horse_gallop.usdc")
    with tempfile.TemporaryDirectory() as tmp:
        folder = pathlib.Path(tmp)
        base = [src, "--source-rest", str(SHARED / "horse_reference.usdc"), "--target-rest",
                str(SHARED / "camel_reference.usdc"), "--markers", str(SHARED / "horse_camel_markers.json"), "--quiet"]
        plain, grounded = folder / "plain.usdc", folder / "grounded.usdc"
        cli(["transfer", *base, "--no-ground", "-o", str(plain)])
        cli(["transfer", *base, "-o", str(grounded)])
        rows = [("plain transfer", plain, None), ("grounded transfer (input)", grounded, None)]
        for mode in ("none", "penetration", "stance"):
            out = folder / f"{mode}.usdc"
            seconds, rss, extra = _run(target=str(grounded), out=str(out), segments=args.segments, contacts=mode)
            rows.append((f"--contacts {mode}", out, (seconds, rss, extra)))
        print(f"horse -> camel, --segments {args.segments}, run --model articulated on the grounded transfer")
        print("| output | P | L | slide p50 / p90 mm | penetration p95 mm | float p95 mm | flight g | "
              "optimise s | run s | peak MB | converged |")
        print("|---|---|---|---|---|---|---|---|---|---|---|")
        for name, path, run in rows:
            p = momentum_error(src, str(path), True)["error_rms"]
            ang = angular_momentum_error(src, str(path), True)["error_rms"]
            f = outside_figures_of_files(str(grounded), str(path))["after"]
            timing = (f"{run[2]['optimise']:.1f} | {run[0]:.1f} | {run[1]:.0f} | {run[2]['success']}" if run
                      else " | | | ")
            print(f"| {name} | {p:.3f} | {ang:.3f} | {f['slide_p50_mm']:.1f} / {f['slide_p90_mm']:.1f} | "
                  f"{f['penetration_p95_mm']:.1f} | {f['stance_float_p95_mm']:.1f} | "
                  f"{f['flight_residual_mean_g']:.2f} | {timing} |")


if __name__ == "__main__":
    main()

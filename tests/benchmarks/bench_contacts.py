"""Contacts benchmark: the articulated model's `--contacts` modes and the COM model against the
plain and grounded transfer, measured outside on the written files.

    python tests/benchmarks/bench_contacts.py [--segments 14] [--also max_stretch=0.03,float_weight=0.005 ...]

Two shots: horse -> camel from ../shared/stages (`--segments 14`), and the known-contact sample
(sample_stages/quadruped_walk.usdc, feet exactly still in stance) -> the sample camel. Both
transfers (`transfer --no-ground` and the default),
then `run` on the grounded transfer: the COM model (the default) and `--model articulated` with
`--contacts none`, `penetration` and `stance`, each in a fresh child process (its own peak RSS). Printed per output: P and L
(tests/physics_check.py: divergence-theorem COM, the written mesh, against the mass-scaled
source; by central differences and by frame steps), the outside ground figures over every vertex near the initial target's ground (slide
p50/p90, penetration p95, stance float p95 in mm, flight residual in g), the optimiser's seconds
and the whole run's, peak RSS and the report's largest edge change; then how far the input's feet
are from planted within the plain transfer's float by one constant offset
(physics_check.planting_correction). Each `--also k=v,...` adds a
`--contacts stance` row with those RetargetOptions too (numbers as floats).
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
SAMPLES = ROOT / "sample_stages"


def _child(queue, args: dict) -> None:
    from usd_retarget import pipeline

    t0 = time.perf_counter()
    res = pipeline.retarget(args["source"], args["target"], args["out"],
                            pipeline.RetargetOptions(allow_unconverged=True, **args["options"]), progress=False)
    r = res.report
    queue.put((time.perf_counter() - t0, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
               {"optimise": r["timings"]["optimise"], "success": r["objective"]["success"],
                "outside": r["ground"]["outside"], "edge": r["deformation"]["max_edge_change"],
                "stances": r.get("contacts", {}).get("stance_from_source"),
                "planting": r.get("contacts", {}).get("planting"), "deform": r["timings"]["deform"],
                "periodic": r["periodic"]}))


def _run(source: str, target: str, out: str, **options):
    """run(source, target) -> out with RetargetOptions(**options) in a fresh child process:
    (seconds, peak RSS MB, {"optimise", "success", "outside"})."""
    args = {"source": source, "target": target, "out": out, "options": options}
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    proc = ctx.Process(target=_child, args=(queue, args))
    proc.start()
    out = queue.get()
    proc.join()
    return out


def shots(segments: int) -> list:
    """The benchmarked shots, as (key, title, source, source rest, target rest, markers, segments):
    the known-contact walk, and horse -> camel at `segments` when ../shared/stages is there."""
    out = [("walk", "the known-contact walk -> the sample camel", str(SAMPLES / "quadruped_walk.usdc"),
            str(SAMPLES / "quadruped_rest.usdc"), str(SAMPLES / "camel_rest.usdc"),
            str(SAMPLES / "quadruped_camel_markers.json"), None)]
    if SHARED.exists():
        out.append(("horse", f"horse -> camel, --segments {segments}", str(SHARED / "horse_gallop.usdc"),
                    str(SHARED / "horse_reference.usdc"), str(SHARED / "camel_reference.usdc"),
                    str(SHARED / "horse_camel_markers.json"), segments))
    else:
        print(f"horse -> camel skipped: {SHARED} is absent")
    return out


def transfers(src, source_rest, target_rest, markers, folder) -> tuple:
    """Both transfers of a shot into folder: (plain (`--no-ground`), grounded (the default))."""
    from usd_retarget.cli import main as cli

    base = [src, "--source-rest", source_rest, "--target-rest", target_rest, "--markers", markers, "--quiet"]
    plain, grounded = folder / "plain.usdc", folder / "grounded.usdc"
    cli(["transfer", *base, "--no-ground", "-o", str(plain)])
    cli(["transfer", *base, "-o", str(grounded)])
    return plain, grounded


def _shot(title, src, source_rest, target_rest, markers, segments, folder, periodic=True, also=()):
    from physics_check import angular_momentum_error, momentum_error, outside_figures_of_files, planting_correction

    plain, grounded = transfers(src, source_rest, target_rest, markers, folder)
    rows = [("plain transfer", plain, None), ("grounded transfer (input)", grounded, None)]
    runs = [(mode, {"model": "com"} if mode == "com" else {"model": "articulated", "contacts": mode})
            for mode in ("com", "none", "penetration", "stance")]
    for given in also:
        opts = dict((key, float(value)) for key, value in (kv.split("=") for kv in given.split(",") if kv))
        runs.append((f"stance {given}", {"model": "articulated", "contacts": "stance", **opts}))
    for k, (mode, model) in enumerate(runs):
        out = folder / f"run{k}.usdc"
        seconds, rss, extra = _run(src, str(grounded), str(out), segments=segments, **model)
        rows.append(("COM model (default)" if mode == "com" else f"articulated, --contacts {mode}", out,
                     (seconds, rss, extra)))
    print(f"\n{title}: run on the grounded transfer")
    print("| output | P | P by steps | L | slide p50 / p90 mm | penetration p95 mm | float p95 mm | flight g | "
          "optimise s | run s | peak MB | converged | edge |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    plain_float = None
    for name, path, run in rows:
        moment = momentum_error(src, str(path), periodic)
        p, p_step = moment["error_rms"], moment["step_error_rms"]
        ang = angular_momentum_error(src, str(path), periodic)["error_rms"]
        f = outside_figures_of_files(str(grounded), str(path))["after"]
        plain_float = f["stance_float_p95_mm"] if plain_float is None else plain_float      # the first row's
        flight = "—" if f["flight_residual_mean_g"] is None else f"{f['flight_residual_mean_g']:.3f}"
        timing = (f"{run[2]['optimise']:.1f} | {run[0]:.1f} | {run[1]:.0f} | {run[2]['success']} | "
                  f"{100 * run[2]['edge']:.1f} %" if run else " | | | | ")
        slide = ("—" if f["slide_p50_mm"] is None else
                 f"{f['slide_p50_mm']:.2f} / {f['slide_p90_mm']:.2f}")
        print(f"| {name} | {p:.3f} | {p_step:.3f} | {ang:.3f} | {slide} | "
              f"{f['penetration_p95_mm']:.2f} | {f['stance_float_p95_mm']:.2f} | {flight} | {timing} |")
    need = planting_correction(str(grounded), plain_float)
    print(f"\nThe input's feet against the plain transfer's float ({plain_float:.2f} mm): after the best constant "
          f"offset ({need['offset_mm']:.1f} mm) every frame on or above the ground and every stance frame within "
          f"it still needs {need['largest_mm']:.1f} mm at most, RMS {need['rms_mm']:.1f} mm, over 5 mm in "
          f"{need['frames_over_5mm']} of {need['frames']} frames (physics_check.planting_correction): what "
          "must come from the legs or the body, frame by frame.")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--segments", type=int, default=14, help="for horse -> camel")
    parser.add_argument("--also", action="append", default=[], metavar="K=V,...",
                        help="one more --contacts stance row with these options (repeatable)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        for key, title, *files, segments in shots(args.segments):
            (pathlib.Path(tmp) / key).mkdir()
            _shot(title, *files, segments, pathlib.Path(tmp) / key, also=args.also)


if __name__ == "__main__":
    main()

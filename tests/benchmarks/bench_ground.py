"""Ground benchmark: what the ground costs, in the `ground` analysis and in `run`.

    python tests/benchmarks/bench_ground.py [--skip-long]

Each measurement runs in a fresh child process, so its peak RSS is its own. Printed:

- `ground` analysis (with --plant) on the shared gallop at 48 frames and tiled to 480: seconds,
  peak RSS, and the time per frame (linear in frames when the two agree);
- `run` with the ground (its default; admm runs as socp then) against `--no-ground`, in one run
  each: the samples (transfer shortcut), horse -> camel and the 480-frame tiled sample
  quadruped. For each, the seconds in all and in the optimiser, the ratio, peak RSS, and the
  ground figures of the written mesh (skate p95, ballistic residual).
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


def _child(queue, kind: str, args: dict) -> None:
    import usd_retarget  # noqa: F401
    from usd_retarget import pipeline

    t0 = time.perf_counter()
    if kind == "ground":
        res = pipeline.ground_stage(args["stage"], args["out"], k=args.get("k"), plant=True)
        extra = {"frames": res.report["ground"]["contact_frames"] + res.report["ground"]["flight_frames"],
                 "skate": (res.report["ground"]["before"]["skate_p95"], res.report["ground"]["after"]["skate_p95"])}
    else:
        options = pipeline.RetargetOptions(segments=args.get("k"), ground=args["ground"])
        res = pipeline.retarget(args["source"], args.get("target"), args["out"], options,
                                target_rest=args.get("rest"), source_rest=args.get("source_rest"),
                                markers=args.get("markers"), progress=False)
        r = res.report
        g = r["ground"]
        extra = {"optimise": r["timings"]["optimise"], "method": r["objective"]["method"],
                 "success": r["objective"]["success"], "momentum": (r["momentum"]["before"]["total_rms"],
                                                                    r["momentum"]["after"]["total_rms"]),
                 "skate": g and g["after"]["skate_p95"],
                 "ballistic": g and g["after"]["ballistic_residual"]["mean"]}
    queue.put((time.perf_counter() - t0, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, extra))


def measure(kind: str, **args):
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    proc = ctx.Process(target=_child, args=(queue, kind, args))
    proc.start()
    out = queue.get()
    proc.join()
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--skip-long", action="store_true", help="leave out the 480-frame cases")
    args = parser.parse_args(argv)
    folder = pathlib.Path(tempfile.mkdtemp(prefix="bench_ground_"))
    from conftest import horse_variant
    from usd_retarget.usd.reading import read_animation

    print("ground --plant (analysis, planting, writing)")
    if SHARED.is_dir():
        horse = read_animation(SHARED / "horse_gallop.usdc")
        stages = {48: str(SHARED / "horse_gallop.usdc")}
        if not args.skip_long:
            stages[480] = str(horse_variant(folder / "horse480.usdc", horse, tile=10, prim="/Horse/Mesh"))
        for frames, stage in stages.items():
            seconds, rss, extra = measure("ground", stage=stage, out=str(folder / f"ground{frames}.usda"), k=14)
            print(f"  horse {frames:>4} frames: {seconds:6.2f} s, {1000 * seconds / frames:6.1f} ms/frame, "
                  f"peak RSS {rss:6.0f} MB, skate p95 {100 * extra['skate'][0]:.2f} -> {100 * extra['skate'][1]:.2f} cm")
    print("run with the ground (default) / --no-ground")
    cases = {"samples": dict(source=str(SAMPLES / "quadruped_gallop.usdc"), rest=str(SAMPLES / "camel_rest.usdc"),
                             source_rest=str(SAMPLES / "quadruped_rest.usdc"),
                             markers=str(SAMPLES / "quadruped_camel_markers.json"))}
    if SHARED.is_dir():
        cases["horse -> camel"] = dict(source=str(SHARED / "horse_gallop.usdc"), rest=str(SHARED / "camel_reference.usdc"),
                                       source_rest=str(SHARED / "horse_reference.usdc"),
                                       markers=str(SHARED / "horse_camel_markers.json"), k=14)
    if not args.skip_long:
        quad = read_animation(SAMPLES / "quadruped_gallop.usdc")
        src = horse_variant(folder / "q480_src.usdc", quad, tile=10, prim="/Source/Mesh")
        tgt = horse_variant(folder / "q480_tgt.usdc", quad, scale=1.5, roll=6, tile=10, prim="/Target/Mesh")
        cases["sample quadruped 480 frames"] = dict(source=str(src), target=str(tgt))
    for name, kw in cases.items():
        rows = {}
        for ground in (True, False):
            rows[ground] = measure("run", out=str(folder / f"{name.replace(' ', '_')}_{ground}.usda"), ground=ground, **kw)
        (s1, m1, e1), (s0, m0, e0) = rows[True], rows[False]
        print(f"  {name}: ground {s1:6.1f} s (optimise {e1['optimise']:5.1f} s, {e1['method']}, peak {m1:5.0f} MB) | "
              f"no ground {s0:6.1f} s (optimise {e0['optimise']:5.1f} s, {e0['method']}, peak {m0:5.0f} MB) | "
              f"ratio {s1 / s0:4.2f}")
        skate = "-" if e1["skate"] is None else f"{100 * e1['skate']:.2f} cm"
        ballistic = "-" if e1["ballistic"] is None else f"{e1['ballistic']:.2f} g"
        print(f"    momentum RMS {e1['momentum'][0]:.3g} -> {e1['momentum'][1]:.3g} (ground) vs "
              f"{e0['momentum'][0]:.3g} -> {e0['momentum'][1]:.3g} (no ground) kg*m/s; with the ground: skate p95 "
              f"{skate}, ballistic residual {ballistic}; success {e1['success']}/{e0['success']}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

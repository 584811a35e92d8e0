"""End-to-end benchmark: `run` on the sample stages and on Sumner's horse gallop -> camel.

    python tests/benchmarks/bench_retarget.py [--skip-horse] [--out DIR]

Prints, per case: seconds per stage, J before/after, the total-momentum RMS error before and
after (target: after <= half of before), constraint violations, the largest edge change
(target: < 10 %), and the paper's observation: movement amplitude and COM speeds of the source,
the initial target and the optimised target.
"""

from __future__ import annotations

import argparse
import hashlib
import pathlib
import sys
import tempfile
import time

import usd_retarget  # noqa: F401
from usd_retarget import pipeline

ROOT = pathlib.Path(__file__).resolve().parents[2]
SHARED = ROOT.parent / "shared" / "stages"
SAMPLES = ROOT / "sample_stages"


def digest(path) -> str:
    return hashlib.sha256(pathlib.Path(path).read_bytes()).hexdigest()


def case(name, source, rest, source_rest, markers, out, segments=None):
    inputs = [source, rest, source_rest, markers]
    before = {p: digest(p) for p in inputs}
    t0 = time.perf_counter()
    res = pipeline.retarget(str(source), None, str(out), target_rest=str(rest), source_rest=str(source_rest),
                            markers=str(markers), options=pipeline.RetargetOptions(segments=segments), progress=False, force=True,
                            plots=str(out.parent / f"{name}_plots"))
    total = time.perf_counter() - t0
    r = res.report
    target_file = out.with_suffix(".target.usdc")
    target_digest = digest(target_file)
    print(f"\n== {name}: {r['frames']} frames, target {r['segments']['count']} segments, "
          f"{r['objective']['variables']} variables, {total:.1f} s in all")
    print("  seconds: " + ", ".join(f"{k} {v:.2f}" for k, v in r["timings"].items()))
    o, m, c, d = r["objective"], r["momentum"], r["constraints"], r["deformation"]
    print(f"  J {o['initial']:.6g} -> {o['final']:.6g} ({o['iterations']} iterations, success {o['success']})")
    print(f"  total momentum RMS {m['before']['total_rms']:.4g} -> {m['after']['total_rms']:.4g} kg*m/s "
          f"(relative {m['before']['total_relative']:.3f} -> {m['after']['total_relative']:.3f}; "
          f"ratio {m['after']['total_rms'] / m['before']['total_rms']:.3f}, target <= 0.5)")
    print(f"  segment momentum RMS {m['before']['segment_rms']:.4g} -> {m['after']['segment_rms']:.4g} kg*m/s")
    print(f"  violations: length {c['max_length_violation']:.2g} (fraction of d0 beyond eps), speed "
          f"{c['max_speed_violation']:.2g} m/s, offset {c['max_offset_violation']:.2g}")
    print(f"  edge change: max {100 * d['max_edge_change']:.2f} % (target < 10 %), p99 {100 * d['edge_change_p99']:.2f} %")
    print(f"  masses: source {r['mass']['source_total']:.3f} kg, target {r['mass']['target_total']:.3f} kg")
    print("  motion (amplitude = mean COM path size; speeds = mean segment COM speed):")
    for key in ("source", "initial_target", "optimised_target"):
        mo = r["motion"][key]
        print(f"    {key:<17} amplitude {mo['amplitude_mean']:.4f} m ({mo['amplitude_relative_to_height']:.3f} x height), "
              f"speed {mo['mean_com_speed']:.3f} m/s (max {mo['max_com_speed']:.3f}; "
              f"{mo['speed_relative_to_height']:.3f} heights/s), body COM {mo['body_com_speed_mean']:.3f} m/s")
    print(f"  inputs unchanged: {all(digest(p) == h for p, h in before.items())}; "
          f"target file unchanged after writing: {digest(target_file) == target_digest}")
    print(f"  plots: {out.parent / (name + '_plots')}")
    return r


def main(argv=None) -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--skip-horse", action="store_true")
    parser.add_argument("--out", help="folder for the outputs (default: a temporary one)")
    args = parser.parse_args(argv)
    folder = pathlib.Path(args.out or tempfile.mkdtemp(prefix="bench_retarget_"))
    folder.mkdir(parents=True, exist_ok=True)
    case("samples", SAMPLES / "quadruped_gallop.usdc", SAMPLES / "camel_rest.usdc",
         SAMPLES / "quadruped_rest.usdc", SAMPLES / "quadruped_camel_markers.json", folder / "samples.usda")
    if not args.skip_horse and SHARED.is_dir():
        case("horse_camel", SHARED / "horse_gallop.usdc", SHARED / "camel_reference.usdc",
             SHARED / "horse_reference.usdc", SHARED / "horse_camel_markers.json", folder / "horse_camel.usda",
             segments=14)
    return 0


if __name__ == "__main__":
    sys.exit(main())

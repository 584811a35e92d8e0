"""The physical-truth rule on written files, by an outside measure (tests/physics_check.py).

For each case the whole-body momentum error against the velocity-matched source is measured on
the initial target and on the written output (divergence-theorem COM of the mesh's own
triangles, central differences), not on the optimiser's variables. The rule: where the initial
error is above 5 % of the source's RMS momentum it at least halves; below that it grows by no
more than 1 % of the source's RMS.

    OPENBLAS_NUM_THREADS=1 python tests/benchmarks/bench_physics.py [--out DIR] [--cases a,b]

Cases: samples (quadruped -> camel, the demo), horse_camel (default K), horse_camel_k14,
horse_variant (the horse onto a 1.5x copy of itself rolled by 6 frames), horse_travelling (the
same copy travelling at 2 units/s along its heading; momenta about each travel path). Prints, per case,
seconds, peak RSS, the before/after errors, the segment term on the mesh, pair distances and
the per-limb motion table.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import resource
import sys
import time
import warnings

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE.parents[1]))

from physics_check import momentum_error  # noqa: E402

SAMPLES = HERE.parents[1] / "sample_stages"
SHARED = HERE.parents[2] / "shared" / "stages"


def horse_variant(out: pathlib.Path, **variant) -> pathlib.Path:
    """The shared horse gallop varied (conftest.horse_variant: scale, roll, travel, ...) as a stage of its own."""
    from conftest import horse_variant as write_variant
    from usd_retarget.usd.reading import read_animation

    return write_variant(out, read_animation(str(SHARED / "horse_gallop.usdc")), prim="/HorseVariant/Mesh", **variant)


def run_case(name: str, out: pathlib.Path) -> dict:
    from usd_retarget import pipeline

    out.mkdir(parents=True, exist_ok=True)
    kw, inputs = {}, {}
    if name == "samples":
        source = SAMPLES / "quadruped_gallop.usdc"
        target = None
        inputs = dict(target_rest=str(SAMPLES / "camel_rest.usdc"), source_rest=str(SAMPLES / "quadruped_rest.usdc"),
                      markers=str(SAMPLES / "quadruped_camel_markers.json"))
    elif name.startswith("horse_camel"):
        source = SHARED / "horse_gallop.usdc"
        target = out / "camel_from_transfer.usdc"
        if not target.exists():
            pipeline.transfer_stage(str(source), str(SHARED / "horse_reference.usdc"),
                                    str(SHARED / "camel_reference.usdc"), str(target),
                                    markers_path=str(SHARED / "horse_camel_markers.json"), progress=False)
        if name.endswith("k14"):
            kw["segments"] = 14
    elif name in ("horse_variant", "horse_travelling"):
        source = SHARED / "horse_gallop.usdc"
        target = out / f"{name}.usdc"
        travel = (0.0, 0.0, 2.0) if name == "horse_travelling" else (0.0, 0.0, 0.0)
        if not target.exists():
            horse_variant(target, scale=1.5, roll=6, travel=travel)
    else:
        raise SystemExit(f"unknown case {name}")
    output = out / f"{name}.usda"
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = pipeline.retarget(str(source), str(target) if target else None, str(output),
                                   pipeline.RetargetOptions(allow_unconverged=True, **kw), force=True,
                                   progress=False, **inputs)
    seconds = time.perf_counter() - t0
    r = result.report
    initial = r["target"]["stage"]
    before = momentum_error(str(source), initial, periodic=r["periodic"])
    after = momentum_error(str(source), str(output), periodic=r["periodic"])
    src_rms = before["source_rms"]
    b, a = before["error_rms"], after["error_rms"]
    rule = a <= 0.5 * b if b > 0.05 * src_rms else a <= b + 0.01 * src_rms
    return {"case": name, "seconds": seconds, "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "success": r["objective"]["success"], "message": r["objective"]["message"],
            "pairing": r["segments"]["pairing"], "segments": r["segments"]["count"],
            "outside_before": b, "outside_after": a, "source_rms": src_rms,
            "rule_limit": 0.5 * b if b > 0.05 * src_rms else b + 0.01 * src_rms, "rule_holds": bool(rule),
            "report_before": r["momentum"]["before"], "report_after": r["momentum"]["after"],
            "report_optimiser": r["momentum"]["optimiser"], "agreement": r["momentum"]["agreement"],
            "deformation": r["deformation"], "timings": r["timings"], "travel": r["travel"],
            "pair_distance": r["segments"]["pair_distance"], "match": r["segments"]["match"],
            "motion": r["motion"], "constraints": {k: v for k, v in r["constraints"].items() if k != "speed_bounds"}}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="/tmp/bench_physics")
    ap.add_argument("--cases", default="samples,horse_camel,horse_camel_k14,horse_variant,horse_travelling")
    ap.add_argument("--json", help="write all figures to this JSON file")
    args = ap.parse_args(argv)
    rows = []
    for name in args.cases.split(","):
        if name != "samples" and not SHARED.is_dir():
            print(f"{name}: skipped (../shared/stages is absent)")
            continue
        row = run_case(name, pathlib.Path(args.out))
        rows.append(row)
        print(f"\n== {name}: {row['seconds']:.1f} s, peak RSS {row['peak_rss_mb']:.0f} MB, success {row['success']}, "
              f"{row['segments']} segments, {row['pairing']}")
        print(f"   outside measure (kg*m/s): before {row['outside_before']:.4f} -> after {row['outside_after']:.4f} "
              f"(limit {row['rule_limit']:.4f}, source RMS {row['source_rms']:.3f}): rule "
              f"{'holds' if row['rule_holds'] else 'FAILS'}")
        rb, ra, ro = row["report_before"], row["report_after"], row["report_optimiser"]
        print(f"   report total  {rb['total_rms']:.4f} -> {ra['total_rms']:.4f} (optimiser {ro['total_rms']:.4f})")
        print(f"   report segment {rb['segment_rms']:.4f} -> {ra['segment_rms']:.4f} (optimiser {ro['segment_rms']:.4f}); "
              f"fall {100 * (1 - ra['segment_rms'] / rb['segment_rms']):.1f} %")
        d = row["deformation"]
        print(f"   mesh COM vs optimum: body {100 * d['body_com_error_relative_to_height']:.2e} % of height, "
              f"segments {100 * d['segment_com_error_relative_to_height']:.2e} % ({d['com_passes']} passes); "
              f"edge change max {100 * d['max_edge_change']:.2f} %, p99 {100 * d['edge_change_p99']:.2f} %")
        dist = [v for v in row["pair_distance"].values() if v is not None]
        print(f"   pairs: {len(dist)} with a partner, max distance in the body box {max(dist, default=0):.3f}, "
              f"within 0.2: {sum(v <= 0.2 for v in dist)}")
        print("   per segment (speed m/s / path m): source | initial | optimised")
        for seg, t in row["motion"]["segments"].items():
            s = t["source"]
            src = f"{s['speed']:.3f}/{s['path']:.3f}" if s else "  -  "
            print(f"     {seg} <- {t['source_segment']}: {src} | {t['initial']['speed']:.3f}/{t['initial']['path']:.3f}"
                  f" | {t['optimised']['speed']:.3f}/{t['optimised']['path']:.3f}")
        tr = row["travel"]
        print(f"   travel ({tr['mode']}, m/s): source {tr['source']['speed']:.4f}, target before "
              f"{tr['target_before']['speed']:.4f}, requested {tr['requested']['speed']:.4f}, after "
              f"{tr['target_after']['speed']:.4f}")
        print(f"   timings {json.dumps({k: round(v, 2) for k, v in row['timings'].items()})}")
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(rows, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The shot matrix side by side: the default (the COM model) against the articulated model with
`--contacts stance --plant`, on the cases of tests/test_shots.py, measured outside on the
written files.

    python tests/benchmarks/bench_matrix.py [--plant-mm 8] [--case NAME ...] [--also K=V,...]

The cases are the shot matrix's variants of the shared horse (scaled, rolled, travelling, cut
short; conftest.horse_variant), each run with its --travel and the ground's terms. The
480-frame case on the sample quadruped runs only when named with --case (the matrix runs it
without the ground); --in-phase adds three with the target in the source's phase (IN_PHASE: the
matrix rolls every target by a quarter or an eighth of the cycle, where a transfer keeps the
source's footfalls). Each row, in a fresh child process (bench_contacts._run): seconds, whether
it converged, P before → after against the mass-scaled source (tests/physics_check.py) and
whether it meets the physical-truth rule (halved where it starts above 5 % of the source's RMS),
L the same (halved where it starts above 5 % of the goal's), the outside slide p90 and
penetration p95 against issue 25's bars (max(5 mm, 1.2× the input's), max(2 mm, the input's +
1 mm)), the float p95 and flight residual against the input's, and the largest edge change.
--also adds the articulated run with more RetargetOptions fields (repeatable). Skipped without
../shared/stages.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import tempfile

HERE = pathlib.Path(__file__).resolve()
sys.path.insert(0, str(HERE.parents[1]))
sys.path.insert(0, str(HERE.parent))


#: cases whose target keeps the source's phase, as a transfer's does (the matrix rolls every target)
IN_PHASE = {
    "in_phase_scaled": ({}, {"scale": 1.5}, "keep", "target"),
    "in_phase_travelling": ({"travel": (0.0, 0.0, 2.0)}, {"scale": 1.5, "travel": (0.0, 0.0, 3.0)}, "keep", "target"),
    "in_phase_not_looping": ({"frames": 30}, {"scale": 1.5, "frames": 30}, "keep", "target"),
}


def _row(name, label, source, target, run) -> tuple:
    """The table row and the bars it meets ({bar: bool})."""
    from physics_check import angular_momentum_error, momentum_error

    seconds, rss, extra = run
    out, periodic = extra["out"], extra["periodic"]
    mb, ma = momentum_error(source, target, periodic), momentum_error(source, out, periodic)
    lb, la = angular_momentum_error(source, target, periodic), angular_momentum_error(source, out, periodic)
    bars = {"converged": bool(extra["success"])}
    if mb["error_rms"] > 0.05 * mb["source_rms"]:
        bars["P"] = ma["error_rms"] <= 0.5 * mb["error_rms"]
    else:
        bars["P"] = ma["error_rms"] <= mb["error_rms"] + 0.01 * mb["source_rms"]
    bars["L"] = la["error_rms"] <= 0.5 * lb["error_rms"] if lb["error_rms"] > 0.05 * lb["goal_rms"] else True
    g = extra["outside"]
    i, a = g["initial"], g["after"]
    bars["slide"] = (a["slide_p90_mm"] or 0.0) <= max(5.0, 1.2 * (i["slide_p90_mm"] or 0.0))
    bars["penetration"] = a["penetration_p95_mm"] <= max(2.0, i["penetration_p95_mm"] + 1.0)
    bars["float"] = a["stance_float_p95_mm"] <= i["stance_float_p95_mm"]
    flight = "—"
    if i["flight_residual_mean_g"] is not None:
        bars["flight"] = a["flight_residual_mean_g"] <= i["flight_residual_mean_g"]
        flight = f"{i['flight_residual_mean_g']:.3f} → {a['flight_residual_mean_g']:.3f}"

    def mark(key):
        return "" if bars.get(key, True) else " ✗"

    s90 = "—" if a["slide_p90_mm"] is None else f"{a['slide_p90_mm']:.1f}"
    return (f"| {name} | {label} | {seconds:.1f} | {bars['converged']} | "
            f"{mb['error_rms']:.2f} → {ma['error_rms']:.2f}{mark('P')} | {lb['error_rms']:.2f} → {la['error_rms']:.2f}{mark('L')} | "
            f"{i['slide_p90_mm'] or 0:.1f} → {s90}{mark('slide')} | "
            f"{i['penetration_p95_mm']:.1f} → {a['penetration_p95_mm']:.1f}{mark('penetration')} | "
            f"{i['stance_float_p95_mm']:.1f} → {a['stance_float_p95_mm']:.1f}{mark('float')} | {flight}{mark('flight')} | "
            f"{100 * extra['edge']:.1f} % |"), bars


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--plant-mm", type=float, default=8.0, help="--plant for the articulated runs, in mm")
    parser.add_argument("--case", action="append", default=None, help="a case of tests/test_shots.py (repeatable; "
                                                                      "default: every case but the 480-frame one)")
    parser.add_argument("--in-phase", action="store_true", help="also IN_PHASE: the matrix's variants without the "
                                                                   "roll (the target's footfalls the source's)")
    parser.add_argument("--also", action="append", default=[], metavar="K=V,...",
                        help="another articulated run with these RetargetOptions fields")
    args = parser.parse_args()
    from bench_contacts import SHARED, _run
    from bench_scale import _option_value
    from conftest import SAMPLES, horse_variant
    from test_shots import CASES, LONG
    from usd_retarget.usd.reading import read_animation

    if not SHARED.exists():
        print(f"skipped: {SHARED} is absent")
        return
    cases = {**CASES, **IN_PHASE}
    names = list(dict.fromkeys((args.case or [n for n in CASES if n not in LONG])
                               + (list(IN_PHASE) if args.in_phase else [])))
    runs = [("COM model (default)", {})]
    stance = {"model": "articulated", "contacts": "stance", "plant": 1e-3 * args.plant_mm}
    runs.append((f"articulated, --contacts stance --plant {1e-3 * args.plant_mm:g}", stance))
    for given in args.also:
        extra = {k: _option_value(v) for k, v in (kv.split("=") for kv in given.split(",") if kv)}
        runs.append((f"articulated … {given}", {**stance, **extra}))
    base = read_animation(SHARED / "horse_gallop.usdc")
    print("| case | run | s | converged | P before → after | L before → after | slide p90 mm | penetration p95 mm "
          "| float p95 mm | flight g | edge |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    met = {label: {} for label, _ in runs}
    with tempfile.TemporaryDirectory() as tmp:
        for name in names:
            src_kw, tgt_kw, travel, _ = cases[name]
            folder = pathlib.Path(tmp) / name
            folder.mkdir()
            clip = read_animation(SAMPLES / "quadruped_gallop.usdc") if name in LONG else base
            source = str(horse_variant(folder / "source.usdc", clip, prim="/Source/Mesh", **src_kw))
            target = str(horse_variant(folder / "target.usdc", clip, prim="/Target/Mesh", **tgt_kw))
            for k, (label, options) in enumerate(runs):
                out = str(folder / f"run{k}.usda")
                run = _run(source, target, out, travel=travel, **options)
                run[2]["out"] = out
                text, bars = _row(name, label, source, target, run)
                print(text, flush=True)
                for bar, ok in bars.items():
                    met[label].setdefault(bar, []).append(ok)
    print("\nCases meeting each bar (float and flight: no worse than the input's):")
    for label, bars in met.items():
        print(f"- {label}: " + ", ".join(f"{bar} {sum(v)}/{len(v)}" for bar, v in bars.items()))


if __name__ == "__main__":
    main()

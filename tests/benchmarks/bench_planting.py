"""Planting by the legs (`run --model articulated --contacts stance --plant CAP`, experimental)
against the same run without it and the plain transfer, measured outside on the written files.

    python tests/benchmarks/bench_planting.py [--segments 14] [--cap-mm 8] [--walk-cap-mm 4]
                                              [--ballistic-weight 0.07 ...] [--shots walk,horse,clip,variant]

Shots (--shots, default walk,horse): the known-contact walk (sample_stages/quadruped_walk.usdc) ->
the sample camel; horse -> camel from ../shared/stages; clip: a grounded non-cyclic clip, the
gallop's first 30 frames, -> camel; each from its grounded transfer; variant: a shot the defaults
were not tuned on, the shared horse subdivided twice onto its 1.5x copy rolled by 6 frames
(bench_scale.make_case, 48 frames; run on the copy itself, so its "input" row is the copy). The
last three need ../shared/stages. Rows: the input (the plain transfer where there is one), `--contacts
stance` and `--contacts stance --plant` (horse: at each --ballistic-weight, default the run's
and 0.07). Each row: P and L (tests/physics_check.py: divergence-theorem COM, against the
mass-scaled source), the outside ground figures against the input's ground (the grounded
transfer's), the largest edge change against it, and for a run its deform stage's seconds (where
the planting runs), peak RSS and what the report's contacts.planting says.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import tempfile

HERE = pathlib.Path(__file__).resolve()
sys.path.insert(0, str(HERE.parents[1]))
sys.path.insert(0, str(HERE.parent))


def _planting_note(planting) -> str:
    if not planting:
        return ""
    legs = planting["legs"].values()
    return (f"offset {1e3 * planting['offset_m']:.1f} mm, corrections ≤ "
            f"{1e3 * max(leg['max_correction_m'] for leg in legs):.1f} mm in {planting['frames_solved']} frames, "
            f"strain ≤ {100 * planting['max_field_strain']:.1f} %, {len(planting['frames_limited'])} frames held back")


def _table(title, src, initial, rows) -> None:
    import numpy as np

    from physics_check import angular_momentum_error, momentum_error, outside_figures_of_files
    from usd_retarget.geometry.deformation import edge_change_figures
    from usd_retarget.usd.reading import read_animation

    periodic = next((run[2]["periodic"] for _, _, run in rows if run), True)
    first = read_animation(str(initial))
    start, tri = np.asarray(first.points_m, np.float64), first.triangles
    print(f"\n{title}: P, L, outside figures against the input's ground")
    print("| output | P | L | slide p50 / p90 mm | penetration p95 mm | float p95 mm | flight g | edge | deform s | "
          "peak MB | planting |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for name, path, run in rows:
        p = momentum_error(src, str(path), periodic)["error_rms"]
        ang = angular_momentum_error(src, str(path), periodic)["error_rms"]
        f = outside_figures_of_files(str(initial), str(path))["after"]
        edge = edge_change_figures(start, np.asarray(read_animation(str(path)).points_m, np.float64), tri)[0]
        slide = "—" if f["slide_p50_mm"] is None else f"{f['slide_p50_mm']:.2f} / {f['slide_p90_mm']:.2f}"
        flight = "—" if f["flight_residual_mean_g"] is None else f"{f['flight_residual_mean_g']:.4f}"
        extra = (f"{run[2]['deform']:.1f} | {run[1]:.0f} | {_planting_note(run[2]['planting'])}"
                 + ("" if run[2]["success"] else " (not converged)") if run else " | | ")
        print(f"| {name} | {p:.3f} | {ang:.3f} | {slide} | {f['penetration_p95_mm']:.2f} | "
              f"{f['stance_float_p95_mm']:.2f} | {flight} | {100 * edge:.1f} % | {extra} |")


def _runs(src, initial, folder, segments, weights, cap) -> list:
    from bench_contacts import _run

    rows = []
    for w in weights:
        weight = {} if w is None else {"ballistic_weight": w}
        label = "" if w is None else f", --ballistic-weight {w:g}"
        for name, plant in (("stance", None), ("planted", cap)):
            out = folder / f"{name}_{w}.usdc"
            extra = {} if plant is None else {"plant": plant}
            run = _run(src, str(initial), str(out), model="articulated", contacts="stance", segments=segments,
                       **weight, **extra)
            rows.append((f"--contacts stance{label}" + (f" --plant {plant:g}" if plant else ""), out, run))
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--segments", type=int, default=14, help="for horse -> camel")
    parser.add_argument("--cap-mm", type=float, default=8.0, help="horse -> camel, the clip and the variant: a stance "
                                                                  "frame's lowest leg at most this high")
    parser.add_argument("--walk-cap-mm", type=float, default=4.0, help="the same for the walk")
    parser.add_argument("--ballistic-weight", type=float, action="append", default=None,
                        help="horse -> camel (repeatable; default the run's own and 0.07)")
    parser.add_argument("--shots", default="walk,horse", help="which shots, comma-separated (walk, horse, clip, "
                                                                 "variant; the variant takes about 2 minutes)")
    args = parser.parse_args()
    from bench_contacts import SHARED, shots, transfers

    chosen = args.shots.split(",")
    with tempfile.TemporaryDirectory() as tmp:
        listed = {key: rest for key, *rest in shots(args.segments)}
        if "clip" in chosen and "horse" in listed:
            from conftest import horse_variant
            from usd_retarget.usd.reading import read_animation

            folder = pathlib.Path(tmp) / "clip_source"
            folder.mkdir()
            source = horse_variant(folder / "gallop30.usdc", read_animation(SHARED / "horse_gallop.usdc"),
                                   prim="/Horse/Mesh", frames=30)
            title, _, *files = listed["horse"]
            listed["clip"] = [f"the gallop's first 30 frames (not looping) -> camel, --segments {args.segments}",
                              str(source), *files]
        for key in chosen:
            if key not in listed or key == "variant":
                continue
            title, src, source_rest, target_rest, markers, segments = listed[key]
            folder = pathlib.Path(tmp) / key
            folder.mkdir()
            walk = key == "walk"
            plain, grounded = transfers(src, source_rest, target_rest, markers, folder)
            weights = [None] if walk else [None] + (args.ballistic_weight or [0.07])
            rows = _runs(src, grounded, folder, segments, weights, 1e-3 * (args.walk_cap_mm if walk else args.cap_mm))
            _table(title, src, grounded, [("plain transfer", plain, None)] + rows)
        if "variant" in chosen and SHARED.exists():
            from bench_scale import make_case

            folder = pathlib.Path(tmp) / "variant"
            folder.mkdir()
            case = make_case(folder, 2, 48)
            rows = _runs(str(case["source"]), case["target"], folder, None, [None], 1e-3 * args.cap_mm)
            _table(f"the horse subdivided twice ({case['vertices']} vertices) onto its 1.5x copy rolled by 6 frames",
                   str(case["source"]), case["target"], [("input (the copy)", case["target"], None)] + rows)


if __name__ == "__main__":
    main()

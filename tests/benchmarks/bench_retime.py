"""Froude retiming on every outside axis: the retimed outputs against their input, retimed.

    python tests/benchmarks/bench_retime.py [--sizes 0.5,2,4] [--models com,articulated]

The variants are test_retime.py's: the shared horse gallop onto the horse scaled by each size
(mass by the cube) and rolled 6 frames (a quarter of the gallop's phase, so that the input is
far from the goal), and the 2x horse with both travelling at 2 units/s (the target at 2x that).
Each is run with `--retime froude` and each model, in a fresh child process (its own peak RSS).

The input is the initial target played k times slower (its own time codes t0 + k (t − t0)):
the same mesh on the output's timeline, so that both are measured against one ground and one
belt. Printed per row, all outside on the written file (tests/physics_check.py): P against the
Froude goal (kg·m/s, by central differences and by frame steps), L against the Froude goal
(kg·m²/s), with both goals' RMS for scale, then the ground figures over every vertex near the
input's ground (slide p50/p90 mm per frame, penetration p95, stance float p95 mm, flight
residual g; "–" where there is none), the whole run's seconds and peak RSS.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import tempfile

import numpy as np

HERE = pathlib.Path(__file__).resolve()
sys.path.insert(0, str(HERE.parents[1]))
sys.path.insert(0, str(HERE.parent))
SHARED = HERE.parents[2].parent / "shared" / "stages"


def _retimed_copy(path, out, k: float):
    """The stage at path with its time codes t0 + k (t − t0) (one mesh: the variants')."""
    from conftest import write_mesh_stage
    from usd_retarget.usd.reading import read_animation

    a = read_animation(path)
    t = np.asarray(a.time_codes, np.float64)
    tri = a.topology.triangles
    return write_mesh_stage(out, np.asarray(a.points, np.float64), np.full(len(tri), 3), tri.reshape(-1),
                            times=t[0] + k * (t - t[0]), prim=a.prim_path, tcps=float(a.time_codes_per_second),
                            up_axis=a.up_axis, meters_per_unit=a.meters_per_unit)


def _figures(source, initial, path, k: float) -> dict:
    from physics_check import angular_momentum_error, momentum_error, outside_figures_of_files

    p = momentum_error(str(source), str(path), True, froude=k)
    ang = angular_momentum_error(str(source), str(path), True, froude=k)
    f = outside_figures_of_files(str(initial), str(path))["after"]
    return {"P": p["error_rms"], "P_steps": p["step_error_rms"], "P_goal": p["source_rms"] * p["target_mass"]
            / p["source_mass"], "L": ang["error_rms"], "L_goal": ang["goal_rms"], **f}


def _cell(value, digits=2):
    return "–" if value is None else f"{value:.{digits}f}"


def main(argv=None) -> int:
    from bench_contacts import _run
    from conftest import horse_variant
    from usd_retarget.usd.reading import read_animation

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="0.5,2,4")
    parser.add_argument("--models", default="com,articulated")
    args = parser.parse_args(argv)
    if not SHARED.is_dir():
        print(f"skipped: {SHARED} is absent")
        return 0
    base = read_animation(SHARED / "horse_gallop.usdc")
    cases = [(float(s), (0.0, 0.0, 0.0)) for s in args.sizes.split(",")] + [(2.0, (2.0, 0.0, 0.0))]
    print("| variant | output | P (steps) | P goal | L | L goal | slide p50 / p90 mm | penetration p95 mm | "
          "float p95 mm | flight g | run s | peak MB |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for size, travel in cases:
            folder = pathlib.Path(tmp) / f"{size}_{travel[0]}"
            folder.mkdir()
            src = horse_variant(folder / "source.usdc", base, prim="/Source/Mesh", travel=travel)
            tgt = horse_variant(folder / "target.usdc", base, prim="/Target/Mesh", scale=size, roll=6,
                                travel=size * np.asarray(travel))
            k = float(np.sqrt(size))                        # the heights are in the ratio of the sizes
            initial = _retimed_copy(tgt, folder / "initial_retimed.usdc", k)
            name = f"{size:g}x" + (f", travelling {travel[0]:g} u/s" if any(travel) else "")
            rows = [("input, retimed", initial, None)]
            for model in args.models.split(","):
                out = folder / f"{model}.usdc"
                rows.append((model, out, _run(str(src), str(tgt), str(out), model=model, retime="froude")))
            for label, path, run in rows:
                f = _figures(src, initial, path, k)
                timing = f"{run[0]:.1f} | {run[1]:.0f}" if run else " | "
                print(f"| {name} | {label} | {f['P']:.3g} ({f['P_steps']:.3g}) | {f['P_goal']:.3g} | {f['L']:.3g} | "
                      f"{f['L_goal']:.3g} | {_cell(f['slide_p50_mm'])} / {_cell(f['slide_p90_mm'])} | "
                      f"{_cell(f['penetration_p95_mm'])} | {_cell(f['stance_float_p95_mm'])} | "
                      f"{_cell(f['flight_residual_mean_g'], 3)} | {timing} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The ballistic weight: free fall in flight against the momentum match, on the written files.

    python tests/benchmarks/bench_ballistic.py [--weights 0.003,0.01,0.03,0.1,1]

Four shots of the shared horse gallop (../shared/stages), each run by the default `run` (the COM
model, ground terms on) at every weight, and with `--no-ballistic`:
- horse -> camel: `transfer` (one constant offset), then `run --segments 14`;
- the chain: the planted gallop (`ground --plant`: it travels on planted feet) -> camel, the same;
- the shot matrix's `quarter_cycle_phase` and `in_place_to_travelling` (tests/test_shots.py).

Printed per shot and weight, measured outside (tests/physics_check.py): the linear momentum
error after the run against the input's, the flight residual (mean / max, g) over the input's
flight frames, and the angular momentum error. "Never less physical than the input" needs the
momentum and the flight residual both below the input's.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import tempfile

import numpy as np

HERE = pathlib.Path(__file__).resolve()
sys.path.insert(0, str(HERE.parents[1]))
ROOT = HERE.parents[2]
SHARED = ROOT.parent / "shared" / "stages"
HEADING = np.array([0.0, 0.0, 1.0])


def _shots(folder: pathlib.Path) -> dict:
    """{name: (source, input target)} written in folder."""
    from conftest import horse_variant
    from usd_retarget.cli import main as cli
    from usd_retarget.usd.reading import read_animation

    rest = ["--source-rest", str(SHARED / "horse_reference.usdc"), "--target-rest",
            str(SHARED / "camel_reference.usdc"), "--markers", str(SHARED / "horse_camel_markers.json"), "--quiet"]
    gallop = str(SHARED / "horse_gallop.usdc")
    cli(["transfer", gallop, *rest, "-o", str(folder / "camel.usdc")])
    planted = folder / "planted.usda"
    cli(["ground", gallop, "-o", str(planted), "--plant", "--segments", "14", "--quiet"])
    cli(["transfer", str(planted), *rest, "-o", str(folder / "planted_camel.usdc")])
    base = read_animation(gallop)
    src = horse_variant(folder / "source.usdc", base, prim="/Source/Mesh")
    quarter = horse_variant(folder / "quarter.usdc", base, prim="/Target/Mesh", roll=6)
    travelling = horse_variant(folder / "travelling.usdc", base, prim="/Target/Mesh", scale=1.5, roll=6,
                               travel=2.0 * HEADING)
    return {"horse -> camel": (gallop, folder / "camel.usdc", 14),
            "chain (planted -> camel)": (str(planted), folder / "planted_camel.usdc", 14),
            "quarter_cycle_phase": (str(src), quarter, None),
            "in_place_to_travelling": (str(src), travelling, None)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--weights", default="0.003,0.01,0.03,0.1,1")
    args = parser.parse_args()
    if not SHARED.exists():
        print(f"skipped: {SHARED} is absent")
        return
    from physics_check import angular_momentum_error, momentum_error, outside_figures_of_files
    from usd_retarget import pipeline

    weights = [float(w) for w in args.weights.split(",")]
    with tempfile.TemporaryDirectory() as tmp:
        folder = pathlib.Path(tmp)
        print("| shot | weight | P after / input | flight g mean / max (input) | L after / input |")
        print("|---|---|---|---|---|")
        for name, (src, target, segments) in _shots(folder).items():
            before = momentum_error(src, str(target), True)["error_rms"]
            l_before = angular_momentum_error(src, str(target), True)["error_rms"]
            ini = outside_figures_of_files(str(target), str(target))["after"]
            for w in [None] + weights:
                out = folder / f"out_{len(name)}_{w}.usdc"
                opts = pipeline.RetargetOptions(segments=segments, allow_unconverged=True,
                                                **({"ballistic": False} if w is None else {"ballistic_weight": w}))
                res = pipeline.retarget(src, str(target), str(out), opts, progress=False)
                p = momentum_error(src, str(out), True)["error_rms"]
                lo = angular_momentum_error(src, str(out), True)["error_rms"]
                f = outside_figures_of_files(str(target), str(out))["after"]
                flight = ("—" if f["flight_residual_mean_g"] is None else
                          f"{f['flight_residual_mean_g']:.3f} / {f['flight_residual_max_g']:.2f} "
                          f"({ini['flight_residual_mean_g']:.3f} / {ini['flight_residual_max_g']:.2f})")
                ok = "" if res.report["objective"]["success"] else " (not converged)"
                print(f"| {name} | {'--no-ballistic' if w is None else f'{w:g}'} | {p:.3f} / {before:.3f} "
                      f"({p / before:.2f}×){ok} | {flight} | {lo:.3f} / {l_before:.3f} |")


if __name__ == "__main__":
    main()

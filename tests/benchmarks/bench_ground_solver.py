"""The COM model's ground problem in the two solvers: the splitting (admm) against the cone solver.

    python tests/benchmarks/bench_ground_solver.py [--skip-long-socp]

The problem is the one `run` builds (pipeline.shot.build_shot, target_ground, run.target_body,
com_model.carry_field, with_ground_terms and with_angular_terms: the skate, floor, stance,
flight, momentum and angular rows and the ballistic, sink, slide and angular terms; the floor's
re-solve is left out), on variants made here: a source and its copy scaled 1.5x and rolled 6
frames (a quarter of the gallop's phase), at 48 frames and tiled to 480. Each solve runs in a
fresh child process, so its peak RSS is its own. Printed per case and solver: variables,
seconds, ADMM steps (capped at backends.GROUND_ADMM_STEPS), whether it settled, J with the
ground's terms, and the worst violation of any constraint in units of its scale. The row "run"
is the route `run` takes (backends.optimise with "admm": ADMM capped at
backends.SMALL_GROUND_ADMM_STEPS or GROUND_ADMM_STEPS, then the cone solver from its point
when it has not settled). --skip-long-socp leaves out the cone solver at 480 frames (several
minutes each).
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


def _child(source: str, target: str, method: str) -> dict:
    import dataclasses

    import numpy as np

    from usd_retarget import pipeline
    from usd_retarget.models.com_model import angular_figures, carry_field, with_angular_terms, with_ground_terms
    from usd_retarget.pipeline.run import target_body
    from usd_retarget.pipeline.shot import build_shot, target_ground
    from usd_retarget.solvers import backends
    from usd_retarget.solvers.admm import solve_admm
    from usd_retarget.solvers.convex import solve

    options = pipeline.RetargetOptions()
    shot = build_shot(source, target, options)
    shot = dataclasses.replace(shot, ground=target_ground(shot))
    body = target_body(shot, options)
    field = carry_field(shot, body, options)
    problem = with_angular_terms(with_ground_terms(shot, options, field), shot, angular_figures(shot, body, field))
    program = problem.program()
    t0 = time.perf_counter()
    if method == "run":
        res = backends.optimise(problem, "admm")
        z, success = problem.operator.coefficients(res.x).ravel(), res.success
        steps = "admm" if res.method == "admm" else "admm+cone"
    elif method == "admm":
        res = solve_admm(problem, max_iter=backends.GROUND_ADMM_STEPS)
        z, success, steps = problem.operator.coefficients(res.x).ravel(), res.success, res.iterations
    else:
        res = solve(program.terms, program.constraints, program.z0)
        z, success, steps = res.z, res.success, None
    seconds = time.perf_counter() - t0
    total = float(sum(t.value(z) for t in program.terms))
    worst = max(float(np.max(c.violation(z), initial=-np.inf)) for c in program.constraints)
    return dict(size=problem.size, seconds=seconds, steps=steps, success=success, J=total, worst=worst,
                rss=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0)


def measure(source, target, method):
    with mp.get_context("spawn").Pool(1) as pool:                    # a fresh process: its own peak RSS
        return pool.apply(_child, (str(source), str(target), method))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--skip-long-socp", action="store_true", help="no cone solver at 480 frames")
    args = parser.parse_args(argv)
    folder = pathlib.Path(tempfile.mkdtemp(prefix="bench_ground_solver_"))
    from conftest import horse_variant
    from usd_retarget.usd.reading import read_animation

    clips = {"sample gallop": SAMPLES / "quadruped_gallop.usdc", "sample walk": SAMPLES / "quadruped_walk.usdc"}
    if SHARED.is_dir():
        clips["shared horse"] = SHARED / "horse_gallop.usdc"
    print(f"{'case':<28} {'vars':>6} | {'method':<5} {'s':>7} {'steps':>11} {'settled':>7} {'J':>14} "
          f"{'worst':>8} {'RSS MB':>7}")
    for name, clip in clips.items():
        anim = read_animation(clip)
        for tile in (1, 10):
            src = horse_variant(folder / f"{name[:6]}{tile}_src.usdc", anim, tile=tile, prim="/Source/Mesh")
            tgt = horse_variant(folder / f"{name[:6]}{tile}_tgt.usdc", anim, scale=1.5, roll=6, tile=tile,
                                prim="/Target/Mesh")
            frames = 48 * tile
            rows = {}
            for method in ("admm", "socp", "run"):
                if method == "socp" and tile > 1 and args.skip_long_socp:
                    continue
                rows[method] = r = measure(src, tgt, method)
                steps = "-" if r["steps"] is None else str(r["steps"])
                print(f"{name + f', {frames} frames':<28} {r['size']:>6} | {method:<5} {r['seconds']:7.1f} {steps:>11} "
                      f"{str(r['success']):>7} {r['J']:14.6g} {r['worst']:8.1e} {r['rss']:7.0f}", flush=True)
            if "socp" in rows:
                a, c = rows["admm"], rows["socp"]
                print(f"{'':<28} {'':>6} | admm/socp: time {a['seconds'] / c['seconds']:.2f}, "
                      f"J {100 * (a['J'] / c['J'] - 1):+.3f} %", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

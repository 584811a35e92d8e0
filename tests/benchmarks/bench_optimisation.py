"""Benchmark the momentum optimisation: the default solver against the other methods on the same
problems, from the paper's size to long clips with many segments.

Run: OPENBLAS_NUM_THREADS=1 python tests/benchmarks/bench_optimisation.py [--quick] [--out DIR]

Problems: horse -> camel as `run` builds it (../shared/stages; 48 frames x K segments, the
transfer cached in --out), and synthetic gallops (synthetic_gallop) of 48 x 14, 480 x 17 and
2000 x 60 frames x segments with active offset and speed constraints. Each method gets the same
problem and start; the slow ones are capped in time. Prints per method: seconds, microseconds per
variable, final J and its ratio to the lowest feasible J of the row, the worst violations,
whether it converged, and the process's peak RSS. Asserts nothing about time.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import resource
import sys

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
import time  # noqa: E402

import numpy as np  # noqa: E402

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[1]))

from usd_retarget.motion.splines import SplineBasis
from usd_retarget.models.momentum import MomentumProblem, goal_momenta  # noqa: E402
from usd_retarget.solvers.backends import DEFAULT_METHOD, METHODS, optimise  # noqa: E402

SHARED = HERE.parents[2] / "shared" / "stages"


def synthetic_gallop(frames: int = 24, segments: int = 14, seed: int = 0, fps: float = 24.0,
                     frames_per_cycle: int = 12) -> MomentumProblem:
    """A gallop-like problem: a tree of segments (torso chain, limbs) swinging periodically.

    The source moves on a cycle of `frames_per_cycle` frames; the target (x0) is the same body
    1.2× larger whose limbs swing with 1.2-1.56× the source's amplitude and a small phase lag (as a
    deformation transfer onto a bigger body would give), so matching the source COM velocities
    pulls the limbs in, against the offset constraint; the speed bounds are the documented
    defaults (so the fastest target limbs start above v_max).
    """
    rng = np.random.default_rng(seed)
    seconds = np.arange(frames) / fps
    period = frames_per_cycle / fps
    omega = 2 * np.pi / period
    parent = np.zeros(segments, np.int64)
    parent[0] = -1
    torso = max(2, segments // 5)
    parent[1:torso] = np.arange(torso - 1)
    for i in range(torso, segments):
        parent[i] = rng.integers(0, i) if rng.random() < 0.6 else i - 1
    depth = np.zeros(segments)
    rest = np.zeros((segments, 3))
    for i in range(1, segments):
        direction = np.array([0.35, 0.0, 0.0]) if i < torso else rng.normal(0, 1, 3) * [0.1, 0.1, 0.0] + [0, 0, -0.3]
        rest[i] = rest[parent[i]] + direction
        depth[i] = depth[parent[i]] + (0 if i < torso else 1)
    amp = (0.02 + 0.03 * np.minimum(depth, 3))[:, None] * rng.uniform(0.5, 1.0, (segments, 3))
    phase = rng.uniform(0, 2 * np.pi, (segments, 3))
    harmonic = 0.3 * amp
    t = seconds[:, None, None]

    def motion(scale, amp_factor, lag):
        wave = amp_factor[:, None] * (amp * np.sin(omega * t + phase + lag) + harmonic * np.sin(2 * omega * t + phase))
        return scale * rest[None] + wave

    src = motion(1.0, np.ones(segments), 0.0)
    target_amp = 1.2 * np.where(depth > 0, rng.uniform(1.0, 1.3, segments), 1.0)
    x0 = motion(1.2, target_amp, 0.1)
    m_src = rng.lognormal(np.log(30.0), 0.5, segments) * np.where(np.arange(segments) < torso, 4.0, 1.0)
    m_tgt = m_src * 1.2 ** 3 * rng.uniform(0.8, 1.2, segments)
    D = SplineBasis.of(seconds, periodic=frames % frames_per_cycle == 0)
    v_src = D.derivative(src)
    p_goal, P_goal = goal_momenta(v_src, m_src, m_tgt, np.arange(segments))
    adjacency = np.stack([parent[1:], np.arange(1, segments)], axis=1)
    return MomentumProblem.build(D, m_tgt, p_goal, P_goal, x0, adjacency, seconds=seconds)


def horse_camel(out: pathlib.Path) -> MomentumProblem | None:
    """The problem `run` solves on horse -> camel (the camel made by `transfer`, cached in out)."""
    if not SHARED.is_dir():
        return None
    import warnings

    from usd_retarget import pipeline

    out.mkdir(parents=True, exist_ok=True)
    target = out / "camel_from_transfer.usdc"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if not target.exists():
            pipeline.transfer_stage(str(SHARED / "horse_gallop.usdc"), str(SHARED / "horse_reference.usdc"),
                                    str(SHARED / "camel_reference.usdc"), str(target),
                                    markers_path=str(SHARED / "horse_camel_markers.json"), progress=False)
        problem, _ = pipeline.momentum_problem_for(str(SHARED / "horse_gallop.usdc"), str(target))
    return problem


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def row(problem, label, methods, cap):
    print(f"\n== {label}: {problem.frames} frames x {problem.segments} segments = {problem.size} variables")
    results = []
    for name in methods:
        if name == "socp" and problem.size > 120_000:
            print(f"  {name:12s} skipped: its interior-point factorisation grows with frames x segments "
                  f"(about 30 s at 480 x 17)")
            continue
        options = {"time_limit": cap}
        t0 = time.perf_counter()
        res = optimise(problem, name, **options)
        seconds = time.perf_counter() - t0
        results.append((name, res, seconds))
    feasible = [r.fun for _, r, _ in results if r.success]
    best = min(feasible) if feasible else min(r.fun for _, r, _ in results)
    for name, res, seconds in results:
        print(f"  {name:12s} {seconds:8.2f} s  {1e6 * seconds / problem.size:8.2f} us/var  J={res.fun:.6e}"
              f"  J/best={res.fun / best:.5f}  viol len={res.max_length_violation:.1e} speed={res.max_speed_violation:.1e}"
              f" m/s offset={res.max_offset_violation:.1e}  success={res.success}  peak RSS {peak_rss_mb():.0f} MB"
              f"  {res.message[:70]}")
    return results


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="skip the 2000-frame problem")
    ap.add_argument("--out", default="/tmp/bench_optimisation", help="folder for the cached transfer")
    ap.add_argument("--cap", type=float, default=120.0, help="seconds allowed to each solve")
    args = ap.parse_args(argv)
    methods = list(METHODS)
    print(f"default method: {DEFAULT_METHOD}; one core (OPENBLAS_NUM_THREADS={os.environ['OPENBLAS_NUM_THREADS']})")
    hc = horse_camel(pathlib.Path(args.out))
    if hc is not None:
        row(hc, "horse -> camel as run builds it", methods, args.cap)
    sizes = [(48, 14), (480, 17)] + ([] if args.quick else [(2000, 60)])
    per_var = {}
    for frames, segments in sizes:
        prob = synthetic_gallop(frames, segments)
        results = row(prob, f"synthetic gallop {frames} x {segments}", methods, args.cap)
        per_var[(frames, segments)] = next(s for n, _, s in results if n == DEFAULT_METHOD) / prob.size
    for frames, segments in [(2000, 17), (480, 60)] if not args.quick else []:   # frames and segments apart
        prob = synthetic_gallop(frames, segments)
        t0 = time.perf_counter()
        res = optimise(prob, time_limit=args.cap)
        per_var[(frames, segments)] = (time.perf_counter() - t0) / prob.size
        print(f"  {DEFAULT_METHOD} alone at {frames} x {segments}: {per_var[(frames, segments)] * prob.size:.2f} s, "
              f"{res.nit} steps, success={res.success}")
    print("\n== linear time: seconds per variable of the default method, relative to 48 x 14")
    ref = per_var[sizes[0]]
    for key, value in per_var.items():
        print(f"  {key[0]:5d} x {key[1]:3d}: {1e6 * value:.2f} us/var  ({value / ref:.2f}x)")


if __name__ == "__main__":
    main()

"""Benchmark the momentum optimisation: our default solver against finite-difference BFGS, the
constrained alternatives, and a scale sweep (frames 48 → 2000, segments 14 → 60).

Run: python tests/benchmarks/bench_optimisation.py [--quick]
Prints figures; asserts nothing about time. OpenBLAS is limited to one thread (unless
OPENBLAS_NUM_THREADS is set): on this shared 2-core machine its threads make the small products
of L-BFGS-B several times slower, for every solver alike.
"""

from __future__ import annotations

import argparse
import os
import sys

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from usd_retarget.kinematics import velocity_operator  # noqa: E402
from usd_retarget.objective import MomentumProblem, goal_momenta  # noqa: E402
from usd_retarget.optimisation import DEFAULT_METHOD, optimise  # noqa: E402


def synthetic_gallop(frames: int = 24, segments: int = 14, seed: int = 0, fps: float = 24.0,
                     frames_per_cycle: int = 12) -> MomentumProblem:
    """A gallop-like problem: a tree of segments (torso chain, limbs) swinging periodically.

    The source moves on a cycle of `frames_per_cycle` frames; the target (x0) is the same body
    1.2× larger whose limbs swing with 1.2-1.56× the source's amplitude and a small phase lag (as a
    deformation transfer onto a bigger body would give), so matching
    the source COM velocities pulls the limbs in, against the ±5 % segment-length constraints;
    the speed bounds are the documented defaults (so the fastest target limbs start above v_max).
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
    D = velocity_operator(seconds, periodic=frames % frames_per_cycle == 0)
    v_src = (D @ src.reshape(frames, -1)).reshape(src.shape)
    p_goal, P_goal = goal_momenta(v_src, m_src, m_tgt, np.arange(segments))
    adjacency = np.stack([parent[1:], np.arange(1, segments)], axis=1)
    return MomentumProblem.build(D, m_tgt, p_goal, P_goal, x0, adjacency, seconds=seconds)


def _row(name, res, t_ref=None):
    ratio = "" if t_ref is None else f"{res.timings['solve'] / t_ref:8.1f}x"
    return (f"  {name:14s} {res.timings['solve']:9.3f} s {ratio:>9s}  J={res.fun:.6e}  (J0={res.initial_fun:.3e})"
            f"  nit={res.nit:6d} nfev={res.nfev:8d}  len_viol={res.max_length_violation:.2e}"
            f"  speed_viol={res.max_speed_violation:.2e} m/s  offset_viol={res.max_offset_violation:.2e}"
            f"  success={res.success}")


def versus_fd(frames, segments, fd_maxiter, fd_time_cap):
    prob = synthetic_gallop(frames, segments)
    print(f"\n== {frames} frames x {segments} segments = {prob.size} variables: default '{DEFAULT_METHOD}' "
          f"vs BFGS with finite-difference gradients, same J, same start")
    ours = optimise(prob)
    print(_row(DEFAULT_METHOD, ours))
    fd = _fd_capped(prob, fd_maxiter, fd_time_cap)
    print(_row("bfgs-fd", fd, None))
    capped = "capped" if "cap" in fd.message or fd.nit >= fd_maxiter else "not capped"
    fd_feasible = (fd.max_length_violation <= 1e-3 * prob.epsilon and fd.max_speed_violation <= 1e-3 * prob.v_max.max()
                   and fd.max_offset_violation <= 1e-3 * prob.offset_bound)
    if fd_feasible:
        verdict = "equal or lower" if ours.fun <= fd.fun * (1 + 1e-9) else "HIGHER"
    else:
        verdict = ("lower, and" if ours.fun <= fd.fun else "higher, but") + (
            f" the FD result is infeasible (length violation {fd.max_length_violation:.1e}, offset "
            f"violation {fd.max_offset_violation:.1e} of d0, tolerances {1e-3 * prob.epsilon:.0e} and "
            f"{1e-3 * prob.offset_bound:.0e}) while ours is feasible")
    print(f"  -> ours is {fd.timings['solve'] / ours.timings['solve']:.0f}x faster; final J {verdict} "
          f"(ours {ours.fun:.6e} vs FD {fd.fun:.6e}); FD run {capped} ({fd.message[:90]})")
    # the unconstrained comparison: J alone, no constraints, BFGS analytic vs BFGS FD
    free = MomentumProblem.build(prob.D, prob.masses, prob.p_goal, prob.P_goal, prob.x0, None,
                                 speed_bounds=(0.0, np.inf), seconds=np.arange(frames) / 24.0)
    ours_u = optimise(free)
    fd_u = _fd_capped(free, fd_maxiter, fd_time_cap)
    print(f"  unconstrained J only: ours {ours_u.timings['solve']:.3f} s J={ours_u.fun:.6e}; "
          f"FD {fd_u.timings['solve']:.2f} s J={fd_u.fun:.6e} -> {fd_u.timings['solve'] / ours_u.timings['solve']:.0f}x")
    return ours, fd


def _fd_capped(prob, maxiter, time_cap):
    """bfgs-fd with a wall-clock cap (a callback stops scipy's BFGS once time_cap seconds pass)."""
    return optimise(prob, "bfgs-fd", maxiter=maxiter, time_limit=time_cap)


def compare_methods(frames, segments, methods):
    prob = synthetic_gallop(frames, segments)
    print(f"\n== constrained methods at {frames} x {segments} ({prob.size} variables); time ratio to the first")
    ref = None
    for name, options in methods:
        res = optimise(prob, name, **options)
        ref = ref or res.timings["solve"]
        label = name + ("" if options.get("precondition", True) else " (x-space)")
        print(_row(label, res, ref) + f"  {res.message[:60]}")


def sweep(sizes, time_cap):
    print(f"\n== scale sweep, default '{DEFAULT_METHOD}' (each solve capped at {time_cap:.0f} s)")
    for frames, segments in sizes:
        t0 = time.perf_counter()
        prob = synthetic_gallop(frames, segments, frames_per_cycle=12)
        t_build = time.perf_counter() - t0
        res = optimise(prob, time_limit=time_cap)
        print(f"  F={frames:5d} S={segments:3d} n={prob.size:7d}: build {t_build:6.2f} s solve {res.timings['solve']:7.2f} s"
              f"  nit={res.nit:6d} outer={res.outer:2d}  J/J0={res.fun / res.initial_fun:.4f}"
              f"  len_viol={res.max_length_violation:.1e} speed_viol={res.max_speed_violation:.1e} success={res.success}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="smaller sweep")
    ap.add_argument("--fd-cap", type=float, help="seconds allowed to each finite-difference run (default: the sweep cap)")
    args = ap.parse_args(argv)
    cap = 30.0 if args.quick else 60.0
    fd_cap = args.fd_cap or cap
    versus_fd(24, 14, fd_maxiter=20000, fd_time_cap=fd_cap)
    versus_fd(48, 14, fd_maxiter=20000, fd_time_cap=fd_cap)
    compare_methods(24, 14, [("auglag-bfgs", {}), ("penalty-bfgs", {}), ("auglag-bfgs", {"precondition": False}),
                             ("slsqp", {"maxiter": 100}), ("trust-constr", {"maxiter": 300})])
    sizes = [(48, 14), (200, 14), (500, 30), (1000, 30), (2000, 14), (2000, 60)]
    if args.quick:
        sizes = sizes[:3]
    sweep(sizes, time_cap=cap)


if __name__ == "__main__":
    main()

"""Segmentation benchmark: horse_gallop at K = 14 and 30 against Dem Bones' figures, and scaling.

    python tests/benchmarks/bench_segmentation.py [--repeat 2] [--no-scaling] [--render DIR]

Prints, per K: our rigid-fit residual (% of the bounding-box diagonal, rigid.rigid_fit_residual),
seconds, and the connected pieces of every segment (must be 1 each), next to Dem Bones' hard rigid
clusters, which are given constants from issue 4 (not measured here). Then the cost on three sizes
(horse at 12, 24, 48 frames; a subdivided synthetic bar at three resolutions) as seconds per
million face-frames, which stays about flat when the cost grows linearly in faces × frames.
Speed target: horse at K = 14 under 3 s.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import sys
import time

import numpy as np

from usd_retarget.segmentation import segment as sg
from usd_retarget.segmentation.graph import pieces_per_segment
from usd_retarget.segmentation.partition import label_agreement
from usd_retarget.usd.reading import read_animation

HERE = pathlib.Path(__file__).resolve()
SHARED = HERE.parents[2].parent / "shared" / "stages"
sys.path.insert(0, str(HERE.parents[1]))                 # tests/, for the synthetic bar

# Dem Bones' hard rigid clusters (the initialisation of its SSDR solver) on horse_gallop, as given
# in issue 4: residual in % of the diagonal, seconds on this machine, connected pieces in total
DEM_BONES = {14: {"residual_percent": 0.758, "seconds": 2.0, "pieces": 21},
             30: {"residual_percent": 0.285, "seconds": None, "pieces": None}}


def timed(points, topology, k, repeat=1):
    best, seg = np.inf, None
    for _ in range(repeat):
        t0 = time.perf_counter()
        seg = sg.segment(points, topology, k=k)
        best = min(best, time.perf_counter() - t0)
    return seg, best


def render(points, topology, labels, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    tri = points[0][:, [2, 0, 1]][topology.triangles]
    k = int(labels.max()) + 1
    cmap = plt.get_cmap("tab20")
    colors = np.array([cmap(i % 20)[:3] for i in np.random.default_rng(3).permutation(max(k, 20))[:k]])
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-12
    light = np.clip(n @ np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8]), 0.15, 1.0)
    fig = plt.figure(figsize=(8, 6))
    ax = fig.add_subplot(projection="3d")
    ax.view_init(elev=8, azim=-75)
    ax.set_box_aspect(None, zoom=1.6)
    ax.add_collection3d(Poly3DCollection(tri, facecolors=colors[labels[topology.triangle_face]]
                                         * (0.4 + 0.6 * light[:, None]), edgecolors="none"))
    lo, hi = tri.reshape(-1, 3).min(0), tri.reshape(-1, 3).max(0)
    c, r = (lo + hi) / 2, (hi - lo).max() / 2
    ax.set_xlim(c[0] - r, c[0] + r)
    ax.set_ylim(c[1] - r, c[1] + r)
    ax.set_zlim(c[2] - r, c[2] + r)
    ax.set_axis_off()
    ax.set_title(f"horse_gallop frame 1, K = {k}")
    fig.savefig(path, dpi=80)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=2, help="runs per horse case (best is printed)")
    ap.add_argument("--no-scaling", action="store_true")
    ap.add_argument("--render", metavar="DIR", help="write PNGs of the horse segments there")
    args = ap.parse_args(argv)
    path = SHARED / "horse_gallop.usdc"
    if not path.exists():
        print(f"{path} is absent; nothing to benchmark")
        return 0
    print(f"OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS', 'unset')}, "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    anim = read_animation(path)
    pts, topo = anim.points, anim.topology
    print(f"horse_gallop: {topo.face_count} faces x {anim.frame_count} frames, {anim.vertex_count} vertices\n")
    print(f"{'K':>3} {'ours %diag':>10} {'Dem Bones':>10} {'ours s':>7} {'DB s':>5} "
          f"{'pieces':>7} {'DB pieces':>9}  pieces per segment")
    horse = {}
    for k in (14, 30):
        seg, sec = timed(pts, topo, k, args.repeat)
        pieces = pieces_per_segment(topo, seg.face_labels)
        db = DEM_BONES[k]
        print(f"{k:>3} {100 * seg.rigid_residual:>10.4f} {db['residual_percent']:>10.3f} {sec:>7.2f} "
              f"{db['seconds'] if db['seconds'] else '-':>5} {int(pieces.sum()):>7} "
              f"{db['pieces'] if db['pieces'] else '-':>9}  {pieces.tolist()}")
        horse[k] = (seg, sec)
        if args.render:
            out = pathlib.Path(args.render) / f"horse_k{k}.png"
            render(pts, topo, seg.face_labels, out)
            print(f"    wrote {out}")
    seg14, sec14 = horse[14]
    print(f"\nspeed target horse K=14 under 3 s: {sec14:.2f} s -> {'met' if sec14 < 3 else 'NOT met'}")
    print(f"below Dem Bones at K=14: {100 * seg14.rigid_residual < DEM_BONES[14]['residual_percent']}, "
          f"at K=30: {100 * horse[30][0].rigid_residual < DEM_BONES[30]['residual_percent']}")
    seg_auto, sec_auto = timed(pts, topo, None)
    print(f"automatic K (residual within 0.01 % or the knee of residual vs K): K = {seg_auto.count}, "
          f"residual {100 * seg_auto.rigid_residual:.4f} %, {sec_auto:.2f} s")
    print("\nground truth (sample stages, automatic K): share of faces in their groundTruthParts part")
    from usd_retarget.usd import reading, schema

    for name in ("quadruped_gallop.usdc", "camel_gallop.usdc"):
        sample = HERE.parents[2] / "sample_stages" / name
        if not sample.exists():
            print(f"    {name}: absent")
            continue
        a = reading.read_animation(sample)
        names, truth = reading.read_subset_family(sample, a.prim_path, schema.GROUND_TRUTH_FAMILY)
        s, sec = timed(a.points, a.topology, None)
        print(f"    {name}: K = {s.count} (truth {len(names)}), agreement "
              f"{100 * label_agreement(s.face_labels, truth):.2f} % (target >= 95 %), residual "
              f"{100 * s.rigid_residual:.4f} %, {sec:.2f} s")
    if args.no_scaling:
        return 0

    print("\nscaling (K = 14 on the horse, K = 4 on the bar): seconds per million face-frames")
    print(f"{'case':<28} {'faces':>7} {'frames':>6} {'Mface-frames':>12} {'s':>7} {'s/M':>7}")
    rows = []
    for step in (4, 2, 1):
        sub = pts[::step]
        _, sec = timed(sub, topo, 14, 1) if step != 1 else (None, sec14)
        rows.append((f"horse, every {step}. frame", topo.face_count, len(sub), sec))
    from test_segmentation import bar, chain_motion

    for n in ((40, 10, 10), (80, 20, 20), (160, 40, 40)):
        rest, btopo, _ = bar(n, (4.0, 0.5, 0.5))
        bpts, _ = chain_motion(rest, [1.0, 2.0, 3.0], frames=24)
        _, sec = timed(bpts, btopo, 4, 1)
        rows.append((f"bar {n[0]}x{n[1]}x{n[2]} quads", btopo.face_count, 24, sec))
    for name, faces, frames, sec in rows:
        mff = faces * frames / 1e6
        print(f"{name:<28} {faces:>7} {frames:>6} {mff:>12.3f} {sec:>7.2f} {sec / mff:>7.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

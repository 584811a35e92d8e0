"""Benchmark of segment masses and COM curves on horse_gallop: voxel count vs volume error vs time.

Run: python tests/benchmarks/bench_mass.py [--sizes 0.02,0.01,...] [--segments K]
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from usd_retarget.motion import curves as kinematics
from usd_retarget.geometry import mass
from usd_retarget.usd import reading
from usd_retarget.segmentation import segment as segmentation  # noqa: E402

STAGES = pathlib.Path(__file__).resolve().parents[2].parent / "shared" / "stages"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--stage", default=str(STAGES / "horse_gallop.usdc"))
    ap.add_argument("--sizes", default="0.03,0.02,0.014,0.01,0.007,0.005")
    ap.add_argument("--segments", type=int, default=None, help="K for the segmentation (default: automatic)")
    args = ap.parse_args(argv)
    if not pathlib.Path(args.stage).is_file():
        print(f"missing {args.stage}")
        return 1

    t0 = time.perf_counter()
    anim = reading.read_animation(args.stage)
    t_read = time.perf_counter() - t0
    pts = anim.points_m
    t0 = time.perf_counter()
    seg = segmentation.segment(pts, anim.topology, k=args.segments)
    t_seg = time.perf_counter() - t0
    labels = seg.triangle_labels
    print(f"{args.stage}: {pts.shape[0]} frames x {pts.shape[1]} vertices, metersPerUnit "
          f"{anim.meters_per_unit:g}; read {t_read:.2f} s; segmentation ({seg.method}, K={seg.count}) "
          f"{t_seg:.2f} s (not part of the analysis below)")

    t0 = time.perf_counter()
    exact = mass.exact_mass_properties(pts[0], anim.topology)
    t_exact = time.perf_counter() - t0
    print(f"exact: volume {exact.volume:.6f} m3 (pymeshlab {exact.pymeshlab_volume:.6f}), "
          f"area {exact.surface_area:.4f} m2, boundary edges {exact.boundary_edges}, holes {exact.holes}, "
          f"non-manifold edges {exact.nonmanifold_edges}, cap triangles {exact.added_triangles}; "
          f"{t_exact:.2f} s")

    print(f"\n{'method':>9} {'voxel m':>9} {'cubes':>9} {'vol error':>10} {'time s':>7}  min segment kg")
    sizes = [float(s) for s in args.sizes.split(",") if s]
    for method in ("voxel", "voxel_obb"):
        for h in sizes + [None]:
            if method == "voxel_obb" and h is not None and h < 0.01:
                continue                                       # the literal method is slower
            t0 = time.perf_counter()
            m = mass.segment_masses(pts[0], anim.topology, labels, voxel_size=h, exact=exact, method=method)
            dt = time.perf_counter() - t0
            tag = f"{m.voxel_size:.4f}" + ("*" if h is None else " ")
            print(f"{method:>9} {tag:>9} {int(m.voxel_counts.sum()):>9d} {m.volume_error:>+10.3%} {dt:>7.2f}  "
                  f"{m.masses.min():.3f}")
    print("(* = default size)")

    # the full analysis at the default size: exact reference + masses + COM curves
    t0 = time.perf_counter()
    m = mass.segment_masses(pts[0], anim.topology, labels)
    t_mass = time.perf_counter() - t0
    curves = kinematics.com_curves(pts, anim.topology, labels, m, anim.seconds)
    t_total = time.perf_counter() - t0
    rel = abs(m.masses.sum() - m.total_mass) / m.total_mass
    speed = curves.speed
    print(f"\nfull analysis at default voxel size {m.voxel_size:.4f} m: {t_total:.2f} s "
          f"(masses incl. exact reference {t_mass:.2f} s, curves {t_total - t_mass:.2f} s; target < 5 s)")
    print(f"total mass {m.total_mass:.3f} kg, voxel volume error {m.volume_error:+.3%}, "
          f"segment masses sum: relative difference {rel:.1e} (<= 1e-9: {rel <= 1e-9})")
    print(f"periodic {curves.periodic}; segment COM speed {speed.min():.3f} .. {speed.max():.3f} m/s; "
          f"body COM speed {curves.body_speed.min():.3f} .. {curves.body_speed.max():.3f} m/s")
    print("segment masses kg:", np.array2string(m.masses, precision=3, max_line_width=100))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

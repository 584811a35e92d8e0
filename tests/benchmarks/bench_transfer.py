"""Benchmark deformation transfer horse gallop -> camel (48 frames x 21887 vertices); prints figures.

Run: python tests/benchmarks/bench_transfer.py [--preview sheet.png]
Targets on the 2-core machine: correspondence < 30 s, each frame < 0.2 s after one factorisation.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time
import warnings

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
SHARED = ROOT.parent / "shared" / "stages"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--preview", help="also write a contact sheet PNG here")
    args = parser.parse_args(argv)
    if not SHARED.is_dir():
        print(f"skipped: {SHARED} is absent")
        return 0
    from usd_retarget.transfer.markers import load_marker_json, validate_markers
    from usd_retarget.geometry.mesh import unique_edges
    from usd_retarget.usd.reading import read_animation, read_rest
    from usd_retarget.transfer.correspondence import compute_correspondence
    from usd_retarget.transfer.deformation_transfer import TransferSystem, transfer_animation

    t0 = time.perf_counter()
    anim = read_animation(SHARED / "horse_gallop.usdc")
    horse = read_rest(SHARED / "horse_reference.usdc")
    camel = read_rest(SHARED / "camel_reference.usdc")
    markers = validate_markers(load_marker_json(SHARED / "horse_camel_markers.json"),
                               horse.vertex_count, camel.vertex_count)
    print(f"read: {time.perf_counter() - t0:.2f} s  ({anim.frame_count} frames x {anim.vertex_count} "
          f"horse vertices; camel {camel.vertex_count} vertices, {camel.topology.triangle_count} "
          f"triangles; {len(markers)} markers)")

    t0 = time.perf_counter()
    corr = compute_correspondence(horse.points, horse.triangles, camel.points, camel.triangles, markers)
    t_corr = time.perf_counter() - t0
    s = corr.stats
    print(f"correspondence: {t_corr:.2f} s, {len(corr)} triangle pairs, {s['iterations']} iterations, "
          f"closest-point rms {s['closest_rms_distance'][-1]:.4f} units before the last solve, "
          f"{s['target_triangles_fallback']} target triangles paired beyond the radius, "
          f"{s['source_triangles_unmatched']} source triangles unpaired")

    t0 = time.perf_counter()
    system = TransferSystem(camel.points, camel.triangles, corr.pairs, horse.topology.triangle_count)
    print(f"transfer system: build {time.perf_counter() - t0:.2f} s of which splu "
          f"{system.factor_seconds:.2f} s ({len(system.free_v)} vertex unknowns, "
          f"{system.lu.L.nnz + system.lu.U.nnz} factor non-zeros)")

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = transfer_animation(anim.points, horse, camel, markers, correspondence=corr)
    for w in caught:
        print(f"warning: {w.message}")
    t = result.timings
    print(f"transfer: factorisation {t.factorisation:.2f} s, frames {t.frames:.2f} s, "
          f"per frame {t.per_frame:.3f} s (incl. metrics)")
    for name, (lo, hi) in result.metrics.ranges().items():
        print(f"  {name:18s} {lo:10.5g} .. {hi:10.5g}")
    inv = result.metrics.inverted_fraction * camel.topology.triangle_count
    print(f"  inverted triangles per frame: max {int(inv.max())}, frames with any {int(np.sum(inv > 0))}")

    # the source's own edge stretch, for comparison with max_edge_ratio
    edges, _ = unique_edges(horse.triangles)
    rest = np.linalg.norm(horse.points[edges[:, 1]] - horse.points[edges[:, 0]], axis=1)
    ratio = np.linalg.norm(anim.points[:, edges[:, 1]] - anim.points[:, edges[:, 0]], axis=2) / rest
    print(f"  source (horse) edge ratio range for comparison: {ratio.min():.4g} .. {ratio.max():.4g}")

    if args.preview:
        from usd_retarget.viz.preview import contact_sheet
        t0 = time.perf_counter()
        frames = [0, 6, 12, 18]
        contact_sheet(anim.points, horse.triangles, result.points, camel.triangles, args.preview,
                      frames=frames, frame_labels=[f"time {anim.time_codes[f]:g}" for f in frames])
        print(f"preview: {args.preview} in {time.perf_counter() - t0:.2f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

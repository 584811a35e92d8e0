"""The articulated model beside the COM model (issue 12), and its solve time over frames.

    OPENBLAS_NUM_THREADS=1 python tests/benchmarks/bench_articulated.py [--sweep 48,96,240,480]

Pairs: horse → camel (the transfer shortcut, as in bench_physics.py), horse → the horse scaled
1.5×, shifted by 6 frames and travelling at 2 m/s (the solver issue's variant), and two shots the
model was not tuned on: the first 30 frames of the horse onto the first 30 of the 1.5× shifted
copy (a clip that does not loop), and horse → another build ten times the mass (scaled 2 × 1.8 ×
2.78, shifted 3 frames). Each pair runs
with --model com and --model articulated, every other option at its default, each in a fresh
child process with one BLAS thread (wall seconds and peak RSS of that process). The figures are
measured on the files by tests/physics_check.py, an outside measure: linear momentum (solid COM,
central differences) and angular momentum about the COM (tetrahedra to the COM, linear velocity
in each), against the velocity-matched and dynamically scaled source. Also from each run's
report: the edge change (max and p99) and the target's rigid residual (the project's definition,
percent of the diagonal) before and after.

The sweep tiles the horse → variant pair to longer clips and prints the articulated solve's
seconds (the report's objective.solve_seconds) against frames, with the log-log slope.
"""

from __future__ import annotations

import argparse
import math
import multiprocessing as mp
import pathlib
import resource
import sys
import tempfile

HERE = pathlib.Path(__file__).resolve()
ROOT = HERE.parents[2]
SHARED = ROOT.parent / "shared" / "stages"
sys.path.insert(0, str(HERE.parents[1]))
sys.path.insert(0, str(ROOT))

HEADING = (0.0, 0.0, 2.0)


def _run(args):
    src, tgt, out, model, extra = args
    import time
    import warnings

    warnings.simplefilter("ignore")

    from physics_check import angular_momentum_error, momentum_error
    from usd_retarget import pipeline
    from usd_retarget.usd.reading import read_animation, read_subset_family
    from usd_retarget.geometry.rigid import rigid_fit_residual

    t0 = time.perf_counter()
    res = pipeline.retarget(src, tgt, out, pipeline.RetargetOptions(model=model), progress=False, force=True, **extra)
    wall = time.perf_counter() - t0
    r = res.report
    target = r["target"]["stage"]
    periodic = r["periodic"]
    row = {"wall": wall, "optimise": r["timings"]["optimise"], "solve": r["objective"]["solve_seconds"],
           "iterations": r["objective"]["iterations"], "segments": r["segments"]["count"],
           "success": r["objective"]["success"], "variables": r["objective"]["variables"],
           "edge_max": r["deformation"]["max_edge_change"], "edge_p99": r["deformation"]["edge_change_p99"],
           "rss_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6}
    if res.output:
        row["P_before"] = momentum_error(src, target, periodic)["error_rms"]
        row["P_after"] = momentum_error(src, res.output, periodic)["error_rms"]
        row["L_before"] = angular_momentum_error(src, target, periodic)["error_rms"]
        row["L_after"] = angular_momentum_error(src, res.output, periodic)["error_rms"]
        a = read_animation(target)
        names, labels = read_subset_family(res.output, a.prim_path, "retargetSegments")
        tri_lab = a.topology.triangle_labels_from_faces(labels)
        row["rigid_before"] = 100 * rigid_fit_residual(a.points_m, a.triangles, tri_lab)
        row["rigid_after"] = 100 * rigid_fit_residual(read_animation(res.output).points_m, a.triangles, tri_lab)
    if "angular_momentum" in r:
        row["bones"] = r["skeleton"]["max_bone_length_change"]
        row["limit"] = r["constraints"]["max_joint_limit_violation"]
    return row


def child(args):
    with mp.get_context("spawn").Pool(1) as pool:
        return pool.apply(_run, (args,))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sweep", default="48,96,240,480", help="frame counts of the solve-time sweep ('' to skip)")
    parser.add_argument("--no-pairs", dest="pairs", action="store_false", help="only the sweep")
    args = parser.parse_args(argv)
    if not SHARED.is_dir():
        print(f"skipped: {SHARED} is absent")
        return 0
    from conftest import horse_variant
    from usd_retarget.usd.reading import read_animation

    folder = pathlib.Path(tempfile.mkdtemp(prefix="bench_articulated_"))
    horse = str(SHARED / "horse_gallop.usdc")
    base = read_animation(horse)
    variant = str(horse_variant(folder / "variant.usdc", base, scale=1.5, roll=6, travel=HEADING, prim="/Variant/Mesh"))
    camel = dict(target_rest=str(SHARED / "camel_reference.usdc"), markers=str(SHARED / "horse_camel_markers.json"),
                 source_rest=str(SHARED / "horse_reference.usdc"))
    short_src = str(horse_variant(folder / "short_s.usdc", base, frames=30, prim="/Source/Mesh"))
    short_tgt = str(horse_variant(folder / "short_t.usdc", base, scale=1.5, roll=6, frames=30, prim="/Target/Mesh"))
    heavy = str(horse_variant(folder / "heavy.usdc", base, scale=(2.0, 1.8, 2.78), roll=3, prim="/Heavy/Mesh"))
    pairs = {"horse -> camel": (horse, None, camel), "horse -> 1.5x shifted travelling": (horse, variant, {}),
             "30 frames, not looping": (short_src, short_tgt, {}), "horse -> 10x the mass": (horse, heavy, {})}
    head = ("pair", "model", "ok", "wall s", "solve s", "P before", "P after", "L before", "L after",
            "edge max %", "edge p99 %", "rigid before %", "rigid after %", "peak GB")
    print(" | ".join(head))
    for name, (src, tgt, extra) in (pairs.items() if args.pairs else ()):
        for model in ("com", "articulated"):
            r = child((src, tgt, str(folder / f"{model}_{len(name)}.usdc"), model, extra))
            cells = [name, model, "yes" if r["success"] else "NO", f"{r['wall']:.1f}", f"{r['solve']:.2f}"]
            cells += [f"{r.get(k, float('nan')):.3f}" for k in ("P_before", "P_after", "L_before", "L_after")]
            cells += [f"{100 * r['edge_max']:.2f}", f"{100 * r['edge_p99']:.2f}",
                      f"{r.get('rigid_before', float('nan')):.3f}", f"{r.get('rigid_after', float('nan')):.3f}",
                      f"{r['rss_gb']:.2f}"]
            print(" | ".join(cells) + (f"   (bones {r['bones']:.1e}, limits {r['limit']:.1e}, "
                                        f"{r['variables']} variables)" if "bones" in r else ""), flush=True)
    frames = [int(f) for f in args.sweep.split(",") if f]
    if frames:
        times, per_iteration = [], []
        for f in frames:
            tile = max(1, f // 48)
            src = horse_variant(folder / f"src_{f}.usdc", base, tile=tile, prim="/Source/Mesh")
            tgt = horse_variant(folder / f"tgt_{f}.usdc", base, scale=1.5, roll=6, travel=HEADING, tile=tile,
                                prim="/Target/Mesh")
            r = child((str(src), str(tgt), str(folder / f"sweep_{f}.usdc"), "articulated", {}))
            times.append(r["solve"])
            per_iteration.append(r["solve"] / max(r["iterations"], 1))
            print(f"sweep: {48 * tile} frames, {r['segments']} segments, {r['variables']} variables: solve "
                  f"{r['solve']:.2f} s in {r['iterations']} iterations ({per_iteration[-1]:.2f} s each), "
                  f"run {r['wall']:.1f} s, converged {r['success']}", flush=True)
        if len(frames) > 1:
            span = math.log(frames[-1] / frames[0])
            print(f"slope over frames: solve {math.log(times[-1] / times[0]) / span:.2f}, "
                  f"per iteration {math.log(per_iteration[-1] / per_iteration[0]) / span:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

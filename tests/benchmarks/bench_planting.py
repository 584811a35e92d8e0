"""Planting by the legs (usd_retarget.ground.planting, experimental): the articulated model with
--contacts stance, then its written mesh's feet planted by deforming the legs alone, against the
plain transfer, measured outside on the written files.

    python tests/benchmarks/bench_planting.py [--segments 14] [--cap-mm 8] [--walk-cap-mm 4]
                                              [--ballistic-weight 0.05 ...]

Two shots: the known-contact walk (sample_stages/quadruped_walk.usdc) -> the sample camel, and
horse -> camel from ../shared/stages (skipped without it). The grounded transfer, then `run
--model articulated --contacts stance` (horse: `--segments N`, at each --ballistic-weight); each output's mesh
planted (the legs: the segments named fore_/hind_ left/right, each side's upper, lower and foot,
from the written GeomSubsets; the ground and the stance frames: the grounded transfer's,
pipeline.stages.ground_of), written as a layer over the output, and measured: P and L
(tests/physics_check.py: divergence-theorem COM, against the mass-scaled source), the outside
ground figures against the grounded transfer's ground, the largest edge change against the
transfer, and the planting's seconds and peak RSS.
"""

from __future__ import annotations

import argparse
import pathlib
import resource
import sys
import tempfile
import time

HERE = pathlib.Path(__file__).resolve()
sys.path.insert(0, str(HERE.parents[1]))
sys.path.insert(0, str(HERE.parent))
ROOT = HERE.parents[2]

SIDES = ("fore_left", "fore_right", "hind_left", "hind_right")


def legs_of(path: str, anim) -> tuple:
    """The legs' vertex sets from the segments' GeomSubsets of a written run (by name), and each
    leg's segment names."""
    import numpy as np
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(path)                        # kept: a prim does not keep its stage alive
    mesh = stage.GetPrimAtPath(anim.prim_path)
    tri = np.asarray(anim.triangles).reshape(-1, 3)
    faces = {side: [] for side in SIDES}
    names = {side: [] for side in SIDES}
    for sub in UsdGeom.Subset.GetAllGeomSubsets(UsdGeom.Imageable(mesh)):
        name = sub.GetPrim().GetName()
        for side in SIDES:
            if name.startswith(side):
                faces[side].append(np.asarray(sub.GetIndicesAttr().Get(), dtype=np.int64))
                names[side].append(name)
    taken = np.zeros(anim.vertex_count, dtype=bool)
    legs, leg_names = [], []
    for side in SIDES:                                  # disjoint: a shared vertex goes to the first
        if faces[side]:
            v = np.unique(tri[np.concatenate(faces[side])])
            v = v[~taken[v]]
            taken[v] = True
            legs.append(v)
            leg_names.append(names[side])
    return legs, leg_names


def planted(run_path: str, initial: str, out: str, cap: float, stances: dict | None = None) -> tuple:
    """Plant run_path's mesh against initial's ground; write out (a layer over run_path). stances:
    the run report's contacts.stance_from_source ({segment: "#." per frame}); given, a leg may be
    lowered only in the frames one of its segments stands."""
    import numpy as np
    from pxr import Sdf, Usd, UsdGeom, UsdPhysics

    from usd_retarget.ground.planting import plant
    from usd_retarget.pipeline.stages import ground_of
    from usd_retarget.usd.reading import read_animation
    from usd_retarget.usd.writing import author_points

    anim = read_animation(run_path)
    g = ground_of(read_animation(initial))
    legs, names = legs_of(run_path, anim)
    standing = None
    if stances is not None:
        standing = np.array([[any(stances.get(n, "." * anim.frame_count)[t] == "#" for n in leg) for leg in names]
                             for t in range(anim.frame_count)], dtype=bool).reshape(anim.frame_count, len(legs))
    t0 = time.perf_counter()
    points, info = plant(anim.points_m, anim.triangles, legs, anim.up_index, g.height * anim.meters_per_unit,
                         ~np.asarray(g.flight, bool), cap, standing=standing)
    seconds = time.perf_counter() - t0
    layer = Sdf.Layer.CreateNew(out)
    layer.subLayerPaths.append(str(pathlib.Path(run_path).resolve()))
    layer.Save()
    stage = Usd.Stage.Open(out)
    below = Usd.Stage.Open(run_path)                    # the stage metadata sits on the root layer
    stage.SetStartTimeCode(below.GetStartTimeCode())
    stage.SetEndTimeCode(below.GetEndTimeCode())
    stage.SetTimeCodesPerSecond(below.GetTimeCodesPerSecond())
    stage.SetFramesPerSecond(below.GetFramesPerSecond())
    UsdGeom.SetStageMetersPerUnit(stage, UsdGeom.GetStageMetersPerUnit(below))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.GetStageUpAxis(below))
    UsdPhysics.SetStageKilogramsPerUnit(stage, UsdPhysics.GetStageKilogramsPerUnit(below))
    stage.GetRootLayer().defaultPrim = below.GetRootLayer().defaultPrim
    author_points(UsdGeom.Mesh(stage.GetPrimAtPath(anim.prim_path)), anim.time_codes,
                  points / anim.meters_per_unit, anim.local_to_world)
    stage.GetRootLayer().Save()
    return info, seconds


def _shot(title, src, source_rest, target_rest, markers, segments, weights, cap_mm, folder) -> None:
    import numpy as np

    from bench_contacts import _run, transfers
    from physics_check import angular_momentum_error, momentum_error, outside_figures_of_files
    from usd_retarget.geometry.deformation import edge_change_figures
    from usd_retarget.usd.reading import read_animation

    plain, grounded = transfers(src, source_rest, target_rest, markers, folder)
    first = np.asarray(read_animation(str(grounded)).points_m, np.float64)
    tri = read_animation(str(grounded)).triangles
    rows = [("plain transfer", plain, "")]
    for w in weights:
        out = folder / f"stance_{w:g}.usdc"
        extra = _run(src, str(grounded), str(out), model="articulated", contacts="stance", segments=segments,
                     ballistic_weight=w)[2]
        rows.append((f"articulated stance, ballistic {w:g}", out, ""))
        for label, stances in (("", None), (", standing legs only", extra["stances"])):
            name = folder / f"planted_{w:g}{'_standing' if stances else ''}.usda"
            info, seconds = planted(str(out), str(grounded), str(name), cap_mm * 1e-3, stances)
            peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
            rows.append((f"… planted (cap {cap_mm:g} mm{label})", name,
                         f"offset {1e3 * info.offset:.1f} mm, corrections ≤ "
                         f"{1e3 * np.abs(info.corrections).max(initial=0):.1f} mm in {info.frames_solved} frames, "
                         f"field strain ≤ {100 * info.max_strain:.1f} %, {seconds:.1f} s, peak {peak:.0f} MB"))
    print(f"\n{title}: P, L, outside figures against the grounded transfer's ground")
    print("| output | P | L | slide p50 / p90 mm | penetration p95 mm | float p95 mm | flight g | edge | planting |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, path, note in rows:
        p = momentum_error(src, str(path), True)["error_rms"]
        ang = angular_momentum_error(src, str(path), True)["error_rms"]
        f = outside_figures_of_files(str(grounded), str(path))["after"]
        edge = edge_change_figures(first, np.asarray(read_animation(str(path)).points_m, np.float64), tri)[0]
        slide = "—" if f["slide_p50_mm"] is None else f"{f['slide_p50_mm']:.2f} / {f['slide_p90_mm']:.2f}"
        flight = "—" if f["flight_residual_mean_g"] is None else f"{f['flight_residual_mean_g']:.3f}"
        print(f"| {name} | {p:.3f} | {ang:.3f} | {slide} | {f['penetration_p95_mm']:.2f} | "
              f"{f['stance_float_p95_mm']:.2f} | {flight} | {100 * edge:.1f} % | {note} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--segments", type=int, default=14, help="for horse -> camel")
    parser.add_argument("--cap-mm", type=float, default=8.0, help="horse -> camel: a stance frame's lowest leg "
                                                                  "at most this high")
    parser.add_argument("--walk-cap-mm", type=float, default=4.0, help="the same for the walk")
    parser.add_argument("--ballistic-weight", type=float, action="append", default=None,
                        help="horse -> camel (repeatable; default 0.01 and 0.05)")
    args = parser.parse_args()
    from bench_contacts import shots

    with tempfile.TemporaryDirectory() as tmp:
        for key, title, *files, segments in shots(args.segments):
            (pathlib.Path(tmp) / key).mkdir()
            walk = key == "walk"
            _shot(title, *files, segments, [0.01] if walk else args.ballistic_weight or [0.01, 0.05],
                  args.walk_cap_mm if walk else args.cap_mm, pathlib.Path(tmp) / key)


if __name__ == "__main__":
    main()

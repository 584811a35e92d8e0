"""Print what the reader finds in a stage: prim, skinning, frames, units, bounds and subsets.

In full: the prim, skinning, frames, fps, vertex and face counts, units, up axis, bounds and
subset families."""

from __future__ import annotations

import json

import numpy as np

from ..errors import StageError
from ..usd.reading import open_stage, read_animation, read_rest


def add_args(parser) -> None:
    parser.add_argument("stage", help="a USD stage (usda, usdc, usdz)")
    parser.add_argument("--prim", help="mesh prim path (default: the one animated mesh)")
    parser.add_argument("--frame-step", type=float, help="resample at this time-code step")
    parser.add_argument("--rest", action="store_true", help="read a static (rest) mesh instead")
    parser.add_argument("--json", action="store_true", help="print JSON")


def describe(stage_path: str, prim: str | None = None, frame_step: float | None = None,
             rest: bool = False) -> dict:
    """The inspection figures as a dict (what `inspect --json` prints)."""
    stage = open_stage(stage_path)
    if rest:
        mesh = read_rest(stage, prim)
        pts = mesh.points[None]
        info = {"stage": mesh.stage_path, "prim": mesh.prim_path, "animated": False, "frames": 1}
    else:
        try:
            mesh = read_animation(stage, prim, frame_step)
        except StageError as exc:
            if "time-sampled" not in exc.what:
                raise
            return describe(stage_path, prim, frame_step, rest=True)
        pts = mesh.points
        info = {
            "stage": mesh.stage_path, "prim": mesh.prim_path, "animated": True,
            "frames": mesh.frame_count,
            "time_codes": [float(mesh.time_codes[0]), float(mesh.time_codes[-1])],
            "seconds": [float(mesh.seconds[0]), float(mesh.seconds[-1])],
            "time_codes_per_second": mesh.time_codes_per_second,
            "frames_per_second": float(stage.GetFramesPerSecond()),
        }
    topo = mesh.topology
    lo, hi = pts.reshape(-1, 3).min(axis=0), pts.reshape(-1, 3).max(axis=0)
    from pxr import UsdGeom

    from ..usd.skel import describe as describe_rig, rig_of

    prim_obj = UsdGeom.Mesh(stage.GetPrimAtPath(mesh.prim_path))
    rig = rig_of(prim_obj)
    info.update({
        "vertices": topo.vertex_count,
        "faces": topo.face_count,
        "triangles": topo.triangle_count,
        "face_sizes": {str(k): int(v) for k, v in zip(*np.unique(topo.face_vertex_counts, return_counts=True))},
        "meters_per_unit": mesh.meters_per_unit,
        "kilograms_per_unit": mesh.kilograms_per_unit,
        "up_axis": mesh.up_axis,
        "bounding_box": {"min": lo.tolist(), "max": hi.tolist(), "size": (hi - lo).tolist(),
                         "size_m": ((hi - lo) * mesh.meters_per_unit).tolist()},
        "subset_families": sorted(UsdGeom.Subset.GetAllGeomSubsetFamilyNames(prim_obj)),
        "skinning": {**rig.as_dict(), "summary": describe_rig(rig)} if rig is not None else None,
    })
    return info


def run(args) -> int:
    info = describe(args.stage, args.prim, args.frame_step, args.rest)
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    bb = info["bounding_box"]
    lines = [
        f"stage      {info['stage']}",
        f"prim       {info['prim']}",
    ]
    if info["animated"]:
        lines.append(f"frames     {info['frames']} (time codes {info['time_codes'][0]:g}..{info['time_codes'][1]:g}, "
                     f"{info['time_codes_per_second']:g} tc/s, {info['frames_per_second']:g} fps)")
    else:
        lines.append("frames     static (rest mesh)")
    lines += [
        f"vertices   {info['vertices']}",
        f"faces      {info['faces']} ({info['triangles']} triangles; sizes "
        + ", ".join(f"{k}:{v}" for k, v in info["face_sizes"].items()) + ")",
        f"units      metersPerUnit {info['meters_per_unit']:g}, kilogramsPerUnit {info['kilograms_per_unit']:g}",
        f"up axis    {info['up_axis']}",
        "bounds     min ({:.4g}, {:.4g}, {:.4g}) max ({:.4g}, {:.4g}, {:.4g})".format(*bb["min"], *bb["max"]),
        "size       {:.4g} x {:.4g} x {:.4g} m".format(*bb["size_m"]),
        f"subsets    {', '.join(info['subset_families']) or '(none)'}",
    ]
    if info["skinning"]:
        lines.insert(2, f"skinning   {info['skinning']['summary']}")
    print("\n".join(lines))
    return 0

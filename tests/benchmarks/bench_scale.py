"""Production scale: `run` and `transfer` on the shared horse subdivided and tiled long.

    OPENBLAS_NUM_THREADS=1 python tests/benchmarks/bench_scale.py [--frames 240,480,1000]
        [--subdivisions 1,2] [--only run|transfer] [--keep DIR] [--warm] [--run-option KEY=VALUE ...]

The case (issue 13): the shared gallop with every triangle split in four at its edge midpoints
(once: 33 716 vertices; twice: 134 782; the motion is unchanged), its 24-frame cycle tiled to
the frame count, as the source; the same clip scaled 1.5x and shifted by 6 frames as the
target. `run` retargets the one onto the other with the default options, or with the
RetargetOptions fields given by --run-option (e.g. `--run-option model=articulated
--run-option contacts=stance`; numbers are read as numbers). `transfer` carries the
subdivided gallop onto the subdivided horse reference scaled 1.5x, with the horse side of the
shared markers on both meshes.

Each measurement runs in a fresh child process with one BLAS thread, tuned as the CLI's process
is (usd_retarget.cli.process; USD_RETARGET_TUNE_PROCESS=0: not). A sampling thread reads the
child's resident set every 20 ms, and `Timer.observer` marks each stage's span, so the
table gives per stage the seconds and the peak RSS while it ran; `peak` is the process's
getrusage high-water mark. `anim` is the float64 size of the two animations compared (run) or of
source and result (transfer): the issue's memory bound is 2.5x that. The slopes are the log-log
slopes of each stage's seconds over frame counts (at fixed vertices) and over vertex counts (at
fixed frames): linear time is a slope of 1.

On a virtual machine that hands freed memory back to its host (virtio free page reporting), the
first touch of memory fresh from the system costs far more than the code's own work (about 6 s
a gigabyte on the machine the README's figures come from), and it falls on whichever stage first
grows the process. --warm touches that much memory before the run and keeps it in the heap, so
the stage times show the code alone.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import pathlib
import resource
import shutil
import sys
import tempfile
import threading
import time

HERE = pathlib.Path(__file__).resolve()
ROOT = HERE.parents[2]
SHARED = ROOT.parent / "shared" / "stages"
sys.path.insert(0, str(HERE.parents[1]))

CYCLE = 24
SCALE = 1.5
ROLL = 6


def midpoint_subdivide(triangles, times: int):
    """(edges (E, 2) of the new vertices in order, the new triangles), `times` rounds of the
    four-way midpoint split. New vertex v_j = (p[e_j0] + p[e_j1]) / 2, in order after the old."""
    import numpy as np

    tri = np.asarray(triangles, dtype=np.int64)
    rounds = []
    count = int(tri.max()) + 1
    for _ in range(times):
        e = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
        e.sort(axis=1)
        edges, inverse = np.unique(e, axis=0, return_inverse=True)
        mid = count + inverse.reshape(3, -1).T                       # (T, 3): mid of 01, 12, 20
        a, b, c = tri.T
        m01, m12, m20 = mid.T
        tri = np.stack([np.stack([a, m01, m20], 1), np.stack([m01, b, m12], 1),
                        np.stack([m20, m12, c], 1), np.stack([m01, m12, m20], 1)], 1).reshape(-1, 3)
        rounds.append(edges)
        count += len(edges)
    return rounds, tri


def subdivided_points(points, rounds):
    import numpy as np

    for edges in rounds:
        points = np.concatenate([points, 0.5 * (points[..., edges[:, 0], :] + points[..., edges[:, 1], :])],
                                axis=-2)
    return points


def write_clip(path, points_of_frame, frames, triangles, *, tcps, up_axis, mpu, prim):
    """A mesh stage written a frame at a time (the clip is never whole in memory here)."""
    import numpy as np
    from pxr import Usd, UsdGeom, Vt

    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, up_axis)
    UsdGeom.SetStageMetersPerUnit(stage, mpu)
    stage.SetTimeCodesPerSecond(tcps)
    stage.SetFramesPerSecond(tcps)
    root = UsdGeom.Xform.Define(stage, prim.rsplit("/", 1)[0])
    stage.SetDefaultPrim(root.GetPrim())
    mesh = UsdGeom.Mesh.Define(stage, prim)
    mesh.GetFaceVertexCountsAttr().Set(Vt.IntArray.FromNumpy(np.full(len(triangles), 3, np.int32)))
    mesh.GetFaceVertexIndicesAttr().Set(Vt.IntArray.FromNumpy(triangles.reshape(-1).astype(np.int32)))
    mesh.GetSubdivisionSchemeAttr().Set("none")
    attr = mesh.GetPointsAttr()
    for f in range(frames):
        attr.Set(Vt.Vec3fArray.FromNumpy(points_of_frame(f).astype(np.float32)), float(f + 1))
    stage.SetStartTimeCode(1.0)
    stage.SetEndTimeCode(float(frames))
    stage.GetRootLayer().Save()


def make_case(folder: pathlib.Path, subdivisions: int, frames: int) -> dict:
    import numpy as np
    from usd_retarget.usd.reading import read_animation, read_rest

    gallop = read_animation(str(SHARED / "horse_gallop.usdc"))
    rest = read_rest(str(SHARED / "horse_reference.usdc"))
    rounds, tri = midpoint_subdivide(gallop.topology.triangles, subdivisions)
    cycle = subdivided_points(np.asarray(gallop.points[:CYCLE], np.float64), rounds)
    kw = dict(tcps=float(gallop.time_codes_per_second), up_axis=gallop.up_axis, mpu=gallop.meters_per_unit)
    tag = f"s{subdivisions}_f{frames}"
    case = {"vertices": int(cycle.shape[1]), "frames": frames, "triangles": int(len(tri)),
            "source": folder / f"source_{tag}.usdc", "target": folder / f"target_{tag}.usdc",
            "rest": folder / f"rest_s{subdivisions}.usdc", "target_rest": folder / f"rest15_s{subdivisions}.usdc",
            "markers": folder / "markers_self.json"}
    if not case["source"].exists():
        write_clip(case["source"], lambda f: cycle[f % CYCLE], frames, tri, prim="/Horse/Mesh", **kw)
        write_clip(case["target"], lambda f: SCALE * cycle[(f - ROLL) % CYCLE], frames, tri, prim="/Big/Mesh", **kw)
    if not case["rest"].exists():
        rest_points = subdivided_points(np.asarray(rest.points, np.float64), rounds)
        write_clip(case["rest"], lambda f: rest_points, 1, tri, prim="/Rest/Mesh", **kw)
        write_clip(case["target_rest"], lambda f: SCALE * rest_points, 1, tri, prim="/BigRest/Mesh", **kw)
    if not case["markers"].exists():
        shared = json.loads((SHARED / "horse_camel_markers.json").read_text())
        base = int(shared.get("index_base", 0))
        horse = sorted({int(p[0]) - base for p in shared["pairs"]})
        case["markers"].write_text(json.dumps({"index_base": 0, "pairs": [[i, i] for i in horse]}))
    return case


class Sampler:
    """The process's resident set every `period` seconds, and the peak while each stage ran."""

    def __init__(self, period: float = 0.02):
        self.samples: list[tuple[float, float]] = []
        self.stages: dict[str, float] = {}
        self.period = period
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _rss_mb(self) -> float:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * resource.getpagesize() / 2**20

    def _run(self):
        while not self._stop.is_set():
            self.samples.append((time.perf_counter(), self._rss_mb()))
            time.sleep(self.period)

    def mark(self, name: str, t0: float, t1: float) -> None:
        peak = max([r for t, r in self.samples if t0 <= t <= t1] + [self._rss_mb()])
        self.stages[name] = max(self.stages.get(name, 0.0), peak)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()


def _child(queue, kind: str, case: dict, out: str, warm: bool = False, options: dict | None = None) -> None:
    import contextlib

    import numpy as np
    from usd_retarget.cli.process import tuned_process
    from usd_retarget.heap import retained_heap

    anim_gb = 2 * case["frames"] * case["vertices"] * 3 * np.dtype(np.float64).itemsize / 1e9
    with contextlib.ExitStack() as stack:
        stack.enter_context(tuned_process())     # the child's process is tuned as the CLI's is
        if warm:                 # touch the memory the run will need, and keep it in the heap
            stack.enter_context(retained_heap())
            np.ones(int(anim_gb * 1e9) // 8)          # made, touched and freed
        _measured(queue, kind, case, out, anim_gb, options or {})


def _measured(queue, kind: str, case: dict, out: str, anim_gb: float, options: dict) -> None:
    from usd_retarget import pipeline
    from usd_retarget.pipeline.stages import Timer

    with Sampler() as sampler:
        Timer.observer = sampler.mark
        t0 = time.perf_counter()
        if kind == "run":
            res = pipeline.retarget(str(case["source"]), str(case["target"]), out,
                                    pipeline.RetargetOptions(**options) if options else None, progress=False, force=True)
            r = res.report
            extra = {"success": r["objective"]["success"], "iterations": r["objective"]["iterations"],
                     "momentum": (r["momentum"]["before"]["total_rms"], r["momentum"]["after"]["total_rms"]),
                     "edge_change": r["deformation"]["max_edge_change"],
                     "residual_percent": r["segments"]["source"]["rigid_fit_residual_percent"]}
            if "rig" in r:                      # --run-option write=both: the rig layer against the points layer
                rig_out = pathlib.Path(r["rig"]["output"])
                extra["rig"] = {"blend_shapes": r["rig"].get("blend_shapes"), "rms": r["rig"].get("rms_relative"),
                                "max": r["rig"].get("max_relative"), "rig_mb": rig_out.stat().st_size / 1e6}
                if rig_out != pathlib.Path(out):
                    extra["rig"]["points_mb"] = pathlib.Path(out).stat().st_size / 1e6
                    extra["rig"]["share"] = extra["rig"]["rig_mb"] / extra["rig"]["points_mb"]
        else:
            res = pipeline.transfer_stage(str(case["source"]), str(case["rest"]), str(case["target_rest"]), out,
                                          markers_path=str(case["markers"]), progress=False, force=True,
                                          cache=False)
            r = res.report
            extra = {}
        wall = time.perf_counter() - t0
    Timer.observer = None
    queue.put({"wall": wall, "stages": r["timings"], "rss": sampler.stages,
               "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
               "anim_gb": anim_gb, **extra})


def measure(kind: str, case: dict, out: str, warm: bool = False, options: dict | None = None) -> dict:
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    proc = ctx.Process(target=_child, args=(queue, kind, case, out, warm, options))
    proc.start()
    try:
        result = queue.get(timeout=4 * 3600)
    finally:
        proc.join()
    if proc.exitcode:
        raise SystemExit(f"{kind} at {case['vertices']} x {case['frames']}: the child exited {proc.exitcode}")
    return result


def slope(xs, ys) -> float:
    lx, ly = [math.log(x) for x in xs], [math.log(max(y, 1e-3)) for y in ys]
    mx, my = sum(lx) / len(lx), sum(ly) / len(ly)
    return sum((a - mx) * (b - my) for a, b in zip(lx, ly)) / sum((a - mx) ** 2 for a in lx)


def _option_value(text: str):
    """A --run-option value: an int, else a float, else the text."""
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def main(argv=None) -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--frames", default="240,480,1000")
    parser.add_argument("--subdivisions", default="1,2")
    parser.add_argument("--only", choices=["run", "transfer"])
    parser.add_argument("--keep", help="folder for the generated stages (kept; reused when present)")
    parser.add_argument("--warm", action="store_true",
                        help="first touch as much memory as the two float64 animations and keep it in the "
                             "heap (usd_retarget.heap), so that no stage meets memory fresh from the system: "
                             "times without a virtual machine's first-touch cost; the RSS figures then "
                             "include that memory, so read them from a run without --warm")
    parser.add_argument("--run-option", action="append", default=[], metavar="KEY=VALUE",
                        help="a RetargetOptions field for `run` (repeatable)")
    args = parser.parse_args(argv)
    options = {}
    for item in args.run_option:
        key, _, value = item.partition("=")
        options[key] = _option_value(value)
    if not SHARED.is_dir():
        print(f"skipped: {SHARED} is absent")
        return 0
    folder = pathlib.Path(args.keep or tempfile.mkdtemp(prefix="bench_scale_"))
    folder.mkdir(parents=True, exist_ok=True)
    frame_counts = [int(x) for x in args.frames.split(",")]
    subdivisions = [int(x) for x in args.subdivisions.split(",")]
    kinds = [args.only] if args.only else ["run", "transfer"]
    results: dict = {}
    try:
        for s in subdivisions:
            for frames in frame_counts:
                case = make_case(folder, s, frames)
                for kind in kinds:
                    res = measure(kind, case, str(folder / f"{kind}_out.usdc"), args.warm,
                                  options if kind == "run" else None)
                    results[(kind, case["vertices"], frames)] = res
                    stages = "  ".join(f"{k} {v:.1f}s/{res['rss'].get(k, 0) / 1024:.2f}GB"
                                       for k, v in res["stages"].items())
                    extra = {k: v for k, v in res.items() if k not in ("wall", "stages", "rss", "peak_mb", "anim_gb")}
                    print(f"{kind + ' warm' * args.warm:8s} {case['vertices']:>7d} x {frames:>4d}: {res['wall']:7.1f} s, peak "
                          f"{res['peak_mb'] / 1024:5.2f} GB = {res['peak_mb'] / 1024 / res['anim_gb']:.2f}x the "
                          f"float64 animations ({res['anim_gb']:.2f} GB) | {stages} | {extra}", flush=True)
                if not args.keep:
                    for key in ("source", "target"):
                        case[key].unlink(missing_ok=True)
        for kind in kinds:
            for v in sorted({k[1] for k in results if k[0] == kind}):
                rows = sorted((f, r) for (k2, v2, f), r in results.items() if k2 == kind and v2 == v)
                if len(rows) < 2:
                    continue
                fs = [f for f, _ in rows]
                names = list(rows[-1][1]["stages"])
                slopes = {n: slope(fs, [r["stages"].get(n, 0.0) for _, r in rows]) for n in names}
                slopes["wall"] = slope(fs, [r["wall"] for _, r in rows])
                print(f"slope over frames, {kind} at {v} vertices: " +
                      ", ".join(f"{n} {x:.2f}" for n, x in slopes.items()))
    finally:
        if not args.keep:
            shutil.rmtree(folder, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Skinned-input benchmark: read_animation of a UsdSkel rig against the same motion as a point cache.

    python tests/benchmarks/bench_skinning.py [--vertices 135000 --frames 240 --joints 24 --influences 4]

Cases: the sample rig (quadruped_skinned.usdc), a rig fitted to the shared horse gallop (one
rigid bone per segment, as tests/test_skinning.py builds it), and a synthetic rig of the given
size. For each it prints, measured in a fresh child process each so that peak RSS is that
step's own:

- `skinned`: read_animation of the rig (usd-core's skinning per frame, in memory);
- `cache`: read_animation of USD's bake of the same rig (UsdSkel.BakeSkinning, exported);
- `bake`: UsdSkel.BakeSkinning itself, for scale;

with the ratio skinned / cache (the cost of skinning on read) and the float64 size of the
animation next to the peak RSS.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import pathlib
import resource
import sys
import tempfile
import time

import numpy as np

HERE = pathlib.Path(__file__).resolve()
sys.path.insert(0, str(HERE.parents[1]))            # tests/ (conftest's rig writers)
SHARED = HERE.parents[2].parent / "shared" / "stages"
SAMPLES = HERE.parents[2] / "sample_stages"


def _child(queue, what: str, path: str, out: str | None) -> None:
    import usd_retarget  # noqa: F401
    from usd_retarget.usd.reading import read_animation

    t0 = time.perf_counter()
    if what == "read":
        anim = read_animation(path)
        shape = anim.points.shape
    else:
        from pxr import Gf, Usd, UsdSkel

        stage = Usd.Stage.Open(path)
        stage.SetEditTarget(stage.GetSessionLayer())
        for prim in stage.Traverse():
            if prim.IsA(UsdSkel.Root):
                UsdSkel.BakeSkinning(UsdSkel.Root(prim), Gf.Interval(stage.GetStartTimeCode(),
                                                                      stage.GetEndTimeCode()))
        stage.Export(out)
        shape = None
    queue.put((time.perf_counter() - t0, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, shape))


def measure(what: str, path: str, out: str | None = None):
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    proc = ctx.Process(target=_child, args=(queue, what, path, out))
    proc.start()
    result = queue.get()
    proc.join()
    return result


def synthetic_rig(path: str, vertices: int, frames: int, joints: int, influences: int) -> str:
    """A tube of `vertices` points along X with a chain of `joints` joints bending it in waves;
    each point blends its `influences` nearest joints."""
    from conftest import write_rig_stage

    ring = 32
    rings = max(vertices // ring, 2)
    x = np.linspace(0.0, 4.0, rings)
    a = np.linspace(0, 2 * np.pi, ring, endpoint=False)
    rest = np.stack([np.repeat(x, ring), np.tile(0.2 * np.cos(a), rings), np.tile(0.2 * np.sin(a), rings)], 1)
    r, k = np.meshgrid(np.arange(rings - 1), np.arange(ring), indexing="ij")
    p0 = (r * ring + k).reshape(-1)
    p1 = (r * ring + (k + 1) % ring).reshape(-1)
    quads = np.stack([p0, p1, p1 + ring, p0 + ring], axis=1)
    pivots = np.linspace(0.0, 4.0, joints, endpoint=False)
    names, path_so_far = [], ""
    for j in range(joints):
        path_so_far = f"{path_so_far}/j{j}" if path_so_far else f"j{j}"
        names.append(path_so_far)
    t = np.arange(frames)[:, None]
    angle = 0.15 * np.sin(2 * np.pi * (t / 48.0 - np.arange(joints)[None, :] / joints))   # (F, J)
    local = np.tile(np.eye(4), (frames, joints, 1, 1))
    c, s = np.cos(angle), np.sin(angle)
    local[:, :, 0, 0], local[:, :, 0, 1], local[:, :, 1, 0], local[:, :, 1, 1] = c, s, -s, c
    step = np.diff(np.concatenate([[0.0], pivots]))
    local[:, :, 3, 0] = step[None, :]                                   # child joint offset along X
    bind = np.tile(np.eye(4), (joints, 1, 1))
    bind[:, 3, 0] = pivots
    d = np.abs(rest[:, :1] - (pivots[None, :] + 2.0 / joints))
    nearest = np.argsort(d, axis=1)[:, :influences]
    w = np.exp(-np.take_along_axis(d, nearest, axis=1) / 0.1)
    w /= w.sum(axis=1, keepdims=True)
    return str(write_rig_stage(path, rest, np.full(len(quads), 4), quads.reshape(-1), names, local, nearest, w,
                               times=np.arange(1, frames + 1, dtype=float), bind=bind, root="/Tube"))


def horse_rig(path: str) -> str:
    import usd_retarget  # noqa: F401
    from conftest import rigid_rig
    from usd_retarget.usd.reading import read_animation
    from usd_retarget.geometry.rigid import vertex_labels_from_triangles
    from usd_retarget.segmentation.segment import segment

    horse = read_animation(SHARED / "horse_gallop.usdc")
    seg = segment(horse.points[::4], horse.topology, k=14)
    labels = vertex_labels_from_triangles(horse.triangles, horse.topology.triangle_labels_from_faces(
        seg.face_labels), horse.vertex_count)
    return str(rigid_rig(path, horse, labels, root="/Horse"))


def report(label: str, rig: str, folder: pathlib.Path) -> None:
    cache = str(folder / (pathlib.Path(rig).stem + "_baked.usdc"))
    bake_s, bake_rss, _ = measure("bake", rig, cache)
    skin_s, skin_rss, shape = measure("read", rig)
    cache_s, cache_rss, _ = measure("read", cache)
    gb = np.prod(shape) * 8 / 1e9
    print(f"{label:<26} {shape[0]:>4} x {shape[1]:>7}  skinned {skin_s:7.2f} s {skin_rss:6.0f} MB | "
          f"cache {cache_s:7.2f} s {cache_rss:6.0f} MB | ratio {skin_s / cache_s:4.2f} | "
          f"bake {bake_s:7.2f} s {bake_rss:6.0f} MB | float64 points {gb * 1000:6.0f} MB", flush=True)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--vertices", type=int, default=135_000)
    parser.add_argument("--frames", type=int, default=240)
    parser.add_argument("--joints", type=int, default=24)
    parser.add_argument("--influences", type=int, default=4)
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        folder = pathlib.Path(tmp)
        report("sample quadruped rig", str(SAMPLES / "quadruped_skinned.usdc"), folder)
        if (SHARED / "horse_gallop.usdc").exists():
            report("shared horse, 14 bones", horse_rig(str(folder / "horse_rig.usdc")), folder)
        big = synthetic_rig(str(folder / "tube.usdc"), args.vertices, args.frames, args.joints, args.influences)
        report(f"tube {args.joints} joints x {args.influences}", big, folder)
    return 0


if __name__ == "__main__":
    sys.exit(main())

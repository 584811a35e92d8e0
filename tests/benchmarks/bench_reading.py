"""Reader benchmark: read_animation against a bare loop of attr.Get(t) on the same stage.

    python tests/benchmarks/bench_reading.py [--vertices 100000 --frames 500]

Prints seconds, MB/s (float32 point data) and the ratio reader / bare loop into the reader's own
dtype (target <= 1.5).
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import tempfile
import time

import numpy as np

import usd_retarget  # noqa: F401
from pxr import Usd, UsdGeom, Vt
from usd_retarget.usd.reading import read_animation

SHARED = pathlib.Path(__file__).resolve().parents[2].parent / "shared" / "stages"


def synthetic_stage(path: str, vertices: int, frames: int) -> str:
    rng = np.random.default_rng(0)
    n_side = int(np.ceil(np.sqrt(vertices / 2)))
    base = rng.normal(size=(vertices, 3)).astype(np.float32)
    tri = rng.integers(0, vertices, size=(2 * n_side * n_side, 3))
    stage = Usd.Stage.CreateNew(path)
    stage.SetStartTimeCode(1)
    stage.SetEndTimeCode(frames)
    mesh = UsdGeom.Mesh.Define(stage, "/Big/Mesh")
    stage.SetDefaultPrim(stage.GetPrimAtPath("/Big"))
    mesh.GetFaceVertexCountsAttr().Set(Vt.IntArray(len(tri), 3))
    mesh.GetFaceVertexIndicesAttr().Set(Vt.IntArray.FromNumpy(tri.reshape(-1).astype(np.int32)))
    attr = mesh.GetPointsAttr()
    for t in range(1, frames + 1):
        attr.Set(Vt.Vec3fArray.FromNumpy(base + np.float32(0.001 * t)), t)
    stage.GetRootLayer().Save()
    return path


def bare_loop(path: str, prim: str, dtype) -> float:
    """attr.Get(t) for every sample; with a dtype, the values land in one (frames, V, 3) array of
    it, which is the least any reader returning that array must do. Without one, usdc's zero-copy
    arrays are never touched and the loop measures almost nothing. Both run under the process's
    NumPy setting (NUMPY_MADVISE_HUGEPAGE), so they allocate alike. The time includes closing the
    stage again, as read_animation's does (its stage goes when it returns), and not freeing the
    array, as the reader's is not."""
    t0 = time.perf_counter()
    kept = _bare_read(path, prim, dtype)          # the array outlives the timing, like the reader's
    seconds = time.perf_counter() - t0
    del kept
    return seconds


def _bare_read(path: str, prim: str, dtype):
    stage = Usd.Stage.Open(path)
    attr = UsdGeom.Mesh(stage.GetPrimAtPath(prim)).GetPointsAttr()
    times = attr.GetTimeSamples()
    if dtype is None:
        for t in times:
            attr.Get(t)
        return None
    out = None
    for i, t in enumerate(times):
        v = np.asarray(attr.Get(t))
        if out is None:
            out = np.empty((len(times),) + v.shape, dtype=dtype)
        out[i] = v
    return out


def reader(path: str) -> tuple[float, tuple, np.dtype]:
    t0 = time.perf_counter()
    anim = read_animation(path)
    return time.perf_counter() - t0, anim.points.shape, anim.points.dtype


def measure(label: str, path: str, prim: str, repeats: int = 5) -> None:
    """The ratio is against the bare loop into the reader's own dtype (float32 for a stage whose
    world points are the stored values)."""
    lazy, bare32, bare64, ours = [], [], [], []
    for _ in range(repeats):  # interleaved, so load on the machine hits all of them alike
        lazy.append(bare_loop(path, prim, None))
        bare32.append(bare_loop(path, prim, np.float32))
        bare64.append(bare_loop(path, prim, np.float64))
        t, shape, dtype = reader(path)
        ours.append(t)
    lazy, bare32, bare64, ours = min(lazy), min(bare32), min(bare64), min(ours)
    bare = bare32 if dtype == np.float32 else bare64
    mb = shape[0] * shape[1] * 3 * 4 / 1e6
    print(f"{label:<22} {shape[0]:>4} x {shape[1]:>6}  Get only {lazy:6.4f} s | "
          f"Get into float32 {bare32:6.4f} s | into float64 {bare64:6.4f} s | "
          f"read_animation ({dtype}) {ours:6.4f} s ({mb / ours:5.0f} MB/s) | "
          f"ratio {ours / bare:4.2f} against the {dtype} loop (target <= 1.5)")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--vertices", type=int, default=100_000)
    parser.add_argument("--frames", type=int, default=500)
    args = parser.parse_args(argv)
    if (SHARED / "horse_gallop.usdc").exists():
        measure("horse_gallop.usdc", str(SHARED / "horse_gallop.usdc"), "/Horse/Mesh")
    with tempfile.TemporaryDirectory() as tmp:
        path = synthetic_stage(str(pathlib.Path(tmp) / "big.usdc"), args.vertices, args.frames)
        measure(f"synthetic {args.vertices}v", path, "/Big/Mesh")
    return 0


if __name__ == "__main__":
    sys.exit(main())

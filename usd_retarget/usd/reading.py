"""Reading: open USD stages and turn a mesh's time-sampled points into a MeshAnimation."""

from __future__ import annotations

import os

import numpy as np
from pxr import Sdf, Tf, Usd, UsdGeom, UsdPhysics

from . import schema
from ..errors import StageError, TopologyError
from ..geometry.mesh import MeshAnimation, RestMesh, Topology

MIN_FRAMES = 4


def open_stage(path) -> Usd.Stage:
    """Open any stage USD reads (usda/usdc/usdz; composition resolves through USD)."""
    if isinstance(path, Usd.Stage):
        return path
    path = os.fspath(path)
    if not os.path.exists(path):
        raise StageError("no such file", path)
    if os.path.isdir(path):
        raise StageError("is a folder, not a USD file", path)
    try:
        layer = Sdf.Layer.FindOrOpen(path)
    except Tf.ErrorException as exc:
        raise StageError(f"cannot be read as USD: {_first_line(exc)}", path, detail=str(exc).strip()) from None
    if layer is None:
        raise StageError("cannot be read as USD", path)
    try:
        stage = Usd.Stage.Open(layer)
    except Tf.ErrorException as exc:  # pragma: no cover - composition failures are rare
        raise StageError(f"cannot be opened: {_first_line(exc)}", path, detail=str(exc).strip()) from None
    if not stage.GetPseudoRoot().GetAllChildren():
        raise StageError("layer is empty: no prims", path)
    return stage


def _first_line(exc: Exception) -> str:
    """USD's reason, in one line and without its C++ location: from "Error in 'pxr...::F' at line
    N in file X.cpp : 'reason'" the reason, with the layer's own path dropped (the message names
    the file already) and a parser's "file:line:col:" kept as "line L, column C"."""
    import re

    text = str(exc).strip()
    reasons = [m.group(1) for m in re.finditer(r"in file [^:]+ : '(.*?)'\s*(?=$|\n\s*Error in)", text, re.S)]
    reason = (reasons[0] if reasons else text.splitlines()[0] if text else "").strip()
    reason = re.sub(r"<[^>]*>\s*", "", reason)                    # the layer's path (the message names it)
    located = re.match(r"^.+?:(\d+):(\d+):\s*(.*)$", reason, re.S)
    if located:
        reason = f"line {located.group(1)}, column {located.group(2)}: {located.group(3)}"
    reason = " ".join(reason.replace("Failed to open layer", "").split())
    reason = re.sub(r"^is ", "", re.sub(r"( at '')?( in)?$", "", reason))
    return reason[:200] or "USD gave no reason"


def stage_path(stage: Usd.Stage) -> str:
    return stage.GetRootLayer().realPath or stage.GetRootLayer().identifier


def find_mesh(stage: Usd.Stage, prim: str | None = None, animated: bool = True) -> UsdGeom.Mesh:
    """The mesh to work on: `prim` if given, else the one (animated) mesh under the defaultPrim.

    With animated=True only meshes whose points are time-sampled qualify.
    """
    path = stage_path(stage)
    if prim:
        try:
            sdf_path = Sdf.Path(prim)
        except Exception:  # noqa: BLE001 - Sdf raises a generic error for bad paths
            raise StageError("is not a valid prim path", path, prim) from None
        p = stage.GetPrimAtPath(sdf_path) if sdf_path.IsAbsolutePath() else Usd.Prim()
        if not p:
            raise StageError("no prim at this path", path, prim)
        if not p.IsA(UsdGeom.Mesh):
            raise StageError(f"is a {p.GetTypeName() or 'typeless prim'}, not a Mesh", path, prim)
        return UsdGeom.Mesh(p)
    root = stage.GetDefaultPrim() or stage.GetPseudoRoot()
    meshes = [UsdGeom.Mesh(p) for p in Usd.PrimRange(root) if p.IsA(UsdGeom.Mesh)]
    if not meshes and root != stage.GetPseudoRoot():
        meshes = [UsdGeom.Mesh(p) for p in stage.Traverse() if p.IsA(UsdGeom.Mesh)]
    if not meshes:
        raise StageError("no UsdGeom.Mesh in the stage", path)
    if animated:
        moving = [m for m in meshes if m.GetPointsAttr().GetNumTimeSamples() > 0 or _skinned_motion(m)]
        if not moving:
            names = ", ".join(str(m.GetPath()) for m in meshes[:5])
            raise StageError(f"no mesh has time-sampled points or a skeleton animation (meshes: {names})",
                             path)
        meshes = moving
    if len(meshes) > 1:
        names = ", ".join(str(m.GetPath()) for m in meshes)
        kind = "animated meshes" if animated else "meshes"
        raise StageError(f"{len(meshes)} {kind} found, choose one with --prim: {names}", path)
    return meshes[0]


def _skinned_motion(mesh: UsdGeom.Mesh) -> bool:
    """Whether UsdSkel skinning animates the mesh (bad skinning data raises StageError)."""
    from .skel import rig_of, sample_times

    rig = rig_of(mesh)
    return rig is not None and sample_times(mesh, rig).size > 0


def stage_units(stage: Usd.Stage) -> dict:
    """metersPerUnit, kilogramsPerUnit, upAxis and timeCodesPerSecond of a stage."""
    return {
        "meters_per_unit": float(UsdGeom.GetStageMetersPerUnit(stage)),
        "kilograms_per_unit": float(UsdPhysics.GetStageKilogramsPerUnit(stage)),
        "up_axis": str(UsdGeom.GetStageUpAxis(stage)),
        "time_codes_per_second": float(stage.GetTimeCodesPerSecond()),
    }


def check_units(units: dict, path: str, prim: str | None = None) -> dict:
    """The stage_units, refused (StageError) where no measure can use them: an upAxis USD does not
    allow (only "Y" or "Z"), a metersPerUnit, kilogramsPerUnit or timeCodesPerSecond that is not a
    positive finite number."""
    if units["up_axis"] not in ("Y", "Z"):
        raise StageError(f"upAxis is {units['up_axis']!r}; USD allows only \"Y\" or \"Z\"", path, prim)
    for key, name in (("meters_per_unit", "metersPerUnit"), ("kilograms_per_unit", "kilogramsPerUnit"),
                      ("time_codes_per_second", "timeCodesPerSecond")):
        value = units.get(key)
        if value is not None and not (np.isfinite(value) and value > 0):
            raise StageError(f"{name} is {value:g}; it must be a positive number", path, prim)
    return units


def animation_time_codes(stage: Usd.Stage, attr, frame_step: float | None = None) -> np.ndarray:
    """Every authored sample inside [startTimeCode, endTimeCode] (all samples if no range);
    with frame_step, a regular grid over that span instead.

    attr: an attribute whose samples count, or the sample times themselves (an array)."""
    samples = np.asarray(attr.GetTimeSamples() if hasattr(attr, "GetTimeSamples") else attr,
                         dtype=np.float64)
    if stage.HasAuthoredTimeCodeRange():
        lo, hi = stage.GetStartTimeCode(), stage.GetEndTimeCode()
        samples = samples[(samples >= lo - 1e-9) & (samples <= hi + 1e-9)]
    if frame_step is not None and samples.size:
        if frame_step <= 0:
            raise StageError(f"frame step must be positive, got {frame_step}", stage_path(stage))
        lo = stage.GetStartTimeCode() if stage.HasAuthoredTimeCodeRange() else samples[0]
        hi = stage.GetEndTimeCode() if stage.HasAuthoredTimeCodeRange() else samples[-1]
        samples = np.arange(lo, hi + 1e-9, frame_step, dtype=np.float64)
    return samples


def read_topology(mesh: UsdGeom.Mesh, vertex_count: int, time_codes=None) -> Topology:
    """Authored faces, checked to be well formed and (over time_codes) unchanging."""
    path, prim = stage_path(mesh.GetPrim().GetStage()), str(mesh.GetPath())
    counts_attr, index_attr = mesh.GetFaceVertexCountsAttr(), mesh.GetFaceVertexIndicesAttr()
    t0 = Usd.TimeCode.Default() if time_codes is None or not len(time_codes) else Usd.TimeCode(time_codes[0])
    counts = counts_attr.Get(t0)
    indices = index_attr.Get(t0)
    if counts is None or indices is None or len(counts) == 0:
        raise TopologyError("mesh has no faces (faceVertexCounts/faceVertexIndices empty)", path, prim)
    counts = np.asarray(counts, dtype=np.int64)
    indices = np.asarray(indices, dtype=np.int64)
    for attr, first in ((counts_attr, counts), (index_attr, indices)):
        if attr.GetNumTimeSamples() > 1 and time_codes is not None:
            for t in attr.GetTimeSamples():
                if not np.array_equal(np.asarray(attr.Get(t), dtype=np.int64), first):
                    raise TopologyError(f"{attr.GetName()} changes over time (at time {t:g})", path, prim)
    if np.any(counts < 3):
        bad = int(np.flatnonzero(counts < 3)[0])
        raise TopologyError(f"face {bad} has {int(counts[bad])} vertices (at least 3 needed)", path, prim)
    if counts.sum() != indices.size:
        raise TopologyError(f"faceVertexCounts sum to {int(counts.sum())} but there are "
                            f"{indices.size} faceVertexIndices", path, prim)
    if indices.size and (indices.min() < 0 or indices.max() >= vertex_count):
        bad = int(indices[(indices < 0) | (indices >= vertex_count)][0])
        raise TopologyError(f"face vertex index {bad} out of range for {vertex_count} points", path, prim)
    return Topology.from_faces(counts, indices, vertex_count)


def _local_to_world(prim: Usd.Prim, time_codes: np.ndarray) -> np.ndarray:
    """(frames, 4, 4) local-to-world matrices (USD row-vector convention)."""
    varying = False
    p = prim
    while p and not p.IsPseudoRoot():
        xf = UsdGeom.Xformable(p)
        if xf and xf.TransformMightBeTimeVarying():
            varying = True
            break
        p = p.GetParent()
    if not varying:
        m = np.array(UsdGeom.XformCache(Usd.TimeCode(time_codes[0]) if len(time_codes)
                                        else Usd.TimeCode.Default()).GetLocalToWorldTransform(prim))
        return np.broadcast_to(m, (max(len(time_codes), 1), 4, 4)).copy()
    cache = UsdGeom.XformCache()
    out = np.empty((len(time_codes), 4, 4))
    for i, t in enumerate(time_codes):
        cache.SetTime(Usd.TimeCode(t))
        out[i] = np.array(cache.GetLocalToWorldTransform(prim))
    return out


def _identity(matrices: np.ndarray) -> bool:
    """Whether every (4, 4) matrix is exactly the identity (then the points are the world points)."""
    return bool((np.asarray(matrices) == np.eye(4)).all())


def to_world(points: np.ndarray, matrices: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """Apply (frames, 4, 4) row-vector matrices to (frames, V, 3) points, a frame at a time into
    `out` (which may be `points`: the reader transforms its own array in place) or a new float64
    array. Each frame is transformed in float64 and then stored in out's dtype. Identity matrices
    return the points themselves."""
    if _identity(matrices):
        return points
    out = np.empty(np.shape(points)) if out is None else out
    for f in range(len(points)):
        out[f] = np.asarray(points[f], dtype=np.float64) @ matrices[f, :3, :3] + matrices[f, 3, :3]
    return out


#: float32 world points may round by at most this fraction of the clip's bounding diagonal
FLOAT32_TOLERANCE = 1e-6


def world_precision(points: np.ndarray, matrices: np.ndarray) -> type:
    """np.float32 when the world points of (frames, V, 3) float32 local `points` under the
    (frames, 4, 4) `matrices` keep float32 within FLOAT32_TOLERANCE of the clip's size, else
    np.float64.

    Identity matrices keep the stored values exactly. Otherwise the rounding of a world
    coordinate is at most 2⁻²⁴ of its magnitude, bounded per frame by |t|∞ + ‖M‖∞ max|local|;
    the size is the first frame's world bounding diagonal. A mesh placed far from the origin
    for its size (more than about 16 diagonals at the default tolerance) stays float64.
    """
    if _identity(matrices):
        return np.float32
    local = np.abs(points).max(axis=(1, 2)).astype(np.float64)                 # (F,)
    linear = np.abs(matrices[:, :3, :3]).sum(axis=2).max(axis=1)             # row-vector ‖M‖∞
    bound = float((np.abs(matrices[:, 3, :3]).max(axis=1) + linear * local).max())
    first = to_world(points[:1], matrices[:1])[0]
    diagonal = float(np.linalg.norm(np.ptp(np.asarray(first, dtype=np.float64), axis=0)))
    return np.float32 if bound * 2.0 ** -24 <= FLOAT32_TOLERANCE * diagonal else np.float64


#: the largest coordinate the reader takes, in stage units: beyond it float32 sums of squares
#: (lengths, the finiteness check) overflow for ordinary meshes, and nothing measures it sensibly
MAX_COORDINATE = 1e15


def _check_finite(points: np.ndarray, path: str, prim: str, time_codes=None) -> None:
    """Every coordinate finite and at most MAX_COORDINATE in size, else StageError."""
    bad = ~np.isfinite(points).all(axis=-1)
    what = "is NaN or infinite"
    if not bad.any():
        bad = (np.abs(points) > MAX_COORDINATE).any(axis=-1)
        what = f"has a coordinate beyond {MAX_COORDINATE:g} stage units"
    if bad.any():
        where = np.argwhere(bad)[0]
        when = "" if time_codes is None else f" at time {time_codes[where[0]]:g}"
        raise StageError(f"point {int(where[-1])} {what}{when}", path, prim)


def read_animation(source, prim: str | None = None, frame_step: float | None = None,
                   dtype=None) -> MeshAnimation:
    """Read a deforming mesh: points (frames, vertices, 3) in world space.

    source: a file path or an open Usd.Stage; prim: the mesh path (else the one animated mesh).
    dtype: the points' precision. None (default) keeps them as the stage stores them, float32,
    where that holds the world points exactly or within FLOAT32_TOLERANCE (world_precision), and
    float64 otherwise; a UsdSkel-skinned mesh is float64. np.float64 or np.float32 forces it.
    float32 halves the memory of a long, dense clip; every measure reads it a block at a time in
    float64.
    """
    from .skel import queries, rig_of, sample_times

    stage = open_stage(source)
    path = stage_path(stage)
    mesh = find_mesh(stage, prim, animated=True)
    prim_path = str(mesh.GetPath())
    attr = mesh.GetPointsAttr()
    rig = rig_of(mesh)
    found = queries(mesh, rig) if rig is not None else None
    samples = sample_times(mesh, rig, found) if rig is not None else attr
    if rig is None and attr.GetNumTimeSamples() == 0:
        raise StageError("points are not time-sampled (a static mesh, not an animation)", path, prim_path)
    if rig is not None and not len(samples):
        raise StageError(f"is skinned by {rig.skeleton}, but nothing that skins it is "
                         "time-sampled (no SkelAnimation samples): a rest pose, not an animation", path, prim_path)
    units = check_units(stage_units(stage), path, prim_path)
    times = animation_time_codes(stage, samples, frame_step)
    if times.size < MIN_FRAMES:
        raise StageError(f"only {times.size} frame(s) in the time range; at least {MIN_FRAMES} needed",
                         path, prim_path)
    if rig is not None:
        points = _skinned(mesh, rig, times, path, prim_path, found)
    else:
        points = _sampled_points(attr, times, path, prim_path)
    n_vert = points.shape[1]
    topology = read_topology(mesh, n_vert, times)
    l2w = _local_to_world(mesh.GetPrim(), times)
    if rig is None:
        want = np.dtype(world_precision(points, l2w) if dtype is None else dtype)
        world = points if want == points.dtype else np.empty(points.shape, dtype=want)
        points = to_world(points, l2w, out=world).astype(want, copy=False)
    elif dtype is not None:
        points = points.astype(dtype, copy=False)
    return MeshAnimation(
        points=points,
        time_codes=times,
        seconds=times / units["time_codes_per_second"],
        topology=topology,
        local_to_world=l2w,
        prim_path=prim_path,
        stage_path=path,
        subset_families=tuple(sorted(UsdGeom.Subset.GetAllGeomSubsetFamilyNames(mesh))),
        rig=rig,
        **units,
    )


def _sampled_points(attr: Usd.Attribute, times: np.ndarray, path: str, prim_path: str) -> np.ndarray:
    """Time-sampled points as authored (local space): (frames, V, 3) float32, checked."""
    get = attr.Get
    first = get(float(times[0]))
    n_vert = len(first)
    points = np.empty((times.size, n_vert, 3), dtype=np.float32)
    shape = (n_vert, 3)
    for i, t in enumerate(times.tolist()):
        value = np.asarray(first if i == 0 else get(t))
        if value.shape != shape:
            got = value.shape[0] if value.ndim else 0
            raise TopologyError(f"vertex count changes over time: {n_vert} at time {times[0]:g}, "
                                f"{got} at time {t:g}", path, prim_path)
        points[i] = value
    # a sum of squares up to MAX_COORDINATE² means every value is finite and in range (an overflow
    # or a larger sum only triggers the exact check)
    flat = points.reshape(-1)
    with np.errstate(over="ignore", invalid="ignore"):
        total = np.dot(flat, flat)
    if not total <= np.float32(MAX_COORDINATE) ** 2:
        _check_finite(points, path, prim_path, times)
    return points


def _skinned(mesh: UsdGeom.Mesh, rig, times: np.ndarray, path: str, prim_path: str, found) -> np.ndarray:
    """UsdSkel-skinned points in world space: (frames, V, 3) float64, checked."""
    from .skel import skinned_points

    attr = mesh.GetPointsAttr()
    counts = {len(attr.Get(Usd.TimeCode(t)) or []) for t in (attr.GetTimeSamples() or [times[0]])}
    if len(counts) > 1:
        raise TopologyError(f"vertex count changes over time ({', '.join(map(str, sorted(counts)))})",
                            path, prim_path)
    points = skinned_points(mesh, rig, times, found=found)
    _check_finite(points, path, prim_path, times)
    return points


def read_rest(source, prim: str | None = None) -> RestMesh:
    """Read a static mesh (its default points, else its first sample) in world space."""
    stage = open_stage(source)
    path = stage_path(stage)
    mesh = find_mesh(stage, prim, animated=False)
    prim_path = str(mesh.GetPath())
    attr = mesh.GetPointsAttr()
    value = attr.Get(Usd.TimeCode.Default())
    time = Usd.TimeCode.Default()
    if value is None and attr.GetNumTimeSamples():
        time = Usd.TimeCode(attr.GetTimeSamples()[0])
        value = attr.Get(time)
    if value is None or len(value) == 0:
        raise StageError("mesh has no points", path, prim_path)
    points = np.asarray(value, dtype=np.float64)
    _check_finite(points[None], path, prim_path)
    topology = read_topology(mesh, len(points))
    units = check_units(stage_units(stage), path, prim_path)
    units.pop("time_codes_per_second")
    from .skel import bind_pose, rig_of

    if rig_of(mesh) is not None:   # a rigged mesh's points are its bind pose, placed by geomBindTransform
        world = bind_pose(mesh, points)
    else:
        m = np.array(UsdGeom.XformCache(time).GetLocalToWorldTransform(mesh.GetPrim()))
        world = to_world(points[None], m[None])[0]
    return RestMesh(points=world, topology=topology,
                    prim_path=prim_path, stage_path=path, **units)


def other_child_names(source, prim: str, family: str) -> set:
    """Names of the prims under `prim` that are not subsets of `family` (a segment's subset may not
    take one: it would author over that prim)."""
    stage = open_stage(source)
    mesh = stage.GetPrimAtPath(prim)
    ours = {s.GetPrim().GetName() for s in UsdGeom.Subset.GetGeomSubsets(UsdGeom.Imageable(mesh),
                                                                         UsdGeom.Tokens.face, family)}
    return {c.GetName() for c in mesh.GetAllChildren()} - ours


def read_subset_family(source, prim: str, family: str) -> tuple[list[str], np.ndarray] | None:
    """Face labels of a face-subset family on a mesh: (subset names, labels (faces,) int64).

    Returns None when the family is not there. Faces in no subset get -1.
    Raises StageError when the family is not a valid partition of the faces.
    """
    stage = open_stage(source)
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath(prim))
    subsets = UsdGeom.Subset.GetGeomSubsets(mesh, UsdGeom.Tokens.face, family)
    if not subsets:
        return None
    n_faces = len(mesh.GetFaceVertexCountsAttr().Get() or [])
    ok, why = UsdGeom.Subset.ValidateFamily(mesh, UsdGeom.Tokens.face, family)
    family_type = UsdGeom.Subset.GetFamilyType(mesh, family)
    labels = np.full(n_faces, -1, dtype=np.int64)
    names = []
    for i, sub in enumerate(subsets):
        idx = np.asarray(sub.GetIndicesAttr().Get() or [], dtype=np.int64)
        if idx.size and (idx.min() < 0 or idx.max() >= n_faces):
            ok, why = False, f"subset {sub.GetPrim().GetName()} has a face index out of range"
        else:
            labels[idx] = i
        names.append(sub.GetPrim().GetName())
    if not ok or family_type != UsdGeom.Tokens.partition or (labels < 0).any():
        reason = why.strip() if not ok else (
            f"familyType is {family_type!r}, not 'partition'" if family_type != UsdGeom.Tokens.partition
            else f"{int((labels < 0).sum())} faces are in no subset")
        raise StageError(f"subset family {family!r} is not a valid partition of the faces: "
                         f"{reason.splitlines()[0] if reason else 'invalid'}", stage_path(stage), prim)
    return names, labels


def read_markers(source, prim: str | None = None) -> tuple[list[str], np.ndarray] | None:
    """Named correspondence markers on a mesh (retarget:markerNames / retarget:markerIndices)."""
    stage = open_stage(source)
    mesh = find_mesh(stage, prim, animated=False) if prim else None
    if mesh is None:
        try:
            mesh = find_mesh(stage, None, animated=True)
        except StageError:
            mesh = find_mesh(stage, None, animated=False)
    p = mesh.GetPrim()
    idx, names = p.GetAttribute(schema.MARKER_INDICES), p.GetAttribute(schema.MARKER_NAMES)
    if not idx or not idx.HasValue() or not names or not names.HasValue():
        return None
    idx_v, names_v = np.asarray(idx.Get(), dtype=np.int64), [str(n) for n in names.Get()]
    if len(idx_v) != len(names_v):
        raise StageError(f"{schema.MARKER_INDICES} has {len(idx_v)} entries but "
                         f"{schema.MARKER_NAMES} has {len(names_v)}", stage_path(stage), str(p.GetPath()))
    return names_v, idx_v


def read_subset_attribute(source, prim: str, family: str, names, attribute: str) -> list:
    """An attribute's authored value on each named subset of a family (None where unauthored)."""
    stage = open_stage(source)
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath(prim))
    by_name = {s.GetPrim().GetName(): s.GetPrim()
               for s in UsdGeom.Subset.GetGeomSubsets(mesh, UsdGeom.Tokens.face, family)}
    out = []
    for name in names:
        p = by_name.get(name)
        attr = p.GetAttribute(attribute) if p else None
        out.append(attr.Get() if attr and attr.HasAuthoredValue() else None)
    return out


def read_layer_data(source) -> dict:
    """The root layer's customLayerData as plain Python values ({} when there is none)."""
    stage = open_stage(source)
    data = stage.GetRootLayer().customLayerData or {}

    def plain(value):
        if hasattr(value, "items"):
            return {str(k): plain(v) for k, v in value.items()}
        if isinstance(value, (list, tuple)):
            return [plain(v) for v in value]
        return value

    return plain(dict(data))

"""Writing: new USD layers over a target (overrides) and complete stages, saved atomically."""

from __future__ import annotations

import os
import weakref

import numpy as np
from pxr import Sdf, Usd, UsdGeom, UsdPhysics, UsdValidation, Vt

from ..version import TOOL_NAME, __version__
from ..errors import OutputError
from .files import atomic_path, commit, discard, temporary_beside

USD_EXTENSIONS = (".usda", ".usdc", ".usd")

#: bytes of point samples authored between two saves of a streamed (crate) layer
STREAM_BYTES = 1 << 28


def streams(path: str) -> bool:
    """Whether an output at path is written streamed: a crate file (.usdc, or .usd while USD's
    USD_DEFAULT_FILE_FORMAT setting is crate, as USD reads it) saves incrementally, each save appending the samples authored since
    the last and handing them to the file, so the layer never holds the whole clip. A text
    layer (.usda) is written whole at the end."""
    from pxr import Tf

    ext = os.path.splitext(os.fspath(path))[1].lower()
    return ext == ".usdc" or (ext == ".usd" and Tf.GetEnvSetting("USD_DEFAULT_FILE_FORMAT") == "usdc")


class _Streamed:
    """A layer authored in place at a temporary file beside its output: saved every block of
    samples (flush), renamed over the output at the end (finish), removed if never finished
    (discard, also when the object is collected or the interpreter exits)."""

    def __init__(self, output: str):
        self.tmp = temporary_beside(output)
        self.layer = Sdf.Layer.CreateNew(self.tmp)
        if self.layer is None:
            discard(self.tmp)
            raise OutputError("USD could not create the layer", self.tmp)
        self._cleanup = weakref.finalize(self, discard, self.tmp)

    def flush(self) -> None:
        if not self.layer.Save():
            raise OutputError("USD could not save the layer", self.tmp)

    def finish(self, output: str) -> None:
        """The last save, then the rename. The caller drops its own references to the layer and
        its stage first: once nothing holds the layer, USD closes the file, and only then is it
        renamed (Windows cannot rename a file that is still mapped)."""
        self.flush()
        self.layer = None
        commit(self.tmp, output)
        self._cleanup.detach()

    def discard(self) -> None:
        self._cleanup()


#: the USD file formats the tool writes (a .usdz package is made from a written .usdc by usdzip)
USD_EXTENSIONS = (".usd", ".usda", ".usdc")


def check_output_path(output, inputs=(), force: bool = False, usd: bool = True) -> str:
    """Refuse to overwrite an input, an existing output without force, or (usd) a file name USD
    cannot write by its extension; returns the absolute path."""
    out = os.path.abspath(os.fspath(output))
    if usd:
        ext = os.path.splitext(out)[1].lower()
        if ext == ".usdz":
            raise OutputError("a .usdz package is not written directly: write a .usdc and package it with "
                              "usdzip", out)
        if ext not in USD_EXTENSIONS:
            raise OutputError(f"not a USD file name: the output must end in {', '.join(USD_EXTENSIONS)}", out)
    for src in inputs:
        if src is None:
            continue
        src = os.fspath(src)
        if os.path.exists(src) and os.path.exists(out) and os.path.samefile(src, out):
            raise OutputError("refusing to write over an input file", out)
        if os.path.abspath(src) == out:
            raise OutputError("refusing to write over an input file", out)
    if os.path.isdir(out):
        raise OutputError("is a folder", out)
    if os.path.exists(out) and not force:
        raise OutputError("exists already (use --force to replace it)", out)
    parent = os.path.dirname(out)
    if not os.path.isdir(parent):
        raise OutputError("folder does not exist", parent)
    return out


def provenance(inputs: dict, options: dict) -> dict:
    """customLayerData stamp: tool, version, inputs and options (no time stamp: determinism)."""
    def clean(d):
        return {str(k): ("" if v is None else (str(v) if not isinstance(v, (int, float, bool, str)) else v))
                for k, v in d.items()}
    return {"tool": TOOL_NAME, "version": __version__, "inputs": clean(inputs), "options": clean(options)}


def author_points(mesh: UsdGeom.Mesh, time_codes, world_points: np.ndarray, local_to_world: np.ndarray,
                  flush=None) -> None:
    """Author a mesh's points and extent samples from (frames, V, 3) world points (float32 or
    float64), undoing the (frames, 4, 4) row-vector local-to-world matrices a frame at a time (no
    copy of the clip). flush: called after every STREAM_BYTES of samples (a streamed layer's save)."""
    points_attr, extent_attr = mesh.GetPointsAttr(), mesh.GetExtentAttr()
    inv = None if np.allclose(local_to_world, np.eye(4)) else np.linalg.inv(local_to_world)
    block = max(1, STREAM_BYTES // max(12 * np.shape(world_points)[1], 1))
    for i, t in enumerate(time_codes):
        if flush is not None and i and i % block == 0:
            flush()
        local = np.asarray(world_points[i], dtype=np.float64)
        if inv is not None:
            local = local @ inv[i, :3, :3] + inv[i, 3, :3]
        time = Usd.TimeCode(float(t))
        points_attr.Set(vec3f_array(local), time)
        extent_attr.Set(vec3f_array(np.stack([local.min(axis=0), local.max(axis=0)])), time)


def stored_precision(points: np.ndarray, meters_per_unit: float = 1.0, out: np.ndarray | None = None,
                     block: int = 1 << 22) -> np.ndarray:
    """Points as a stage stores them: each value of points / meters_per_unit rounded to float32,
    back in the units given, as float64. A block of frames at a time, into `out` (may be
    `points` itself) or a new array."""
    p = np.asarray(points)
    out = np.empty(p.shape) if out is None else out
    step = max(1, block // max(int(np.prod(p.shape[1:])), 1))
    for lo in range(0, p.shape[0], step):
        blk = (p[lo:lo + step] / meters_per_unit).astype(np.float32)
        np.multiply(blk, meters_per_unit, out=out[lo:lo + step], dtype=np.float64)
    return out


def vec3f_array(values: np.ndarray) -> Vt.Vec3fArray:
    return Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(values, dtype=np.float32))


def set_time_samples(attr: Usd.Attribute, time_codes, values, vt_type=Vt.Vec3fArray, dtype=np.float32):
    """Author one sample per time code; values (frames, ...) array."""
    values = np.asarray(values)
    for t, v in zip(time_codes, values):
        attr.Set(vt_type.FromNumpy(np.ascontiguousarray(v, dtype=dtype)), Usd.TimeCode(float(t)))


def set_vec3d_samples(attr: Usd.Attribute, time_codes, values) -> None:
    """(frames, 3) values as time-sampled point3d/vector3d."""
    from pxr import Gf

    for t, v in zip(time_codes, np.asarray(values, dtype=np.float64)):
        attr.Set(Gf.Vec3d(*v.tolist()), Usd.TimeCode(float(t)))


def write_skeleton(stage: Usd.Stage, mesh_path: str, joint_tokens, rest_positions: np.ndarray,
                   parents: np.ndarray, world_rotations: np.ndarray, world_positions: np.ndarray,
                   time_codes, name: str = "RetargetSkeleton") -> Usd.Prim:
    """A guide UsdSkel.Skeleton beside a mesh (not bound to it), animated by a UsdSkel.Animation.

    joint_tokens: (S,) joint paths ("root/child/..."), parents before children; rest_positions
    (S, 3): each joint frame's origin at rest (world, stage units; rest rotations are the identity);
    parents (S,) joint index of each parent (-1 at the root); world_rotations (F, S, 3, 3)
    (column-vector convention) and world_positions (F, S, 3) stage units: each joint frame's
    world transform per time code. A SkelRoot (purpose guide) holds both, as a sibling of the
    mesh; its transform undoes the mesh parent's local-to-world, so the joints sit in world space.
    Returns the Skeleton prim.
    """
    from pxr import Gf, UsdSkel

    parent_path = Sdf.Path(mesh_path).GetParentPath()
    root_path = parent_path.AppendChild(name)
    root = UsdSkel.Root.Define(stage, root_path)
    UsdGeom.Imageable(root.GetPrim()).CreatePurposeAttr(UsdGeom.Tokens.guide)
    cache = UsdGeom.XformCache()
    parent = stage.GetPrimAtPath(parent_path)
    op = UsdGeom.Xformable(root.GetPrim()).AddTransformOp()
    varying = bool(parent) and any(UsdGeom.Xformable(p).TransformMightBeTimeVarying()
                                   for p in _ancestors(parent) if UsdGeom.Xformable(p))
    for t in (time_codes if varying else time_codes[:1]):
        cache.SetTime(Usd.TimeCode(float(t)))
        world = cache.GetLocalToWorldTransform(parent) if parent and not parent.IsPseudoRoot() else Gf.Matrix4d(1.0)
        op.Set(world.GetInverse(), Usd.TimeCode(float(t)) if varying else Usd.TimeCode.Default())
    skel = UsdSkel.Skeleton.Define(stage, root_path.AppendChild("Skeleton"))
    anim = UsdSkel.Animation.Define(stage, root_path.AppendChild("Animation"))
    tokens = Vt.TokenArray([str(j) for j in joint_tokens])
    skel.CreateJointsAttr(tokens)
    anim.CreateJointsAttr(tokens)
    rest = np.asarray(rest_positions, dtype=np.float64)
    parents = np.asarray(parents, dtype=np.int64)
    local_rest = rest - np.where(parents[:, None] >= 0, rest[np.maximum(parents, 0)], 0.0)

    def matrices(translations):
        return Vt.Matrix4dArray([Gf.Matrix4d(Gf.Matrix3d(1.0), Gf.Vec3d(*map(float, v))) for v in translations])

    skel.CreateBindTransformsAttr(matrices(rest))
    skel.CreateRestTransformsAttr(matrices(local_rest))
    UsdSkel.BindingAPI.Apply(skel.GetPrim()).CreateAnimationSourceRel().SetTargets([anim.GetPath()])
    rot = np.asarray(world_rotations, dtype=np.float64)
    pos = np.asarray(world_positions, dtype=np.float64)
    has = parents >= 0
    local_rot = rot.copy()
    local_rot[:, has] = np.swapaxes(rot[:, parents[has]], -1, -2) @ rot[:, has]       # R_pᵀ R_s
    local_pos = np.broadcast_to(local_rest, pos.shape).copy()
    local_pos[:, ~has] = pos[:, ~has]
    from scipy.spatial.transform import Rotation

    quats = Rotation.from_matrix(local_rot.reshape(-1, 3, 3)).as_quat().reshape(rot.shape[0], -1, 4)  # x y z w
    t_attr, r_attr, s_attr = anim.CreateTranslationsAttr(), anim.CreateRotationsAttr(), anim.CreateScalesAttr()
    s_attr.Set(Vt.Vec3hArray([Gf.Vec3h(1.0, 1.0, 1.0)] * len(tokens)))
    for i, t in enumerate(time_codes):
        time = Usd.TimeCode(float(t))
        t_attr.Set(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(local_pos[i], dtype=np.float32)), time)
        r_attr.Set(Vt.QuatfArray([Gf.Quatf(float(q[3]), float(q[0]), float(q[1]), float(q[2])) for q in quats[i]]), time)
    return skel.GetPrim()


def _ancestors(prim: Usd.Prim):
    while prim and not prim.IsPseudoRoot():
        yield prim
        prim = prim.GetParent()


def copy_stage_metadata(dst: Usd.Stage, *, time_codes, time_codes_per_second: float,
                        frames_per_second: float | None, up_axis: str, meters_per_unit: float,
                        kilograms_per_unit: float) -> None:
    layer = dst.GetRootLayer()
    layer.timeCodesPerSecond = float(time_codes_per_second)
    layer.framesPerSecond = float(frames_per_second or time_codes_per_second)
    if len(time_codes):
        layer.startTimeCode = float(np.min(time_codes))
        layer.endTimeCode = float(np.max(time_codes))
    UsdGeom.SetStageUpAxis(dst, getattr(UsdGeom.Tokens, up_axis.lower()) if up_axis in ("Y", "Z")
                           else up_axis)
    UsdGeom.SetStageMetersPerUnit(dst, float(meters_per_unit))
    UsdPhysics.SetStageKilogramsPerUnit(dst, float(kilograms_per_unit))


class OverrideLayer:
    """A new layer that composes over a target stage, authored through a composed stage.

    While authoring, the new layer has the target's root layer as its only sublayer, so the
    Usd/UsdGeom APIs see the target and author `over` specs into the new layer. On save the
    sublayer is kept (default: opening the output shows the result) or dropped (delta_only).
    offset: an Sdf.LayerOffset on the sublayer (a retimed output plays the target's own samples
    on its timeline: motion.retime), else none.
    """

    def __init__(self, target_path: str, output_path: str, delta_only: bool = False, offset=None):
        self.target_path = os.path.abspath(os.fspath(target_path))
        self.output_path = os.path.abspath(os.fspath(output_path))
        self.delta_only = delta_only
        ext = os.path.splitext(self.output_path)[1] or ".usda"
        self._streamed = _Streamed(self.output_path) if streams(self.output_path) else None
        self.layer = (self._streamed.layer if self._streamed is not None
                      else Sdf.Layer.CreateAnonymous("retarget" + ext))
        # author against the absolute path (an anonymous layer resolves nothing relative);
        # asset paths are made relative to the output folder at save time
        self.layer.subLayerPaths.append(self.target_path)
        if offset is not None:
            self.layer.subLayerOffsets[0] = offset
        self.stage = Usd.Stage.Open(self.layer)
        self.stage.SetEditTarget(Usd.EditTarget(self.layer))
        src_layer = Sdf.Layer.FindOrOpen(self.target_path)
        if src_layer.HasDefaultPrim():
            self.layer.defaultPrim = src_layer.defaultPrim

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.discard()

    def discard(self) -> None:
        """Leave nothing behind: remove a streamed layer's temporary file (a no-op once saved)."""
        if self._streamed is not None:
            self._streamed.discard()

    def flush(self) -> None:
        """Hand the samples authored so far to the file (streamed layers; otherwise nothing)."""
        if self._streamed is not None:
            self._streamed.flush()

    def set_metadata(self, animation, frames_per_second: float | None = None) -> None:
        """Time codes, fps and units from a MeshAnimation (the target's)."""
        copy_stage_metadata(self.stage, time_codes=animation.time_codes,
                            time_codes_per_second=animation.time_codes_per_second,
                            frames_per_second=frames_per_second,
                            up_axis=animation.up_axis, meters_per_unit=animation.meters_per_unit,
                            kilograms_per_unit=animation.kilograms_per_unit)

    def stamp(self, inputs: dict, options: dict, extra: dict | None = None) -> None:
        data = provenance(inputs, options)
        if extra:
            data.update(extra)
        self.layer.customLayerData = _usd_dict(data)

    def mesh(self, prim_path: str) -> UsdGeom.Mesh:
        return UsdGeom.Mesh(self.stage.GetPrimAtPath(prim_path))

    def set_points(self, animation, world_points: np.ndarray) -> None:
        """Override a mesh's points (frames, V, 3 world space, float32 or float64) and extent at
        the animation's time codes, a frame at a time (no copy of the clip).

        A skinned mesh also has its skeleton binding switched off (skinning.unbind), so that the
        written points are what every client shows, not those points skinned a second time."""
        release_skinning(self.stage, animation.prim_path, animation.time_codes, world_points)
        author_points(self.mesh(animation.prim_path), animation.time_codes, world_points,
                      animation.local_to_world, flush=self.flush)

    def save(self, force: bool = False, inputs=()) -> str:
        """Write the layer to the output, atomically. Every absolute asset path (sublayer,
        references) becomes relative to the output folder; delta_only drops the sublayer. A
        streamed layer is saved in place and renamed, and the object lets go of its layer and
        stage (they are None after); otherwise a copy is exported, so that the authoring stage
        keeps composing over absolute paths."""
        from pxr import UsdUtils

        out = check_output_path(self.output_path, inputs=list(inputs) + [self.target_path], force=force)
        folder = os.path.dirname(out)

        def relative(layer):
            if self.delta_only:
                layer.subLayerPaths.clear()
            offsets = list(layer.subLayerOffsets)           # ModifyAssetPaths resets them
            UsdUtils.ModifyAssetPaths(
                layer, lambda p: os.path.relpath(p, folder).replace(os.sep, "/") if os.path.isabs(p) else p)
            for i, offset in enumerate(offsets):
                layer.subLayerOffsets[i] = offset

        if self._streamed is not None:
            # the temporary file is in the output folder: relative paths resolve from it as from out
            relative(self.layer)
            self.stage = self.layer = None             # released: the saved file is the result
            self._streamed.finish(out)
            return out
        copy = Sdf.Layer.CreateAnonymous("retarget" + (os.path.splitext(out)[1] or ".usda"))
        copy.TransferContent(self.layer)
        relative(copy)
        with atomic_path(out) as tmp:
            if not copy.Export(tmp):
                raise OutputError("USD could not export the layer", out)
        return out


def release_skinning(stage: Usd.Stage, prim_path: str, time_codes, world_points: np.ndarray) -> bool:
    """Before points are written over a skinned mesh: block its binding (skinning.unbind) and widen
    the SkelRoot's authored extent to hold the new points, so that bounds culling keeps them.
    Returns whether the mesh was skinned."""
    from .skel import unbind

    if not unbind(stage, prim_path):
        return False
    widen_root_extent(stage, prim_path, time_codes, world_points)
    return True


def widen_root_extent(stage: Usd.Stage, prim_path: str, time_codes, world_points: np.ndarray) -> None:
    """Widen the authored extent of the SkelRoot above a mesh, per frame, to hold world points
    (F, V, 3), so that bounds culling keeps them (nothing when it has none authored)."""
    from pxr import UsdSkel

    root = UsdSkel.Root.Find(stage.GetPrimAtPath(prim_path))
    attr = root.GetExtentAttr() if root else None
    if attr and attr.HasAuthoredValue():
        cache = UsdGeom.XformCache()
        lo, hi = [], []
        for t, pts in zip(time_codes, world_points):
            pts = np.asarray(pts, dtype=np.float64)
            time = Usd.TimeCode(float(t))
            cache.SetTime(time)
            inv = np.linalg.inv(np.array(cache.GetLocalToWorldTransform(root.GetPrim())))
            local = pts @ inv[:3, :3] + inv[3, :3]
            old = np.asarray(attr.Get(time), dtype=np.float64).reshape(-1, 3)
            lo.append(np.minimum(local.min(axis=0), old.min(axis=0)) if old.size else local.min(axis=0))
            hi.append(np.maximum(local.max(axis=0), old.max(axis=0)) if old.size else local.max(axis=0))
        set_time_samples(attr, time_codes, np.stack([lo, hi], axis=1))


def _usd_dict(data):
    """Plain Python values for customLayerData (nested dicts allowed, None -> '')."""
    if isinstance(data, dict):
        return {str(k): _usd_dict(v) for k, v in data.items()}
    if isinstance(data, (list, tuple)):
        if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in data):
            return Vt.DoubleArray([float(v) for v in data])
        return Vt.StringArray([str(v) for v in data])
    if isinstance(data, np.generic):
        return data.item()
    if data is None:
        return ""
    return data


def write_animation_stage(output: str, rest_stage_path: str, rest_prim: str, points: np.ndarray,
                          time_codes: np.ndarray, time_codes_per_second: float,
                          frames_per_second: float | None, rest, inputs: dict, options: dict,
                          force: bool = False, extra_layer_data: dict | None = None) -> str:
    """A complete stage: the flattened rest stage with time-sampled points (frames, V, 3 world).

    Units are the rest stage's; time codes and fps those given (the source's).
    """
    out = check_output_path(output, inputs=[rest_stage_path] + list(inputs.values()), force=force)
    rest_stage = Usd.Stage.Open(rest_stage_path)
    flat = rest_stage.Flatten()
    streamed = _Streamed(out) if streams(out) else None
    try:
        layer = streamed.layer if streamed is not None else Sdf.Layer.CreateAnonymous(
            "animation" + (os.path.splitext(out)[1] or ".usda"))
        layer.TransferContent(flat)
        stage = Usd.Stage.Open(layer)
        release_skinning(stage, rest_prim, time_codes, points)
        mesh = UsdGeom.Mesh(stage.GetPrimAtPath(rest_prim))
        m = np.array(UsdGeom.XformCache().GetLocalToWorldTransform(mesh.GetPrim()))
        author_points(mesh, time_codes, points, np.broadcast_to(m, (len(time_codes), 4, 4)),
                      flush=streamed.flush if streamed is not None else None)
        copy_stage_metadata(stage, time_codes=time_codes, time_codes_per_second=time_codes_per_second,
                            frames_per_second=frames_per_second, up_axis=rest.up_axis,
                            meters_per_unit=rest.meters_per_unit, kilograms_per_unit=rest.kilograms_per_unit)
        data = provenance(inputs, options)
        if extra_layer_data:
            data.update(extra_layer_data)
        layer.customLayerData = _usd_dict(data)
        if streamed is not None:
            stage = mesh = layer = None                # released before the rename (finish)
            streamed.finish(out)
            return out
        with atomic_path(out) as tmp:
            if not layer.Export(tmp):
                raise OutputError("USD could not export the stage", out)
        return out
    finally:
        if streamed is not None:
            streamed.discard()


def validate(stage_or_path) -> list[str]:
    """Run every registered UsdValidation validator on a stage; returns error strings (empty: valid).

    Warnings are not returned; only findings of type Error.
    """
    stage = stage_or_path if isinstance(stage_or_path, Usd.Stage) else Usd.Stage.Open(os.fspath(stage_or_path))
    registry = UsdValidation.ValidationRegistry()
    validators = registry.GetOrLoadAllValidators()
    context = UsdValidation.ValidationContext(validators)
    errors = context.Validate(stage)
    out = []
    for err in errors:
        if err.HasNoError():
            continue
        if err.GetType() == UsdValidation.ValidationErrorType.Error:
            out.append(err.GetErrorAsString())
    return out


# --------------------------------------------------------------------------- segments and physics

def segment_colors(count: int) -> np.ndarray:
    """Distinct, deterministic display colours: (count, 3) float32 in [0, 1]."""
    import colorsys

    hues = (np.arange(count) * 0.61803398875) % 1.0
    return np.array([colorsys.hsv_to_rgb(h, 0.65 if i % 2 else 0.85, 0.95 if i % 3 else 0.8)
                     for i, h in enumerate(hues)], dtype=np.float32).reshape(-1, 3)


def write_segments(stage: Usd.Stage, mesh_path: str, face_labels: np.ndarray, names, *,
                   family: str = "retargetSegments", adjacency=None, residuals=None,
                   color: bool = True) -> list[str]:
    """Author a face GeomSubset partition `family` under a mesh; returns the subset paths.

    face_labels: (faces,) int64 in 0..K-1 over the authored faces; names: K prim names.
    Subsets of an existing family with other names are deactivated, so the family stays a
    partition. Also authors a per-face primvars:displayColor, indexed (a colour per segment: a
    colour a face took 12 bytes, 3.2 MB at 270k faces), and, when given, the adjacency
    relationships and rigid-fit residuals (RetargetSegmentAPI).
    """
    from . import schema

    mesh = UsdGeom.Mesh(stage.GetPrimAtPath(mesh_path))
    face_labels = np.asarray(face_labels, dtype=np.int64)
    names = [str(n) for n in names]
    for old in UsdGeom.Subset.GetGeomSubsets(mesh, UsdGeom.Tokens.face, family):
        if old.GetPrim().GetName() not in names:
            old.GetPrim().SetActive(False)
    paths = []
    order = np.argsort(face_labels, kind="stable")
    bounds = np.searchsorted(face_labels[order], np.arange(len(names) + 1))
    for k, name in enumerate(names):
        sub = UsdGeom.Subset.Define(stage, mesh.GetPath().AppendChild(name))
        sub.CreateElementTypeAttr(UsdGeom.Tokens.face)
        sub.CreateFamilyNameAttr(family)
        sub.CreateIndicesAttr(Vt.IntArray.FromNumpy(np.sort(order[bounds[k]:bounds[k + 1]]).astype(np.int32)))
        schema.apply_segment_api(sub.GetPrim())
        if residuals is not None:
            schema.attribute(sub.GetPrim(), schema.RIGID_RESIDUAL).Set(float(residuals[k]))
        paths.append(str(sub.GetPath()))
    UsdGeom.Subset.SetFamilyType(mesh, family, UsdGeom.Tokens.partition)
    if adjacency is not None:
        neighbours = [[] for _ in names]
        for a, b in np.asarray(adjacency, dtype=np.int64).reshape(-1, 2):
            neighbours[a].append(paths[b])
            neighbours[b].append(paths[a])
        for k, path in enumerate(paths):
            rel = stage.GetPrimAtPath(path).CreateRelationship(schema.ADJACENT_SEGMENTS, custom=False)
            rel.SetTargets([Sdf.Path(p) for p in sorted(neighbours[k])])
    if color:           # indexed: a colour per segment and each face's segment, which clients flatten
        pv = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("displayColor", Sdf.ValueTypeNames.Color3fArray,
                                                     UsdGeom.Tokens.uniform)
        pv.Set(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(segment_colors(len(names)), dtype=np.float32)))
        pv.SetIndices(Vt.IntArray.FromNumpy(np.ascontiguousarray(face_labels, dtype=np.int32)))
    prim = mesh.GetPrim()
    schema.apply_body_api(prim)
    schema.attribute(prim, schema.SEGMENT_FAMILY_ATTR).Set(family)
    return paths


def set_relationship(stage: Usd.Stage, prim_path: str, name: str, targets) -> None:
    rel = stage.GetPrimAtPath(prim_path).CreateRelationship(name, custom=False)
    rel.SetTargets([Sdf.Path(str(t)) for t in targets])


def _quat(matrix: np.ndarray):
    from pxr import Gf

    m = Gf.Matrix3d(*np.asarray(matrix, dtype=np.float64).T.reshape(-1).tolist())  # row-vector USD
    q = m.ExtractRotation().GetQuat() if hasattr(m, "ExtractRotation") else Gf.Rotation(m).GetQuat()
    return Gf.Quatd(q.GetReal(), Gf.Vec3d(q.GetImaginary()))


def write_body_physics(stage: Usd.Stage, mesh_path: str, time_codes, *, total_mass: float,
                       density: float, volume: float | None = None, voxel_volume: float | None = None,
                       voxel_size: float | None = None, com=None, velocity=None, momentum=None,
                       prefix: str = "", meters_per_unit: float = 1.0, kilograms_per_unit: float = 1.0) -> None:
    """RetargetBodyAPI + MassAPI values on the mesh. com: (F,3) stage units; velocity,
    momentum: (F,3) SI. prefix "initial" writes retarget:initialCom/initialLinearMomentum.
    retarget:* masses are kg; physics:mass / physics:density are in the stage's units
    (kilogramsPerUnit, metersPerUnit), as UsdPhysics defines them."""
    from . import schema

    prim = stage.GetPrimAtPath(mesh_path)
    schema.apply_body_api(prim)
    if not prefix:
        schema.attribute(prim, schema.TOTAL_MASS).Set(float(total_mass))
        schema.attribute(prim, schema.DENSITY).Set(float(density))
        mass_api = UsdPhysics.MassAPI(prim)
        mass_api.CreateMassAttr(float(total_mass) / kilograms_per_unit)
        mass_api.CreateDensityAttr(float(density) * meters_per_unit ** 3 / kilograms_per_unit)
        for name, value in ((schema.VOLUME, volume), (schema.VOXEL_VOLUME, voxel_volume),
                            (schema.VOXEL_SIZE, voxel_size)):
            if value is not None:
                schema.attribute(prim, name).Set(float(value))
    names = ((schema.INITIAL_COM, None, schema.INITIAL_LINEAR_MOMENTUM) if prefix == "initial"
             else (schema.COM, schema.COM_VELOCITY, schema.LINEAR_MOMENTUM))
    for name, values in zip(names, (com, velocity, momentum)):
        if name is not None and values is not None:
            set_vec3d_samples(schema.attribute(prim, name), time_codes, values)


def write_segment_physics(stage: Usd.Stage, subset_paths, time_codes, *, masses=None, volumes=None,
                          voxel_counts=None, density=None, principal_moments=None,
                          principal_axes=None, com=None, velocity=None, acceleration=None,
                          momentum=None, weights=None, prefix: str = "", meters_per_unit: float = 1.0,
                          kilograms_per_unit: float = 1.0) -> None:
    """RetargetSegmentAPI + MassAPI values on each subset. Per-frame arrays are (F, S, 3).
    retarget:* values are SI; physics:mass / physics:density are in the stage's units."""
    from pxr import Gf

    from . import schema

    for k, path in enumerate(subset_paths):
        prim = stage.GetPrimAtPath(path)
        schema.apply_segment_api(prim)
        if masses is not None:
            schema.attribute(prim, schema.MASS).Set(float(masses[k]))
            UsdPhysics.MassAPI(prim).CreateMassAttr(float(masses[k]) / kilograms_per_unit)
        if density is not None:
            UsdPhysics.MassAPI(prim).CreateDensityAttr(float(density) * meters_per_unit ** 3 / kilograms_per_unit)
        if volumes is not None:
            schema.attribute(prim, schema.VOLUME).Set(float(volumes[k]))
        if voxel_counts is not None:
            schema.attribute(prim, schema.VOXEL_COUNT).Set(int(voxel_counts[k]))
        if principal_moments is not None:
            schema.attribute(prim, schema.PRINCIPAL_MOMENTS).Set(Gf.Vec3d(*map(float, principal_moments[k])))
        if principal_axes is not None:
            schema.attribute(prim, schema.PRINCIPAL_AXES).Set(_quat(principal_axes[k]))
        if weights is not None:
            schema.attribute(prim, schema.WEIGHT).Set(float(weights[k]))
        names = ((schema.INITIAL_COM, None, None, schema.INITIAL_LINEAR_MOMENTUM) if prefix == "initial"
                 else (schema.COM, schema.COM_VELOCITY, schema.COM_ACCELERATION, schema.LINEAR_MOMENTUM))
        for name, values in zip(names, (com, velocity, acceleration, momentum)):
            if name is not None and values is not None:
                set_vec3d_samples(schema.attribute(prim, name), time_codes, np.asarray(values)[:, k])


def write_com_curves(stage: Usd.Stage, mesh_path: str, time_codes, segment_com, body_com, *,
                     periodic: bool, names=None, size: float | None = None,
                     scope_name: str | None = None) -> str:
    """COM trajectories for usdview: a Scope beside the mesh with one cubic B-spline
    BasisCurves per segment plus the body's, and a Sphere that follows the body COM. The scope
    has purpose `guide` (usdview shows it with Display > Guides; renderers leave it out).

    segment_com: (F, S, 3), body_com: (F, 3), world space stage units. The prims reset the
    transform stack, so their points are world space whatever the parents do.
    Returns the scope path.
    """
    from pxr import Gf

    mesh_prim = stage.GetPrimAtPath(mesh_path)
    segment_com = np.asarray(segment_com, dtype=np.float64)
    body_com = np.asarray(body_com, dtype=np.float64)
    n_frames, n_seg = segment_com.shape[:2]
    if size is None:
        flat = segment_com.reshape(-1, 3)
        size = float(np.linalg.norm(flat.max(0) - flat.min(0))) or 1.0
    scope_path = mesh_prim.GetPath().GetParentPath().AppendChild(scope_name or mesh_prim.GetName() + "_comCurves")
    scope = UsdGeom.Scope.Define(stage, scope_path)
    scope.CreatePurposeAttr(UsdGeom.Tokens.guide)      # a visual aid: renderers and importers skip it
    colors = segment_colors(n_seg)
    names = list(names) if names is not None else [f"segment_{k:02d}" for k in range(n_seg)]
    wrap = UsdGeom.Tokens.periodic if periodic else UsdGeom.Tokens.pinned

    def curve(name, pts, color, width):
        c = UsdGeom.BasisCurves.Define(stage, scope_path.AppendChild(name))
        c.CreateTypeAttr(UsdGeom.Tokens.cubic)
        c.CreateBasisAttr(UsdGeom.Tokens.bspline)
        c.CreateWrapAttr(wrap)
        c.CreateCurveVertexCountsAttr(Vt.IntArray([len(pts)]))
        c.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(pts.astype(np.float32)))
        c.CreateWidthsAttr(Vt.FloatArray([float(width)]))
        c.SetWidthsInterpolation(UsdGeom.Tokens.constant)
        c.CreateDisplayColorAttr(Vt.Vec3fArray.FromNumpy(np.asarray([color], dtype=np.float32)))
        c.GetPrim().SetMetadata("kind", "")  # not a model
        UsdGeom.Xformable(c).SetResetXformStack(True)
        lo, hi = pts.min(0) - width, pts.max(0) + width
        c.CreateExtentAttr(Vt.Vec3fArray.FromNumpy(np.stack([lo, hi]).astype(np.float32)))

    for k in range(n_seg):
        curve(names[k], segment_com[:, k], colors[k], 0.004 * size)
    curve("body", body_com, (1.0, 0.1, 0.1), 0.008 * size)
    sphere = UsdGeom.Sphere.Define(stage, scope_path.AppendChild("bodyCom"))
    radius = 0.02 * size
    sphere.CreateRadiusAttr(radius)
    sphere.CreateExtentAttr(Vt.Vec3fArray([Gf.Vec3f(-radius), Gf.Vec3f(radius)]))
    sphere.CreateDisplayColorAttr(Vt.Vec3fArray([Gf.Vec3f(1.0, 0.1, 0.1)]))
    op = _own_translate(sphere)
    for t, p in zip(time_codes, body_com):
        op.Set(Gf.Vec3d(*p.tolist()), Usd.TimeCode(float(t)))
    return str(scope_path)


def _own_translate(xformable) -> UsdGeom.XformOp:
    """The guide's one transform, a translate that resets the parents' stack: made anew in this
    layer even when the stage already has one (a command run on its own output replaces its guide
    rather than adding to it)."""
    xformable.ClearXformOpOrder()
    existing = xformable.GetPrim().GetAttribute("xformOp:translate")
    op = UsdGeom.XformOp(existing) if existing and existing.IsValid() else xformable.AddTranslateOp()
    xformable.SetXformOpOrder([op], True)
    return op


def write_ground(stage: Usd.Stage, mesh_path: str, time_codes, ground, subset_paths, points: np.ndarray,
                 *, offsets=None, meters_per_unit: float = 1.0, scope_name: str | None = None) -> str:
    """The ground analysis in a layer: time-sampled `retarget:contact` on each segment subset,
    `retarget:flight`, `retarget:groundHeight` and `retarget:beltVelocity` on the mesh, and for
    usdview a guide Scope `<Mesh>_ground` beside the mesh holding the ground `Plane`, the contact
    points (`Points`, time-sampled, as many as there are in each frame) and the support polygon
    (linear periodic `BasisCurves`, time-sampled). World space: the guides reset the transform
    stack. points: (F, V, 3) world, stage units (the written motion, so that the contact points
    sit on it); ground: ground.Ground, found on the motion before `offsets` (F, 3) were added
    (ground.plant). Returns the scope path."""
    from pxr import Gf

    from . import schema

    mesh_prim = stage.GetPrimAtPath(mesh_path)
    schema.apply_body_api(mesh_prim)
    times = [Usd.TimeCode(float(t)) for t in time_codes]
    for k, path in enumerate(subset_paths):
        attr = schema.attribute(stage.GetPrimAtPath(path), schema.CONTACT)
        for t, value in zip(times, ground.contact[:, k]):
            attr.Set(bool(value), t)
    flight = schema.attribute(mesh_prim, schema.FLIGHT)
    for t, value in zip(times, ground.flight):
        flight.Set(bool(value), t)
    schema.attribute(mesh_prim, schema.GROUND_HEIGHT).Set(float(ground.height))
    schema.attribute(mesh_prim, schema.BELT_VELOCITY).Set(Gf.Vec3d(*(ground.belt * meters_per_unit).tolist()))

    scope_path = mesh_prim.GetPath().GetParentPath().AppendChild(scope_name or mesh_prim.GetName() + "_ground")
    scope = UsdGeom.Scope.Define(stage, scope_path)
    scope.CreatePurposeAttr(UsdGeom.Tokens.guide)
    p = np.asarray(points)
    flat_lo, flat_hi = p.min(axis=(0, 1)), p.max(axis=(0, 1))
    size = float(np.linalg.norm(flat_hi - flat_lo)) or 1.0
    up, along = ground.up, list(ground.along)

    plane = UsdGeom.Plane.Define(stage, scope_path.AppendChild("groundPlane"))
    plane.CreateAxisAttr("XYZ"[up])
    plane.CreateWidthAttr(float(flat_hi[along[0]] - flat_lo[along[0]]) + 0.2 * size)
    plane.CreateLengthAttr(float(flat_hi[along[1]] - flat_lo[along[1]]) + 0.2 * size)
    plane.CreateDisplayColorAttr(Vt.Vec3fArray([Gf.Vec3f(0.35, 0.45, 0.35)]))
    centre = 0.5 * (flat_lo + flat_hi)
    centre[up] = ground.height
    _own_translate(plane).Set(Gf.Vec3d(*centre.tolist()))

    width = 0.006 * size
    dots = UsdGeom.Points.Define(stage, scope_path.AppendChild("contactPoints"))
    dots.SetResetXformStack(True)
    dots.CreateWidthsAttr(Vt.FloatArray([width]))
    dots.SetWidthsInterpolation(UsdGeom.Tokens.constant)
    dots.CreateDisplayColorAttr(Vt.Vec3fArray([Gf.Vec3f(1.0, 0.85, 0.1)]))
    polygon = UsdGeom.BasisCurves.Define(stage, scope_path.AppendChild("supportPolygon"))
    polygon.SetResetXformStack(True)
    polygon.CreateTypeAttr(UsdGeom.Tokens.linear)
    polygon.CreateWrapAttr(UsdGeom.Tokens.periodic)
    polygon.CreateWidthsAttr(Vt.FloatArray([0.5 * width]))
    polygon.SetWidthsInterpolation(UsdGeom.Tokens.constant)
    polygon.CreateDisplayColorAttr(Vt.Vec3fArray([Gf.Vec3f(0.1, 0.6, 1.0)]))
    rows = ground.points.tocsr()
    for i, t in enumerate(times):
        idx = rows.indices[rows.indptr[i]:rows.indptr[i + 1]]
        pts = p[i, idx]
        dots.GetPointsAttr().Set(vec3f_array(pts), t)
        lo, hi = (pts.min(axis=0), pts.max(axis=0)) if len(pts) else (np.zeros(3), np.zeros(3))
        dots.GetExtentAttr().Set(vec3f_array(np.stack([lo - width, hi + width])), t)
        corners = ground.support[i] if len(ground.support[i]) >= 2 else np.zeros((0, 3))
        if offsets is not None and len(corners):
            corners = corners + np.asarray(offsets)[i]
            corners[:, up] = ground.height
        polygon.GetCurveVertexCountsAttr().Set(Vt.IntArray([len(corners)] if len(corners) else []), t)
        polygon.GetPointsAttr().Set(vec3f_array(corners.reshape(-1, 3)), t)
        lo, hi = (corners.min(axis=0), corners.max(axis=0)) if len(corners) else (np.zeros(3), np.zeros(3))
        polygon.GetExtentAttr().Set(vec3f_array(np.stack([lo - width, hi + width])), t)
    return str(scope_path)

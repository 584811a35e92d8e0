"""Writing: new USD layers over a target (overrides) and complete stages, saved atomically."""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import os
import tempfile

import numpy as np
from pxr import Sdf, Usd, UsdGeom, UsdPhysics, UsdValidation, Vt

from . import TOOL_NAME, __version__
from .errors import OutputError

USD_EXTENSIONS = (".usda", ".usdc", ".usd")


def check_output_path(output, inputs=(), force: bool = False) -> str:
    """Refuse to overwrite an input, or an existing output without force; returns the absolute path."""
    out = os.path.abspath(os.fspath(output))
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


@contextlib.contextmanager
def atomic_path(final: str, suffix: str | None = None):
    """Yield a temporary path beside `final`; rename it over `final` only if the block succeeds."""
    suffix = suffix if suffix is not None else os.path.splitext(final)[1]
    fd, tmp = tempfile.mkstemp(prefix="." + os.path.basename(final) + ".", suffix=".tmp" + suffix,
                               dir=os.path.dirname(final) or ".")
    os.close(fd)
    try:
        yield tmp
        os.replace(tmp, final)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def write_text_atomic(path: str, text: str) -> None:
    with atomic_path(os.path.abspath(path)) as tmp:
        with open(tmp, "w") as fh:
            fh.write(text)


def write_json_atomic(path: str, data) -> None:
    write_text_atomic(path, json.dumps(data, indent=2, sort_keys=False, default=_json_default) + "\n")


def _json_default(obj):
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def provenance(inputs: dict, options: dict) -> dict:
    """customLayerData stamp: tool, version, inputs and options (no time stamp: determinism)."""
    def clean(d):
        return {str(k): ("" if v is None else (str(v) if not isinstance(v, (int, float, bool, str)) else v))
                for k, v in d.items()}
    return {"tool": TOOL_NAME, "version": __version__, "inputs": clean(inputs), "options": clean(options)}


def world_to_local(points: np.ndarray, local_to_world: np.ndarray) -> np.ndarray:
    """Undo (frames, 4, 4) row-vector local-to-world matrices on (frames, V, 3) world points."""
    if np.allclose(local_to_world, np.eye(4)):
        return points
    inv = np.linalg.inv(local_to_world)
    return points @ inv[:, :3, :3] + inv[:, None, 3, :3]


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
    """

    def __init__(self, target_path: str, output_path: str, delta_only: bool = False):
        self.target_path = os.path.abspath(os.fspath(target_path))
        self.output_path = os.path.abspath(os.fspath(output_path))
        self.delta_only = delta_only
        ext = os.path.splitext(self.output_path)[1] or ".usda"
        self.layer = Sdf.Layer.CreateAnonymous("retarget" + ext)
        self._sublayer = os.path.relpath(self.target_path, os.path.dirname(self.output_path))
        # anonymous layers resolve nothing relative: author against the absolute path and
        # write the path relative to the output folder at save time
        self.layer.subLayerPaths.append(self.target_path)
        self.stage = Usd.Stage.Open(self.layer)
        self.stage.SetEditTarget(Usd.EditTarget(self.layer))
        src_layer = Sdf.Layer.FindOrOpen(self.target_path)
        if src_layer.HasDefaultPrim():
            self.layer.defaultPrim = src_layer.defaultPrim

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
        """Override a mesh's points (frames, V, 3 world space) and extent at the animation's time codes."""
        mesh = self.mesh(animation.prim_path)
        local = world_to_local(np.asarray(world_points, dtype=np.float64), animation.local_to_world)
        set_time_samples(mesh.GetPointsAttr(), animation.time_codes, local)
        extent = np.stack([local.min(axis=1), local.max(axis=1)], axis=1)
        set_time_samples(mesh.GetExtentAttr(), animation.time_codes, extent)

    def save(self, force: bool = False, inputs=()) -> str:
        out = check_output_path(self.output_path, inputs=list(inputs) + [self.target_path], force=force)
        # export a copy so the authoring stage keeps composing over the absolute path
        copy = Sdf.Layer.CreateAnonymous("retarget" + (os.path.splitext(out)[1] or ".usda"))
        copy.TransferContent(self.layer)
        copy.subLayerPaths.clear()
        if not self.delta_only:
            copy.subLayerPaths.append(self._sublayer.replace(os.sep, "/"))
        with atomic_path(out) as tmp:
            if not copy.Export(tmp):
                raise OutputError("USD could not export the layer", out)
        return out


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
    layer = Sdf.Layer.CreateAnonymous("animation" + (os.path.splitext(out)[1] or ".usda"))
    layer.TransferContent(flat)
    stage = Usd.Stage.Open(layer)
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath(rest_prim))
    m = np.array(UsdGeom.XformCache().GetLocalToWorldTransform(mesh.GetPrim()))
    local = world_to_local(np.asarray(points, dtype=np.float64),
                           np.broadcast_to(m, (len(time_codes), 4, 4)))
    set_time_samples(mesh.GetPointsAttr(), time_codes, local)
    extent = np.stack([local.min(axis=1), local.max(axis=1)], axis=1)
    set_time_samples(mesh.GetExtentAttr(), time_codes, extent)
    copy_stage_metadata(stage, time_codes=time_codes, time_codes_per_second=time_codes_per_second,
                        frames_per_second=frames_per_second, up_axis=rest.up_axis,
                        meters_per_unit=rest.meters_per_unit, kilograms_per_unit=rest.kilograms_per_unit)
    data = provenance(inputs, options)
    if extra_layer_data:
        data.update(extra_layer_data)
    layer.customLayerData = _usd_dict(data)
    with atomic_path(out) as tmp:
        if not layer.Export(tmp):
            raise OutputError("USD could not export the stage", out)
    return out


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


def now_iso() -> str:  # pragma: no cover - used only in reports, not in layers
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")

"""Reading: mesh discovery, world-space points, frames, topology and bad input."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose
from pxr import Usd, UsdGeom, Vt

from conftest import box, write_mesh_stage
from usd_retarget.usd import reading
from usd_retarget.errors import StageError, TopologyError
from usd_retarget.geometry.mesh import fan_triangulate
from usd_retarget.usd.reading import read_animation, read_rest


def _moving_box(frames=6):
    pts, counts, idx = box()
    scale = 1 + 0.1 * np.arange(frames)
    return pts[None] * scale[:, None, None], counts, idx


def test_world_space_with_animated_parent(tmp_path):
    pts, counts, idx = _moving_box()
    shift = np.stack([np.arange(6) * 0.5, np.zeros(6), np.arange(6) * -0.25], axis=1)
    path = write_mesh_stage(tmp_path / "a.usda", pts, counts, idx, parent_translate=shift)
    anim = read_animation(path)
    assert anim.points.shape == (6, 8, 3)
    assert_allclose(anim.points, pts + shift[:, None, :], atol=1e-6)
    assert_allclose(anim.seconds, np.arange(1, 7) / 24.0)
    assert anim.topology.face_count == 6 and anim.topology.triangle_count == 12
    assert anim.prim_path == "/Root/Mesh" and anim.up_axis == "Y" and anim.meters_per_unit == 1.0


def test_fan_triangulation_maps_back_to_faces():
    counts = np.array([3, 4, 5])
    idx = np.arange(12)
    tri, face = fan_triangulate(counts, idx)
    assert tri.tolist() == [[0, 1, 2], [3, 4, 5], [3, 5, 6], [7, 8, 9], [7, 9, 10], [7, 10, 11]]
    assert face.tolist() == [0, 1, 1, 2, 2, 2]


def test_frames_inside_time_range_and_resampling(tmp_path):
    pts, counts, idx = _moving_box(8)

    def narrow(stage, mesh):
        stage.SetStartTimeCode(2)
        stage.SetEndTimeCode(7)

    path = write_mesh_stage(tmp_path / "r.usda", pts, counts, idx, extra=narrow)
    anim = read_animation(path)
    assert anim.time_codes.tolist() == [2, 3, 4, 5, 6, 7]
    half = read_animation(path, frame_step=0.5)
    assert half.frame_count == 11
    assert_allclose(half.points[1], (pts[1] + pts[2]) / 2, atol=1e-6)  # USD's linear interpolation


def test_no_time_range_uses_all_samples(tmp_path):
    pts, counts, idx = _moving_box(5)
    path = write_mesh_stage(tmp_path / "n.usda", pts, counts, idx, time_range=False)
    assert read_animation(path).frame_count == 5


def test_explicit_prim_and_several_meshes(tmp_path):
    pts, counts, idx = _moving_box()

    def second(stage, mesh):
        other = UsdGeom.Mesh.Define(stage, "/Root/Other")
        other.GetFaceVertexCountsAttr().Set(Vt.IntArray(counts.tolist()))
        other.GetFaceVertexIndicesAttr().Set(Vt.IntArray(idx.tolist()))
        for t, p in enumerate(pts, 1):
            other.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(p.astype(np.float32) + 5), t)

    path = write_mesh_stage(tmp_path / "two.usda", pts, counts, idx, extra=second)
    with pytest.raises(StageError, match=r"2 animated meshes found.*/Root/Mesh.*/Root/Other"):
        read_animation(path)
    assert_allclose(read_animation(path, prim="/Root/Other").points, pts + 5, atol=1e-6)


def test_rest_mesh(tmp_path):
    pts, counts, idx = box()
    path = write_mesh_stage(tmp_path / "rest.usda", pts, counts, idx, static=True)
    rest = read_rest(path)
    assert_allclose(rest.points, pts)
    with pytest.raises(StageError, match="not time-sampled|no mesh has time-sampled"):
        read_animation(path)


def test_points_stay_float32_where_that_is_exact_or_within_the_tolerance(tmp_path):
    pts, counts, idx = _moving_box()
    still = read_animation(write_mesh_stage(tmp_path / "still.usda", pts, counts, idx))
    assert still.points.dtype == np.float32                        # identity: the stored values
    assert np.array_equal(still.points, pts.astype(np.float32))
    wide = read_animation(tmp_path / "still.usda", dtype=np.float64)
    assert wide.points.dtype == np.float64 and np.array_equal(wide.points, still.points)

    near = np.tile([[0.5, 0.0, -0.25]], (6, 1)) * np.arange(6)[:, None]   # a few sizes away: float32
    anim = read_animation(write_mesh_stage(tmp_path / "near.usda", pts, counts, idx, parent_translate=near))
    exact = read_animation(tmp_path / "near.usda", dtype=np.float64)
    assert anim.points.dtype == np.float32 and exact.points.dtype == np.float64
    size = np.linalg.norm(np.ptp(exact.points[0], axis=0))
    assert np.abs(anim.points - exact.points).max() <= reading.FLOAT32_TOLERANCE * size
    assert np.array_equal(anim.points, exact.points.astype(np.float32))   # rounded once, from float64

    far = np.tile([[3.0e3, 0.0, 0.0]], (6, 1))                      # far from the origin for its size
    anim = read_animation(write_mesh_stage(tmp_path / "far.usda", pts, counts, idx, parent_translate=far))
    assert anim.points.dtype == np.float64
    assert_allclose(anim.points, pts + far[:, None, :], atol=1e-9)


def test_shared_horse_gallop(shared_stages):
    anim = read_animation(shared_stages / "horse_gallop.usdc")
    assert anim.points.shape == (48, 8431, 3)
    assert anim.points.dtype == np.float32                         # as stored: identity transform
    assert anim.time_codes[0] == 1 and anim.time_codes[-1] == 48
    assert anim.topology.triangle_count == 16843


def _bad_stages(tmp_path):
    """name -> (path, kwargs, expected message fragment, exception type)."""
    pts, counts, idx = _moving_box()
    out = {}
    out["missing"] = (tmp_path / "missing.usda", {}, "no such file", StageError)
    garbage = tmp_path / "garbage.usda"
    garbage.write_text("this is not usd\n")
    out["garbage"] = (garbage, {}, "cannot be read as USD", StageError)
    empty = tmp_path / "empty.usda"
    empty.write_text("#usda 1.0\n")
    out["empty"] = (empty, {}, "layer is empty", StageError)
    nomesh = tmp_path / "nomesh.usda"
    st = Usd.Stage.CreateNew(str(nomesh))
    UsdGeom.Xform.Define(st, "/Root")
    st.GetRootLayer().Save()
    out["no mesh"] = (nomesh, {}, "no UsdGeom.Mesh", StageError)
    out["prim missing"] = (write_mesh_stage(tmp_path / "p.usda", pts, counts, idx), {"prim": "/Nope"},
                           "no prim at this path", StageError)
    out["prim not mesh"] = (tmp_path / "p.usda", {"prim": "/Root"}, "not a Mesh", StageError)
    out["static"] = (write_mesh_stage(tmp_path / "s.usda", pts[0], counts, idx, static=True), {},
                     "time-sampled", StageError)
    out["few frames"] = (write_mesh_stage(tmp_path / "f.usda", pts[:3], counts, idx), {},
                         "at least 4 needed", StageError)
    nan = pts.copy()
    nan[2, 3, 1] = np.nan
    out["nan"] = (write_mesh_stage(tmp_path / "nan.usda", nan, counts, idx), {}, "NaN or infinite",
                  StageError)

    def grow(stage, mesh):
        mesh.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(np.zeros((9, 3), np.float32)), 3.0)

    out["vertex count"] = (write_mesh_stage(tmp_path / "vc.usda", pts, counts, idx, extra=grow), {},
                           "vertex count changes", TopologyError)

    def retopo(stage, mesh):
        mesh.GetFaceVertexIndicesAttr().Set(Vt.IntArray(idx.tolist()), 1.0)
        mesh.GetFaceVertexIndicesAttr().Set(Vt.IntArray(np.roll(idx, 1).tolist()), 4.0)

    out["topology"] = (write_mesh_stage(tmp_path / "tc.usda", pts, counts, idx, extra=retopo), {},
                       "changes over time", TopologyError)
    bad_counts = counts.copy()
    bad_counts[0], bad_counts[1] = 2, 6
    out["small face"] = (write_mesh_stage(tmp_path / "sf.usda", pts, bad_counts, idx), {},
                         "has 2 vertices", TopologyError)
    bad_idx = idx.copy()
    bad_idx[5] = 99
    out["index range"] = (write_mesh_stage(tmp_path / "ir.usda", pts, counts, bad_idx), {},
                          "out of range", TopologyError)
    return out


BAD = ["missing", "garbage", "empty", "no mesh", "prim missing", "prim not mesh", "static",
       "few frames", "nan", "vertex count", "topology", "small face", "index range"]


@pytest.mark.parametrize("name", BAD)
def test_bad_input_raises_named_error(tmp_path, name):
    path, kwargs, fragment, exc = _bad_stages(tmp_path)[name]
    with pytest.raises(exc, match=fragment) as info:
        read_animation(path, **kwargs)
    assert str(path.name) in str(info.value)  # the message names the file
    assert "\n" not in str(info.value)


def test_composition_and_usdz_resolve_through_usd(tmp_path):
    """References, payloads, variants, sublayers and usdz packages are read through USD itself."""
    from pxr import Sdf, UsdUtils

    pts, counts, idx = _moving_box()
    asset = write_mesh_stage(tmp_path / "asset.usda", pts, counts, idx)
    shot = Usd.Stage.CreateNew(str(tmp_path / "shot.usda"))
    shot.SetStartTimeCode(1)
    shot.SetEndTimeCode(6)
    root = shot.DefinePrim("/Shot")
    shot.SetDefaultPrim(root)
    vset = root.GetVariantSets().AddVariantSet("look")
    vset.AddVariant("payloaded")
    vset.AddVariant("empty")
    vset.SetVariantSelection("payloaded")
    with vset.GetVariantEditContext():
        shot.DefinePrim("/Shot/Char").GetPayloads().AddPayload(Sdf.Payload("./asset.usda", "/Root"))
    shot.GetRootLayer().Save()
    anim = read_animation(tmp_path / "shot.usda")
    assert anim.prim_path == "/Shot/Char/Mesh"
    assert_allclose(anim.points, pts, atol=1e-6)
    top = Sdf.Layer.CreateNew(str(tmp_path / "top.usda"))
    top.subLayerPaths.append("./shot.usda")
    top.Save()
    assert read_animation(tmp_path / "top.usda").frame_count == 6
    package = tmp_path / "asset.usdz"
    assert UsdUtils.CreateNewUsdzPackage(Sdf.AssetPath(str(asset)), str(package))
    assert_allclose(read_animation(package).points, pts, atol=1e-6)

"""`run --write rig|both` (issue 27, onto unrigged targets): the result as a live UsdSkel rig that
UsdSkel's own skinning (BakeSkinning of the composed output) turns back into the written points."""

from __future__ import annotations

import json

import numpy as np
import pytest
import scipy.sparse as sp
from conftest import SAMPLES, hinged_boxes, write_mesh_stage
from pxr import Gf, Sdf, Usd, UsdGeom, UsdSkel

from usd_retarget import pipeline
from usd_retarget.cli import main as cli_main
from usd_retarget.cli.inspect_cmd import describe
from usd_retarget.usd.reading import read_animation
from usd_retarget.usd.rig import RIG_MAX, RIG_RMS, fit_rig
from usd_retarget.usd.writing import validate


def _baked_points(rig_file, prim_path, time_codes) -> np.ndarray:
    """UsdSkel.BakeSkinning of the composed rig output, in memory: world points (F, V, 3)."""
    flat = Sdf.Layer.CreateAnonymous("baked.usdc")
    flat.TransferContent(Usd.Stage.Open(str(rig_file)).Flatten())
    stage = Usd.Stage.Open(flat)
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath(prim_path))
    assert UsdSkel.BakeSkinning(UsdSkel.Root.Find(mesh.GetPrim()),
                                Gf.Interval(float(time_codes[0]), float(time_codes[-1])))
    cache, out = UsdGeom.XformCache(), []
    for t in time_codes:
        cache.SetTime(Usd.TimeCode(float(t)))
        m = np.array(cache.GetLocalToWorldTransform(mesh.GetPrim()))
        out.append(np.asarray(mesh.GetPointsAttr().Get(Usd.TimeCode(float(t))), np.float64) @ m[:3, :3] + m[3, :3])
    return np.array(out)


def _errors(a, b):
    """(clip RMS, worst frame RMS, max) of |a − b|, of the bounding-box diagonal of b."""
    diag = float(np.linalg.norm(np.ptp(np.asarray(b).reshape(-1, 3), axis=0)))
    e = np.linalg.norm(np.asarray(a, np.float64) - np.asarray(b, np.float64), axis=2)
    return np.sqrt((e ** 2).mean()) / diag, np.sqrt((e ** 2).mean(axis=1)).max() / diag, e.max() / diag


def test_two_bone_bar_has_its_known_rotations_and_needs_no_shape():
    """The hinged bar: near half still, far half swinging about Z by θ(t) about x = 1. With one
    joint per half (hard weights) the fit is the hinge: the far joint turns by θ(t) about Z, the
    near one not at all, and the only blend shape (the mean residual) is zero."""
    pts, _, _, _ = hinged_boxes(frames=12, angle=np.pi / 3)
    rest = hinged_boxes(frames=12, angle=0.0)[0][0]
    far = rest[:, 0] > 1.0 + 1e-9
    blend = sp.csr_matrix((np.ones(len(rest)), (np.arange(len(rest)), far.astype(int))), shape=(len(rest), 2))
    fit = fit_rig(pts, rest, blend, np.eye(3))
    theta = np.pi / 3 * np.sin(np.linspace(0, 2 * np.pi, 12, endpoint=False))
    c, s = np.cos(theta), np.sin(theta)
    want = np.zeros((12, 3, 3))
    want[:, 0, 0], want[:, 0, 1], want[:, 1, 0], want[:, 1, 1], want[:, 2, 2] = c, -s, s, c, 1.0
    assert np.allclose(fit.rotations[:, 1], want, atol=1e-9)
    assert np.allclose(fit.rotations[:, 0], np.eye(3), atol=1e-9)
    assert fit.shapes.shape[0] == 1 and np.abs(fit.shapes).max() <= 1e-9
    assert fit.rms <= 1e-9 and fit.max <= 1e-9


def test_unrepresentable_motion_gets_shapes_until_the_bounds_hold():
    """A bar that stretches (no rigid joint can) needs blend shapes; the fit adds the fewest that
    bring every frame within the bounds, and says how far it is."""
    pts, _, _, _ = hinged_boxes(frames=12, angle=np.pi / 4)
    rest = hinged_boxes(frames=12, angle=0.0)[0][0]
    stretch = 1.0 + 0.1 * np.sin(np.linspace(0, 2 * np.pi, 12, endpoint=False))[:, None]
    pts = pts.copy()
    pts[:, :, 0] *= stretch
    far = rest[:, 0] > 1.0 + 1e-9
    blend = sp.csr_matrix((np.ones(len(rest)), (np.arange(len(rest)), far.astype(int))), shape=(len(rest), 2))
    fit = fit_rig(pts, rest, blend, np.eye(3))
    assert fit.shapes.shape[0] >= 2
    assert fit.frame_rms.max() <= RIG_RMS and fit.max <= RIG_MAX
    lbs_only = fit_rig(pts, rest, blend, np.eye(3), rms=1.0, largest=1.0)    # bounds met by the mean alone
    assert lbs_only.shapes.shape[0] == 1 and lbs_only.rms > RIG_RMS       # it says how far it is


@pytest.fixture(scope="module")
def horse_rig(tmp_path_factory):
    from conftest import SHARED

    if not SHARED.is_dir():
        pytest.skip("../shared/stages is absent")
    folder = tmp_path_factory.mktemp("horse_rig")
    out = folder / "camel.usdc"
    res = pipeline.retarget(str(SHARED / "horse_gallop.usdc"), None, str(out),
                            pipeline.RetargetOptions(segments=14, model="articulated", write="both"),
                            target_rest=str(SHARED / "camel_reference.usdc"),
                            source_rest=str(SHARED / "horse_reference.usdc"),
                            markers=str(SHARED / "horse_camel_markers.json"), progress=False)
    return res, out, folder / "camel.rig.usdc"


def test_horse_to_camel_rig_skins_back_into_the_points(horse_rig):
    """BakeSkinning of the composed rig output equals the points output: RMS ≤ 0.05 % and max
    ≤ 0.5 % of the bounding-box diagonal, per frame and over the clip; no points per frame on
    the mesh; validate() passes; our reader reads it as skinned."""
    res, points_file, rig_file = horse_rig
    r = res.report
    assert r["output"] == str(points_file) and r["rig"]["output"] == str(rig_file)
    ref = read_animation(points_file)
    baked = _baked_points(rig_file, ref.prim_path, ref.time_codes)
    clip, frame, largest = _errors(baked, ref.points)
    assert clip <= RIG_RMS and frame <= RIG_RMS and largest <= RIG_MAX, (clip, frame, largest)
    assert r["rig"]["rms_relative"] == pytest.approx(clip, rel=0.05)
    stage = Usd.Stage.Open(str(rig_file))
    layer = stage.GetRootLayer()
    spec = layer.GetAttributeAtPath(ref.prim_path + ".points")
    assert spec is not None and not spec.GetInfo("timeSamples")                  # a default: the bind pose
    assert validate(rig_file) == []
    back = read_animation(rig_file)
    assert back.rig is not None and back.frame_count == ref.frame_count
    assert _errors(back.points, ref.points)[0] <= RIG_RMS
    info = describe(str(rig_file))
    assert info["animated"] and info["skinning"]["joints"] == r["rig"]["joints"]


def test_rig_output_is_the_source_of_a_second_run(horse_rig, tmp_path):
    """A rig output read back (UsdSkel skinning) drives another run like its points would."""
    res, points_file, rig_file = horse_rig
    target = res.report["transfer"]["output"]
    out = tmp_path / "again.usdc"
    again = pipeline.retarget(str(rig_file), target, str(out), pipeline.RetargetOptions(segments=14), progress=False)
    assert again.output and again.report["objective"]["success"]


def test_com_model_rig_has_a_flat_skeleton_and_skins_back(tmp_path):
    """The COM model's result is not rigid per segment: the rig fits its joints from the points
    (one root joint per segment) and blend shapes carry the rest, within the same bounds."""
    from conftest import horse_variant

    src, tgt = SAMPLES / "quadruped_gallop.usdc", tmp_path / "target.usdc"
    horse_variant(tgt, read_animation(src), scale=1.3, roll=3, prim="/Target/Mesh")
    before = open(tgt, "rb").read()
    out = tmp_path / "out.usdc"
    assert cli_main(["run", str(src), str(tgt), "-o", str(out), "--write", "rig", "--report",
                     str(tmp_path / "r.json"), "--quiet"]) == 0
    r = json.load(open(tmp_path / "r.json"))
    assert r["rig"]["output"] == str(out)
    stage = Usd.Stage.Open(str(out))
    skel = UsdSkel.Skeleton(stage.GetPrimAtPath(r["rig"]["skeleton"]))
    assert all("/" not in str(j) for j in skel.GetJointsAttr().Get())                # flat
    ref = pipeline.retarget(str(src), str(tgt), str(tmp_path / "points.usdc"), pipeline.RetargetOptions(),
                            progress=False)
    baked = _baked_points(out, "/Target/Mesh", read_animation(tgt).time_codes)
    clip, frame, largest = _errors(baked, ref.points)
    assert clip <= RIG_RMS and frame <= RIG_RMS and largest <= RIG_MAX, (clip, frame, largest)
    assert open(tgt, "rb").read() == before                                          # the input untouched


def test_rig_onto_a_rigged_target_is_refused_with_one_line(tmp_path, capsys):
    out = tmp_path / "out.usdc"
    assert cli_main(["run", str(SAMPLES / "camel_gallop.usdc"), str(SAMPLES / "quadruped_skinned.usdc"), "-o",
                     str(out), "--write", "rig", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "rigged target" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


def test_write_both_refuses_an_existing_rig_file_before_any_work(tmp_path, capsys):
    src, tgt = SAMPLES / "quadruped_gallop.usdc", tmp_path / "target.usdc"
    horse = read_animation(src)
    tri = horse.topology.triangles
    write_mesh_stage(tgt, np.asarray(horse.points) * 1.2, np.full(len(tri), 3), tri.reshape(-1),
                     times=horse.time_codes, prim="/Target/Mesh")
    (tmp_path / "out.rig.usdc").write_text("")
    assert cli_main(["run", str(src), str(tgt), "-o", str(tmp_path / "out.usdc"), "--write", "both", "--quiet"]) == 2
    assert "out.rig.usdc" in capsys.readouterr().err
    assert not (tmp_path / "out.usdc").exists()


# ------------------------------------------------------------------ another client: Blender

BLENDER_PYTHON = __import__("os").environ.get("USD_RETARGET_BLENDER_PYTHON")


@pytest.mark.skipif(not BLENDER_PYTHON, reason="set USD_RETARGET_BLENDER_PYTHON to a Python with bpy")
def test_blender_imports_the_rig_as_an_armature_and_plays_its_skinning(tmp_path):
    """Blender's USD importer on a rig output: the mesh has an ARMATURE modifier and no mesh
    sequence cache, and plays within 1e-4 m of usd-core's skinning at five frames."""
    import pathlib
    import subprocess

    from conftest import horse_variant

    src, tgt = SAMPLES / "quadruped_gallop.usdc", tmp_path / "target.usdc"
    horse_variant(tgt, read_animation(src), scale=1.3, roll=3, prim="/Target/Mesh")
    out = tmp_path / "rig.usda"
    assert pipeline.retarget(str(src), str(tgt), str(out), pipeline.RetargetOptions(model="articulated",
                                                                                  write="rig"), progress=False).output
    played = tmp_path / "played.npz"
    script = pathlib.Path(__file__).with_name("clients") / "blender_points.py"
    subprocess.run([BLENDER_PYTHON, str(script), str(out), "Mesh", str(played)], check=True,
                   capture_output=True, timeout=600)
    data = np.load(played)
    assert "ARMATURE" in list(data["modifiers"]) and "MESH_SEQUENCE_CACHE" not in list(data["modifiers"])
    codes = read_animation(tgt).time_codes
    usd = _baked_points(out, "/Target/Mesh", codes)
    first = int(data["frame_range"][0])
    for i in np.linspace(0, len(codes) - 1, 5).astype(int):
        z_up = np.stack([usd[i][:, 0], -usd[i][:, 2], usd[i][:, 1]], axis=-1)
        np.testing.assert_allclose(data["points"][int(codes[i]) - first], z_up, atol=1e-4)

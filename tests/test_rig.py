"""`run --write rig|both` (issue 27, onto unrigged targets): the result as a live UsdSkel rig that
UsdSkel's own skinning (BakeSkinning of the composed output) turns back into the written points."""

from __future__ import annotations

import json
import os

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
    assert len(fit.shapes) == 1 and np.abs(fit.shapes[0]).max() <= 1e-9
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
    assert len(fit.shapes) >= 2
    assert fit.frame_rms.max() <= RIG_RMS and fit.max <= RIG_MAX
    # every weight in a DCC's slider range [0, 1] (Blender clamps the rest), and the skinning of
    # the bind pose plus the weighted shapes still gives the points within the reported figure
    assert fit.coefficients.min() >= 0.0 and fit.coefficients.max() <= 1.0 + 1e-12
    trans = fit.origins - np.einsum("fsij,sj->fsi", fit.rotations, fit.pivots)
    a = np.einsum("vk,fvkij->fvij", fit.weights, fit.rotations[:, fit.indices])
    b = np.einsum("vk,fvki->fvi", fit.weights, trans[:, fit.indices])
    shaped = rest[None] + fit.offsets(fit.coefficients)
    skinned = np.einsum("fvij,fvj->fvi", a, shaped) + b
    diag = float(np.linalg.norm(np.ptp(pts.reshape(-1, 3), axis=0)))
    assert np.linalg.norm(skinned - pts, axis=2).max() / diag == pytest.approx(fit.max, rel=1e-3, abs=1e-6)
    lbs_only = fit_rig(pts, rest, blend, np.eye(3), rms=1.0, largest=1.0)    # bounds met by the mean alone
    assert len(lbs_only.shapes) == 1 and lbs_only.rms > RIG_RMS       # it says how far it is


def test_blend_shapes_move_only_the_regions_whose_residual_they_carry():
    """The bar held still but for its tip, which bulges (no rigid joint can): every shape past the
    mean names its region's vertices (pointIndices), all in the tip's half, and the bounds hold."""
    rest = hinged_boxes(frames=16, angle=0.0, rings=33)[0][0]
    bulge = 1.0 + 0.3 * np.sin(np.linspace(0, 2 * np.pi, 16, endpoint=False))[:, None]
    pts = np.broadcast_to(rest, (16,) + rest.shape).copy()
    tip = rest[:, 0] > 1.5
    pts[:, tip, 1] = 0.25 + (rest[tip, 1] - 0.25) * bulge
    far = rest[:, 0] > 1.0 + 1e-9
    blend = sp.csr_matrix((np.ones(len(rest)), (np.arange(len(rest)), far.astype(int))), shape=(len(rest), 2))
    fit = fit_rig(pts, rest, blend, np.eye(3))
    assert len(fit.shapes) >= 2 and fit.frame_rms.max() <= RIG_RMS and fit.max <= RIG_MAX
    assert len(fit.shape_points[0]) == len(rest)                            # the mean moves every point
    assert fit.shape_segments[0] == -1 and (fit.shape_segments[1:] == 1).all()    # the rest: the far segment's
    for points, shape in zip(fit.shape_points[1:], fit.shapes[1:]):
        assert far[points].all() and len(points) < far.sum() and shape.shape == (len(points), 3)
    moved = np.zeros(len(rest), bool)
    for points, shape in zip(fit.shape_points[1:], fit.shapes[1:]):
        moved[points[np.abs(shape).max(axis=1) > 1e-6]] = True
    assert moved.any() and not moved[~tip].any()                            # nothing the bulge leaves still


def test_regions_never_outnumber_a_segments_distinct_points_and_warn_nothing():
    """A segment whose bind points are two points repeated (coincident vertices, a collapsed part)
    gets two regions, one per point, and k-means' empty-cluster and kmeans++ warnings do not reach
    the user; a segment of spread points gets its 8."""
    import warnings

    from usd_retarget.usd.rig import REGIONS_PER_SEGMENT, _regions

    bind = np.concatenate([np.zeros((10, 3)), np.ones((10, 3)), np.random.default_rng(2).normal(size=(40, 3))])
    segments = np.repeat([0, 1], [20, 40])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        labels = _regions(bind, segments)
    assert len(set(labels[:10])) == 1 and len(set(labels[10:20])) == 1 and labels[0] != labels[10]
    assert len(set(labels[20:])) == REGIONS_PER_SEGMENT and not set(labels[20:]) & set(labels[:20])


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


@pytest.mark.xdist_group("horse_rig")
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
    # issue 27's size bar: the rig layer is at most a quarter of the points layer it replaces, and
    # its region shapes each move part of the mesh (pointIndices), the mean the whole of it
    assert rig_file.stat().st_size <= 0.25 * points_file.stat().st_size
    mesh = stage.GetPrimAtPath(ref.prim_path)
    shapes = [UsdSkel.BlendShape(stage.GetPrimAtPath(t)) for t in UsdSkel.BindingAPI(mesh).GetBlendShapeTargetsRel().GetTargets()]
    moved = [len(s.GetPointIndicesAttr().Get() or ()) or ref.vertex_count for s in shapes]
    assert len(shapes) == r["rig"]["blend_shapes"] and moved[0] == ref.vertex_count and max(moved[1:]) < ref.vertex_count // 4
    # each shape is named by the segment its region lies in (the mean: "mean"), as the report counts them
    names = [s.GetPrim().GetName() for s in shapes]
    by_segment = r["rig"]["blend_shapes_by_segment"]
    assert names[0] == "RetargetRig_000_mean" and sum(by_segment.values()) == len(shapes) - 1
    assert {n.split("_", 2)[2] for n in names[1:]} == set(by_segment)
    assert all(sum(n.endswith("_" + seg) for n in names[1:]) == k for seg, k in by_segment.items())


@pytest.mark.xdist_group("horse_rig")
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
    # and the rig output is the target of another run (read as skinned, written over as points)
    again = pipeline.retarget(str(src), str(out), str(tmp_path / "again.usdc"), pipeline.RetargetOptions(),
                              progress=False)
    assert again.output and again.report["objective"]["success"]


def _with_a_second_mesh(path):
    """The sample rigged quadruped with a second mesh under its SkelRoot: a box bound rigidly
    (constant influence) to the joint that holds the most points at full weight."""
    import shutil

    shutil.copy(SAMPLES / "quadruped_skinned.usdc", path)
    stage = Usd.Stage.Open(str(path))
    body = UsdGeom.Mesh(stage.GetPrimAtPath("/Quadruped/Mesh"))
    query = UsdSkel.BindingAPI(body.GetPrim())
    n = query.GetJointIndicesPrimvar().GetElementSize()
    idx = np.asarray(query.GetJointIndicesPrimvar().Get()).reshape(-1, n)
    wts = np.asarray(query.GetJointWeightsPrimvar().Get()).reshape(-1, n)
    full = idx[np.arange(len(idx)), wts.argmax(axis=1)][wts.max(axis=1) >= 0.999]
    joint = int(np.bincount(full).argmax())
    rest = np.asarray(body.GetPointsAttr().Get(), np.float64)
    members = np.flatnonzero((wts.max(axis=1) >= 0.999) & (idx[np.arange(len(idx)), wts.argmax(axis=1)] == joint))
    centre = rest[members].mean(axis=0)
    box = UsdGeom.Mesh.Define(stage, "/Quadruped/Extra")
    corners = centre + 0.05 * np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], np.float64)
    box.CreatePointsAttr([Gf.Vec3f(*map(float, c)) for c in corners])
    box.CreateFaceVertexCountsAttr([4] * 6)
    box.CreateFaceVertexIndicesAttr([0, 1, 3, 2, 4, 6, 7, 5, 0, 4, 5, 1, 2, 3, 7, 6, 0, 2, 6, 4, 1, 5, 7, 3])
    binding = UsdSkel.BindingAPI.Apply(box.GetPrim())
    binding.CreateSkeletonRel().SetTargets(["/Quadruped/Skeleton"])
    binding.CreateJointIndicesPrimvar(True, 1).Set([joint])
    binding.CreateJointWeightsPrimvar(True, 1).Set([1.0])
    binding.CreateGeomBindTransformAttr(query.GetGeomBindTransformAttr().Get())
    stage.GetRootLayer().Save()
    return members


def test_rigged_target_gets_its_own_animation_and_the_second_mesh_follows(tmp_path):
    """Onto the sample rigged quadruped: the layer overrides its own SkelAnimation (no points on
    the mesh), its skinning reproduces the optimised points within 1 % of the mean bone length,
    a second mesh bound to the same skeleton moves with it, and the input's bytes are unchanged."""
    target = tmp_path / "rigged.usdc"
    members = _with_a_second_mesh(target)
    before = open(target, "rb").read()
    out = tmp_path / "out.usdc"
    res = pipeline.retarget(str(SAMPLES / "camel_gallop.usdc"), str(target), str(out),
                            pipeline.RetargetOptions(model="articulated", write="both"), target_prim="/Quadruped/Mesh",
                            progress=False)
    r = res.report["rig"]
    assert r["animation"] == "/Quadruped/Gallop" and r["output"] == str(tmp_path / "out.rig.usdc")
    rig_file = tmp_path / "out.rig.usdc"
    layer = Sdf.Layer.FindOrOpen(str(rig_file))
    assert layer.GetAttributeAtPath("/Quadruped/Gallop.rotations").GetInfo("timeSamples")
    assert layer.GetAttributeAtPath("/Quadruped/Mesh.points") is None                    # its own skinning
    points = read_animation(out, "/Quadruped/Mesh")
    skinned = read_animation(rig_file, "/Quadruped/Mesh")
    error = np.linalg.norm(np.asarray(skinned.points, np.float64) - np.asarray(points.points, np.float64), axis=2)
    assert error.max() <= 0.01 * r["bone_length"] and r["max_relative_to_bone"] <= 0.01
    assert r["max_relative_to_bone"] == pytest.approx(error.max() / r["bone_length"], rel=0.05, abs=1e-4)
    assert validate(rig_file) == []
    # the second mesh follows the joint it is bound to, as that joint's full-weight points do
    extra_in, extra_out = read_animation(target, "/Quadruped/Extra"), read_animation(rig_file, "/Quadruped/Extra")
    assert np.abs(np.asarray(extra_out.points) - np.asarray(extra_in.points)).max() > 1e-3
    from usd_retarget.geometry.rigid import fit_groups

    moved = fit_groups(np.asarray(skinned.points[0], np.float64)[members], np.asarray(skinned.points)[:, members],
                       np.zeros(members.size, np.int64), groups=1)          # frame 0 -> t of those points
    predicted = moved.apply(np.asarray(extra_out.points[0], np.float64), np.zeros(8, np.int64))
    assert np.abs(predicted - np.asarray(extra_out.points)).max() <= 2e-3
    assert open(target, "rb").read() == before


def test_rigged_target_whose_weights_cannot_carry_the_motion_reports_its_error(tmp_path):
    """The COM model's result bends the mesh inside the rig's two-influence weights: the fit is
    as close as those weights allow, and the report says how far that is, as measured."""
    out = tmp_path / "out.usdc"
    res = pipeline.retarget(str(SAMPLES / "camel_gallop.usdc"), str(SAMPLES / "quadruped_skinned.usdc"), str(out),
                            pipeline.RetargetOptions(write="both"), progress=False)
    r = res.report["rig"]
    points = read_animation(out)
    skinned = read_animation(tmp_path / "out.rig.usdc")
    error = np.linalg.norm(np.asarray(skinned.points, np.float64) - np.asarray(points.points, np.float64), axis=2)
    assert r["max_relative_to_bone"] == pytest.approx(error.max() / r["bone_length"], rel=0.05)
    assert r["max_relative_to_bone"] > 0.005                         # not representable: said, not hidden
    assert len(r["frame_max_relative_to_bone"]) == points.frame_count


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

BLENDER_PYTHON = os.environ.get("USD_RETARGET_BLENDER_PYTHON")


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
    stage = Usd.Stage.Open(str(out))                 # region shapes (pointIndices) for Blender to play
    assert any(UsdSkel.BlendShape(p).GetPointIndicesAttr().HasAuthoredValue() for p in stage.Traverse()
               if p.IsA(UsdSkel.BlendShape))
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

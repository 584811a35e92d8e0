"""UsdSkel input and output (issue 15): skinned meshes read through usd-core's skinning, bad
skinning data refused, and layers over a skinned target that switch its binding off."""

from __future__ import annotations

import hashlib
import os
import pathlib
import subprocess

import numpy as np
import pytest
from conftest import SAMPLES, hinged_boxes, rigid_rig, write_rig_stage
from numpy.testing import assert_allclose
from pxr import Gf, Usd, UsdGeom, UsdSkel, Vt

from usd_retarget import pipeline
from usd_retarget.cli import main as cli_main
from usd_retarget.cli.inspect_cmd import describe
from usd_retarget.errors import StageError
from usd_retarget.usd.reading import read_animation, read_rest
from usd_retarget.usd.writing import OverrideLayer, validate

SKINNED = SAMPLES / "quadruped_skinned.usdc"


def _digest(path) -> str:
    return hashlib.sha256(pathlib.Path(path).read_bytes()).hexdigest()


def _row_rotation_z(theta, pivot):
    """(frames, 4, 4) row-vector transforms: rotate about +Z by theta through pivot."""
    c, s = np.cos(theta), np.sin(theta)
    m = np.tile(np.eye(4), (len(theta), 1, 1))
    m[:, 0, 0], m[:, 0, 1], m[:, 1, 0], m[:, 1, 1] = c, s, -s, c      # p' = p M: the transpose of R
    pivot = np.asarray(pivot, dtype=np.float64)
    m[:, 3, :3] = pivot - pivot @ m[:, :3, :3]
    return m


def hinge_rig(path, frames=12, extra=None, **kw):
    """hinged_boxes as a two-joint rig: the far half of the bar bound to a joint that swings about
    Z at x = 1, the rest to the root joint. Returns (path, the point cache it should equal)."""
    pts, counts, idx, _ = hinged_boxes(frames)
    rest = pts[0]
    theta = (np.pi / 3) * np.sin(np.linspace(0, 2 * np.pi, frames, endpoint=False))
    local = np.tile(np.eye(4), (frames, 2, 1, 1))
    local[:, 1] = _row_rotation_z(theta, (1.0, 0.0, 0.0))
    far = (rest[:, 0] > 1.0 + 1e-9).astype(np.int32)
    write_rig_stage(path, rest, counts, idx, ["root", "root/far"], local, far[:, None],
                    np.ones((len(rest), 1)), extra=extra, **kw)
    return pathlib.Path(path), pts


def _baked(path, out):
    """USD's own answer: UsdSkel.BakeSkinning into the session layer (the files stay as they are),
    the composed result exported as a point cache."""
    stage = Usd.Stage.Open(str(path))
    stage.SetEditTarget(stage.GetSessionLayer())
    for prim in stage.Traverse():
        if prim.IsA(UsdSkel.Root):
            assert UsdSkel.BakeSkinning(UsdSkel.Root(prim),
                                        Gf.Interval(stage.GetStartTimeCode(), stage.GetEndTimeCode()))
    assert stage.Export(str(out))
    return out


# ------------------------------------------------------------------ reading

def test_hinge_rig_reads_as_the_hinge(tmp_path):
    path, expected = hinge_rig(tmp_path / "hinge.usda")
    anim = read_animation(path)
    assert anim.rig is not None and anim.rig.skeleton == "/Rig/Skeleton" and anim.rig.joints == 2
    assert anim.rig.animation == "/Rig/Anim" and anim.rig.influences == 1
    assert anim.frame_count == 12 and anim.prim_path == "/Rig/Mesh"
    assert_allclose(anim.points, expected, atol=1e-5)
    assert np.abs(anim.points[3] - anim.points[0]).max() > 0.3       # it does move


def test_skinned_sample_equals_its_point_cache_and_usd_bake(tmp_path):
    skinned = read_animation(SKINNED)
    cache = read_animation(SAMPLES / "quadruped_gallop.usdc")
    baked = read_animation(_baked(SKINNED, tmp_path / "baked.usdc"))
    assert skinned.rig is not None and skinned.rig.joints == 12 and baked.rig is None
    assert_allclose(skinned.time_codes, cache.time_codes)
    assert_allclose(skinned.points, cache.points, atol=1e-5)        # the generator's own skinning
    assert_allclose(skinned.points, baked.points, atol=1e-6)        # usd-core's bake
    # the rest pose of the rig is the bind-pose mesh
    assert_allclose(read_rest(SKINNED).points, read_rest(SAMPLES / "quadruped_rest.usdc").points, atol=1e-7)


def test_skeleton_space_and_ignored_mesh_transform(tmp_path):
    """UsdSkel skins in the skeleton's space and ignores the mesh's own transform: a travelling
    SkelRoot moves the points, a translate on the mesh does not; as USD's own bake says."""
    frames = 12
    travel = np.stack([np.linspace(0, 2, frames), np.zeros(frames), np.zeros(frames)], axis=1)
    path, expected = hinge_rig(tmp_path / "moving.usda", frames, root_translate=travel,
                               mesh_translate=(0.0, 5.0, 0.0))
    anim = read_animation(path)
    assert_allclose(anim.points, expected + travel[:, None, :], atol=1e-5)
    assert_allclose(anim.points, read_animation(_baked(path, tmp_path / "baked.usdc")).points, atol=1e-5)


def test_blend_shapes_are_applied_before_skinning(tmp_path):
    offsets = np.zeros((4, 3))
    offsets[:, 1] = 0.25                        # lift the first ring of the bar

    def shapes(stage, mesh, skeleton, anim):
        shape = UsdSkel.BlendShape.Define(stage, mesh.GetPath().AppendChild("lift"))
        shape.CreateOffsetsAttr(Vt.Vec3fArray.FromNumpy(offsets.astype(np.float32)))
        shape.CreatePointIndicesAttr(Vt.IntArray([0, 1, 2, 3]))
        binding = UsdSkel.BindingAPI(mesh.GetPrim())
        binding.CreateBlendShapesAttr(Vt.TokenArray(["lift"]))
        binding.CreateBlendShapeTargetsRel().SetTargets([shape.GetPath()])
        anim.CreateBlendShapesAttr(Vt.TokenArray(["lift"]))
        for t in range(1, 13):
            anim.CreateBlendShapeWeightsAttr().Set(Vt.FloatArray([t / 12.0]), float(t))

    path, expected = hinge_rig(tmp_path / "shapes.usda", extra=shapes)
    anim = read_animation(path)
    assert anim.rig.blend_shapes == ("lift",)
    lifted = expected.copy()
    lifted[:, :4, 1] += 0.25 * (np.arange(1, 13) / 12.0)[:, None]
    assert_allclose(anim.points, lifted, atol=1e-5)
    assert_allclose(anim.points, read_animation(_baked(path, tmp_path / "baked.usdc")).points, atol=1e-5)


def test_prim_chooses_among_skinned_meshes(tmp_path):
    def second(stage, mesh, skeleton, anim):
        other = UsdGeom.Mesh.Define(stage, "/Rig/Other")
        for name in ("faceVertexCounts", "faceVertexIndices", "points"):
            other.GetPrim().CreateAttribute(name, mesh.GetPrim().GetAttribute(name).GetTypeName()).Set(
                mesh.GetPrim().GetAttribute(name).Get())
        b = UsdSkel.BindingAPI.Apply(other.GetPrim())
        b.CreateSkeletonRel().SetTargets([skeleton.GetPath()])
        n = len(mesh.GetPointsAttr().Get())
        b.CreateJointIndicesPrimvar(True, 1).Set(Vt.IntArray([1]))
        b.CreateJointWeightsPrimvar(True, 1).Set(Vt.FloatArray([1.0]))
        assert n > 0

    path, expected = hinge_rig(tmp_path / "two.usda", extra=second)
    with pytest.raises(StageError, match="2 animated meshes found, choose one with --prim"):
        read_animation(path)
    assert_allclose(read_animation(path, "/Rig/Mesh").points, expected, atol=1e-5)
    other = read_animation(path, "/Rig/Other")          # rigidly bound (constant) to the swinging joint
    assert other.rig.interpolation == "constant"
    swing = _row_rotation_z(np.array([np.pi / 3 * np.sin(2 * np.pi * 4 / 12)]), (1.0, 0.0, 0.0))[0]
    assert_allclose(other.points[4], expected[0] @ swing[:3, :3] + swing[3, :3], atol=1e-5)


def test_inspect_says_skinned(tmp_path, capsys):
    info = describe(str(SKINNED))
    assert info["animated"] and info["frames"] == 48
    assert info["skinning"]["skeleton"] == "/Quadruped/Skeleton"
    assert info["skinning"]["animation"] == "/Quadruped/Gallop"
    assert info["skinning"]["joints"] == 12 and info["skinning"]["influences"] == 2
    assert cli_main(["inspect", str(SKINNED)]) == 0
    out = capsys.readouterr().out
    assert "skinned by skeleton /Quadruped/Skeleton (12 joints), animation /Quadruped/Gallop, " \
           "2 influences per point" in out
    # a rig without an animation is a rest pose
    path, _ = hinge_rig(tmp_path / "still.usda", extra=lambda s, m, sk, a: UsdSkel.BindingAPI(
        sk.GetPrim()).GetAnimationSourceRel().SetTargets([]))
    info = describe(str(path))
    assert not info["animated"] and info["skinning"]["animation"] is None
    with pytest.raises(StageError, match="no mesh has time-sampled points or a skeleton animation"):
        read_animation(path)


def _weights(values):
    def edit(stage, mesh, skeleton, anim):
        UsdSkel.BindingAPI(mesh.GetPrim()).GetJointWeightsPrimvar().Set(Vt.FloatArray(values(mesh)))
    return edit


def _indices(values):
    def edit(stage, mesh, skeleton, anim):
        UsdSkel.BindingAPI(mesh.GetPrim()).GetJointIndicesPrimvar().Set(Vt.IntArray(values(mesh)))
    return edit


def _n(mesh):
    return len(mesh.GetPointsAttr().Get())


BAD = {
    "weights do not sum to 1": (_weights(lambda m: [0.7] * _n(m)), "joint weights of point 0 sum to 0.7, not 1"),
    "negative weight": (_weights(lambda m: [-1.0] + [1.0] * (_n(m) - 1)), "negative or non-finite joint weight"),
    "index out of range": (_indices(lambda m: [0] * (_n(m) - 1) + [5]), "joint index 5 .* out of range for 2 joints"),
    "too few influences": (_indices(lambda m: [0] * (_n(m) - 3)), "influences hold 33 indices and 36 weights"),
    "unknown joint": (lambda s, m, sk, a: UsdSkel.BindingAPI(m.GetPrim()).CreateJointsAttr(
        Vt.TokenArray(["root", "root/elbow"])), "skel:joints names joint 'root/elbow', which its Skeleton"),
    "skeleton without joints": (lambda s, m, sk, a: sk.GetJointsAttr().Set(Vt.TokenArray([])),
                                "its Skeleton /Rig/Skeleton has no joints"),
    "skeleton target is not a Skeleton": (
        lambda s, m, sk, a: UsdSkel.BindingAPI(m.GetPrim()).GetSkeletonRel().SetTargets([a.GetPath()]),
        "skel:skeleton targets /Rig/Anim, which is not a Skeleton"),
    "animation animates an unknown joint": (lambda s, m, sk, a: a.GetJointsAttr().Set(
        Vt.TokenArray(["root", "root/tail"])), "animates joint 'root/tail', which the Skeleton"),
    "animation source is not an animation": (
        lambda s, m, sk, a: UsdSkel.BindingAPI(sk.GetPrim()).GetAnimationSourceRel().SetTargets([m.GetPath()]),
        "skel:animationSource /Rig/Mesh, which is not a SkelAnimation"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_skinning_data_is_a_clear_error(tmp_path, capsys, case):
    edit, message = BAD[case]
    path, _ = hinge_rig(tmp_path / "bad.usda", extra=edit)
    digest = _digest(path)
    with pytest.raises(StageError, match=message) as info:
        read_animation(path)
    assert str(path) in str(info.value) and "/Rig/Mesh" in str(info.value)
    out = tmp_path / "out.usda"
    code = cli_main(["segment", str(path), "-o", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert "/Rig/Mesh" in err and not out.exists() and _digest(path) == digest


# ------------------------------------------------------------------ writing over a skinned target

def _skinning_targets(stage) -> int:
    cache = UsdSkel.Cache()
    total = 0
    for prim in stage.Traverse():
        if prim.IsA(UsdSkel.Root):
            root = UsdSkel.Root(prim)
            cache.Populate(root, Usd.PrimDefaultPredicate)
            total += sum(len(b.GetSkinningTargets()) for b in cache.ComputeSkelBindings(root, Usd.PrimDefaultPredicate))
    return total


def test_layer_over_skinned_target_switches_the_binding_off(tmp_path):
    frames = 12
    travel = np.stack([np.linspace(0, 1, frames), np.zeros(frames), np.zeros(frames)], axis=1)
    path, _ = hinge_rig(tmp_path / "target.usda", frames, root_translate=travel, mesh_translate=(0.0, 0.5, 0.0))
    digest = _digest(path)
    target = read_animation(path)
    assert _skinning_targets(Usd.Stage.Open(str(path))) == 1
    new = target.points[::-1] + np.array([0.0, 0.0, 0.3])      # any other motion
    layer = OverrideLayer(path, tmp_path / "out.usda")
    layer.set_metadata(target)
    layer.set_points(target, new)
    out = layer.save()
    stage = Usd.Stage.Open(out)
    assert _skinning_targets(stage) == 0                          # UsdSkel skins nothing now
    written = read_animation(out)
    assert written.rig is None
    assert_allclose(written.points, new, atol=1e-5)               # the composed points are the written ones
    assert validate(stage) == []
    # a bake of the composed output (USD's skinning of it) leaves the points as they are
    assert_allclose(read_animation(_baked(out, tmp_path / "baked.usdc")).points, new, atol=1e-5)
    # the SkelRoot's bounds hold the new points
    root = UsdGeom.Boundable(stage.GetPrimAtPath("/Rig"))
    for i, t in enumerate(written.time_codes):
        ext = np.asarray(root.GetExtentAttr().Get(t))
        local = new[i] - travel[i]
        assert (local >= ext[0] - 1e-5).all() and (local <= ext[1] + 1e-5).all()
    assert _digest(path) == digest                                # the input is untouched
    # the rig stays in the asset: a later layer can rebind by authoring skel:skeleton again
    mesh = stage.GetPrimAtPath("/Rig/Mesh")
    assert mesh.HasAPI(UsdSkel.BindingAPI) and UsdSkel.BindingAPI(mesh).GetJointIndicesPrimvar().HasValue()


def test_run_from_skinned_sample_equals_run_from_its_baked_cache(tmp_path):
    """The whole method from the rig and from USD's bake of it: the same points (issue 15)."""
    baked = _baked(SKINNED, tmp_path / "baked.usdc")
    outs = []
    for name, source in (("rig", SKINNED), ("baked", baked)):
        res = pipeline.retarget(str(source), None, str(tmp_path / f"{name}_camel.usdc"),
                                target_rest=str(SAMPLES / "camel_rest.usdc"),
                                source_rest=str(SAMPLES / "quadruped_rest.usdc"),
                                markers=str(SAMPLES / "quadruped_camel_markers.json"), progress=False)
        assert res.output and res.report["objective"]["success"]
        outs.append(res.points)
    assert_allclose(outs[0], outs[1], atol=1e-5)


def test_run_onto_skinned_target(tmp_path):
    """`run` onto the rigged quadruped: the output plays the retargeted points, not the gallop."""
    digest = _digest(SKINNED)
    out = tmp_path / "onto_rig.usda"
    res = pipeline.retarget(str(SAMPLES / "camel_gallop.usdc"), str(SKINNED), str(out), progress=False)
    assert res.output and res.report["objective"]["success"]
    stage = Usd.Stage.Open(str(out))
    assert _skinning_targets(stage) == 0 and validate(stage) == []
    written = read_animation(out, "/Quadruped/Mesh")
    assert written.rig is None
    assert_allclose(written.points, res.points, atol=1e-5)
    assert np.abs(res.points - read_animation(SKINNED).points).max() > 1e-3   # it did change the motion
    assert _digest(SKINNED) == digest


def test_transfer_onto_skinned_rest_is_not_skinned_again(tmp_path):
    """A transfer onto a rigged rest mesh writes a stage whose mesh is unbound: it shows the
    transferred points, not those points deformed by the rig's own animation."""
    outs = {}
    for name, rest in (("rig", SKINNED), ("plain", SAMPLES / "quadruped_rest.usdc")):
        outs[name] = tmp_path / f"{name}.usda"     # the same mesh in the same bind pose, rigged or not
        pipeline.transfer_stage(str(SAMPLES / "camel_gallop.usdc"), str(SAMPLES / "camel_rest.usdc"),
                                str(rest), str(outs[name]), progress=False)
    assert _skinning_targets(Usd.Stage.Open(str(outs["rig"]))) == 0
    written = read_animation(outs["rig"])
    assert written.rig is None and written.frame_count == 48
    assert_allclose(written.points, read_animation(outs["plain"]).points, atol=1e-5)


# ------------------------------------------------------------------ the shared horse as a rig

def test_horse_rig_reads_as_usd_skins_it_and_runs_onto_camel(tmp_path, shared_stages):
    """A skeleton fitted to the shared gallop (one rigid bone per segment of our segmentation),
    written as UsdSkel and read back, equals USD's skinning of it; then `run` onto the camel
    with the transfer shortcut."""
    from usd_retarget.geometry.rigid import vertex_labels_from_triangles
    from usd_retarget.segmentation.segment import segment

    horse = read_animation(shared_stages / "horse_gallop.usdc")
    seg = segment(horse.points[::4], horse.topology, k=14)
    labels = vertex_labels_from_triangles(horse.triangles, horse.topology.triangle_labels_from_faces(
        seg.face_labels), horse.vertex_count)
    rig = rigid_rig(tmp_path / "horse_rig.usdc", horse, labels, root="/Horse")
    read = read_animation(rig)
    assert read.rig is not None and read.rig.joints == 14 and read.frame_count == horse.frame_count
    assert_allclose(read.points, read_animation(_baked(rig, tmp_path / "baked.usdc")).points, atol=1e-5)
    # and it is the gallop, up to the rigid-bone approximation
    diag = float(np.linalg.norm(np.ptp(horse.points.reshape(-1, 3), axis=0)))
    assert np.sqrt(((read.points - horse.points) ** 2).sum(-1).mean()) <= 0.01 * diag
    res = pipeline.retarget(str(rig), None, str(tmp_path / "camel.usdc"),
                            target_rest=str(shared_stages / "camel_reference.usdc"),
                            source_rest=str(shared_stages / "horse_reference.usdc"),
                            markers=str(shared_stages / "horse_camel_markers.json"), progress=False,
                            options=pipeline.RetargetOptions(segments=14))
    r = res.report
    assert res.output and r["objective"]["success"]
    # the transfer (one constant offset) starts within 5 % of the goal's RMS; measured outside, the
    # run is no less physical than it (the report's own spline measure gives 3.9 % -> 4.9 % of the
    # goal: it and the outside measure differ on the ballistic term's flight frames)
    from physics_check import momentum_error

    assert r["momentum"]["before"]["total_relative"] <= 0.05
    baked = str(tmp_path / "baked.usdc")                             # the rig's motion as points (above)
    before = momentum_error(baked, str(tmp_path / "camel.target.usdc"), True)
    after = momentum_error(baked, str(tmp_path / "camel.usdc"), True)
    assert after["error_rms"] <= before["error_rms"], (before["error_rms"], after["error_rms"])
    assert r["deformation"]["max_edge_change"] <= 0.10


# ------------------------------------------------------------------ another client: Blender

BLENDER_PYTHON = os.environ.get("USD_RETARGET_BLENDER_PYTHON")


@pytest.mark.skipif(not BLENDER_PYTHON, reason="set USD_RETARGET_BLENDER_PYTHON to a Python with bpy")
def test_blender_plays_the_points_written_over_a_skinned_target(tmp_path):
    """Blender's USD importer, given our layer over the rigged quadruped, plays the written
    points (no armature left on the mesh); run by hand with a bpy install (see the README)."""
    out = tmp_path / "onto_rig.usda"
    res = pipeline.retarget(str(SAMPLES / "camel_gallop.usdc"), str(SKINNED), str(out), progress=False)
    played = tmp_path / "played.npz"
    script = pathlib.Path(__file__).with_name("clients") / "blender_points.py"
    subprocess.run([BLENDER_PYTHON, str(script), str(out), "Mesh", str(played)], check=True,
                   capture_output=True, timeout=600)
    data = np.load(played)
    assert list(data["modifiers"]) == ["MESH_SEQUENCE_CACHE"]
    y_up_to_z_up = np.stack([res.points[..., 0], -res.points[..., 2], res.points[..., 1]], axis=-1)
    assert_allclose(data["points"], y_up_to_z_up, atol=1e-5)

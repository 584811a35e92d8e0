"""Shared fixtures: synthetic USD stages built in code, and the path to ../shared/stages."""

from __future__ import annotations

import pathlib

import numpy as np
import pytest

import usd_retarget  # noqa: F401  (registers the schema before any stage opens)
from pxr import Gf, Usd, UsdGeom, Vt

SHARED = pathlib.Path(__file__).resolve().parents[1].parent / "shared" / "stages"
SAMPLES = pathlib.Path(__file__).resolve().parents[1] / "sample_stages"


@pytest.fixture
def shared_stages() -> pathlib.Path:
    if not SHARED.is_dir():
        pytest.skip("../shared/stages is absent")
    return SHARED


@pytest.fixture(scope="session")
def quadruped() -> pathlib.Path:
    """The sample source: the procedural quadruped gallop."""
    path = SAMPLES / "quadruped_gallop.usdc"
    if not path.exists():
        pytest.skip("sample stages not generated")
    return path


def box(center=(0.0, 0.0, 0.0), size=(1.0, 1.0, 1.0)):
    """A closed quad box: points (8, 3), counts (6,), indices (24,), outward winding."""
    c = np.asarray(center, float)
    h = np.asarray(size, float) / 2
    corners = np.array([[-1, -1, -1], [1, -1, -1], [1, 1, -1], [-1, 1, -1],
                        [-1, -1, 1], [1, -1, 1], [1, 1, 1], [-1, 1, 1]], float)
    pts = c + corners * h
    idx = np.array([0, 3, 2, 1, 4, 5, 6, 7, 0, 1, 5, 4, 1, 2, 6, 5, 2, 3, 7, 6, 3, 0, 4, 7])
    return pts, np.full(6, 4), idx


def write_mesh_stage(path, points, counts, indices, times=None, *, prim="/Root/Mesh",
                     parent_translate=None, tcps=24.0, time_range=True, static=False,
                     meters_per_unit=1.0, up_axis="Y", extra=None):
    """Write a stage with one mesh. points: (frames, V, 3) or (V, 3) when static."""
    stage = Usd.Stage.CreateNew(str(path))
    points = np.asarray(points, dtype=np.float64)
    UsdGeom.SetStageUpAxis(stage, up_axis)
    UsdGeom.SetStageMetersPerUnit(stage, meters_per_unit)
    stage.SetTimeCodesPerSecond(tcps)
    stage.SetFramesPerSecond(tcps)
    root_path = prim.rsplit("/", 1)[0] or "/"
    if root_path != "/":
        xf = UsdGeom.Xform.Define(stage, root_path)
        stage.SetDefaultPrim(xf.GetPrim())
    mesh = UsdGeom.Mesh.Define(stage, prim)
    mesh.GetFaceVertexCountsAttr().Set(Vt.IntArray([int(c) for c in counts]))
    mesh.GetFaceVertexIndicesAttr().Set(Vt.IntArray([int(i) for i in indices]))
    mesh.GetSubdivisionSchemeAttr().Set("none")
    if static:
        mesh.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(points.astype(np.float32)))
    else:
        times = np.arange(1, len(points) + 1, dtype=float) if times is None else np.asarray(times, float)
        for t, p in zip(times, points):
            mesh.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(p.astype(np.float32)), float(t))
        if time_range:
            stage.SetStartTimeCode(float(times[0]))
            stage.SetEndTimeCode(float(times[-1]))
        if parent_translate is not None:
            op = UsdGeom.Xform(stage.GetPrimAtPath(root_path)).AddTranslateOp()
            for t, d in zip(times, parent_translate):
                op.Set(Gf.Vec3d(*map(float, d)), float(t))
    if extra is not None:
        extra(stage, mesh)
    stage.GetRootLayer().Save()
    return pathlib.Path(path)


def hinged_boxes(frames=12, angle=np.pi / 3, rings=9):
    """A connected quad bar along X (0..2) hinged at x = 1: the far half swings about the Z axis.

    Returns points (frames, 4*rings, 3), counts, indices, and truth face labels (0 near half,
    1 far half, by face centre).
    """
    xs = np.linspace(0.0, 2.0, rings)
    corners = np.array([[0.0, 0.0], [0.5, 0.0], [0.5, 0.5], [0.0, 0.5]])   # (y, z) around the bar
    rest = np.array([[x, y, z] for x in xs for y, z in corners])
    quads = []
    for r in range(rings - 1):
        for k in range(4):
            a, b = 4 * r + k, 4 * r + (k + 1) % 4
            quads.append([a, b, b + 4, a + 4])
    quads.append([3, 2, 1, 0])
    last = 4 * (rings - 1)
    quads.append([last, last + 1, last + 2, last + 3])
    quads = np.array(quads)
    theta = angle * np.sin(np.linspace(0, 2 * np.pi, frames, endpoint=False))
    pts = np.broadcast_to(rest, (frames,) + rest.shape).copy()
    far = rest[:, 0] > 1.0 + 1e-9
    rel = rest[far] - [1.0, 0.0, 0.0]
    c, s = np.cos(theta)[:, None], np.sin(theta)[:, None]
    pts[:, far, 0] = 1.0 + c * rel[:, 0] - s * rel[:, 1]
    pts[:, far, 1] = s * rel[:, 0] + c * rel[:, 1]
    centre_x = rest[quads, 0].mean(axis=1)
    return pts, np.full(len(quads), 4), quads.reshape(-1), (centre_x > 1.0).astype(np.int64)


def separate_boxes(frames=12, angle=np.pi / 3):
    """Two separate closed boxes side by side along X, the second rotating about Z at x = 1.

    Returns points (frames, 16, 3), counts, indices, and the truth face labels (12,).
    """
    a, ca, ia = box((0.5, 0.25, 0.25), (1.0, 0.5, 0.5))
    b, cb, ib = box((1.5, 0.25, 0.25), (1.0, 0.5, 0.5))
    theta = angle * np.sin(np.linspace(0, 2 * np.pi, frames, endpoint=False))
    c, s = np.cos(theta), np.sin(theta)
    rel = b - [1.0, 0.0, 0.0]
    rot = np.stack([c[:, None] * rel[:, 0] - s[:, None] * rel[:, 1],
                    s[:, None] * rel[:, 0] + c[:, None] * rel[:, 1],
                    np.broadcast_to(rel[:, 2], (frames, 8))], axis=2) + [1.0, 0.0, 0.0]
    pts = np.concatenate([np.broadcast_to(a, (frames, 8, 3)), rot], axis=1)
    return pts, np.concatenate([ca, cb]), np.concatenate([ia, ib + 8]), np.repeat([0, 1], 6)


def horse_variant(path, anim, *, scale=1.0, roll: int = 0, travel=(0.0, 0.0, 0.0), tile: int = 1,
                  frames: int | None = None, prim: str = "/Variant/Mesh"):
    """A variant of an animation (the shared horse gallop) as a stage of its own.

    scale: a number or (3,) per-axis factors (a different build); roll: frames shifted (the
    phase); travel: a steady velocity added, stage units per second; tile: the cycle repeated
    (the first `cycle` frames — half the clip — played tile·2 times); frames: keep only the first
    frames (a clip that does not loop).
    """
    pts = np.asarray(anim.points, dtype=np.float64) * np.asarray(scale, dtype=np.float64)
    pts = np.roll(pts, roll, axis=0)
    if tile > 1:
        cycle = pts[: pts.shape[0] // 2]
        pts = np.concatenate([cycle] * (2 * tile), axis=0)
    if frames is not None:
        pts = pts[:frames]
    tcps = float(anim.time_codes_per_second)
    times = float(anim.time_codes[0]) + np.arange(pts.shape[0], dtype=np.float64)
    pts = pts + ((times - times[0]) / tcps)[:, None, None] * np.asarray(travel, np.float64)
    tri = anim.topology.triangles
    return write_mesh_stage(path, pts, np.full(len(tri), 3), tri.reshape(-1), times=times, prim=prim,
                            tcps=tcps, up_axis=anim.up_axis, meters_per_unit=anim.meters_per_unit)


def write_rig_stage(path, rest, counts, indices, joints, local, joint_indices, joint_weights, times=None, *,
                    root="/Rig", tcps=24.0, up_axis="Y", meters_per_unit=1.0, root_translate=None,
                    mesh_translate=None, bind=None, extra=None):
    """A UsdSkel character: SkelRoot `root`, Skeleton root/Skeleton animated by the SkelAnimation
    root/Anim, and the Mesh root/Mesh (points `rest`) bound to it.

    joints: joint paths; local: (frames, J, 4, 4) joint-local transforms, USD row-vector
    convention; bind: (J, 4, 4) world bind transforms (default identity, also the rest pose);
    joint_indices / joint_weights: (V, k) influences (vertex interpolation, elementSize k);
    root_translate: (frames, 3) an animated translate on the SkelRoot (moves skeleton and mesh);
    mesh_translate: (3,) a transform on the mesh itself, which UsdSkel ignores while it skins;
    extra(stage, mesh, skeleton, anim): edits before saving.
    """
    from pxr import UsdSkel

    local = np.asarray(local, dtype=np.float64)
    times = np.arange(1, len(local) + 1, dtype=float) if times is None else np.asarray(times, float)
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, up_axis)
    UsdGeom.SetStageMetersPerUnit(stage, meters_per_unit)
    stage.SetTimeCodesPerSecond(tcps)
    stage.SetFramesPerSecond(tcps)
    stage.SetStartTimeCode(float(times[0]))
    stage.SetEndTimeCode(float(times[-1]))
    skel_root = UsdSkel.Root.Define(stage, root)
    stage.SetDefaultPrim(skel_root.GetPrim())
    rest_f = np.asarray(rest, dtype=np.float32)
    skel_root.CreateExtentAttr(Vt.Vec3fArray.FromNumpy(np.stack([rest_f.min(0), rest_f.max(0)])))
    if root_translate is not None:
        op = skel_root.AddTranslateOp()
        for t, d in zip(times, root_translate):
            op.Set(Gf.Vec3d(*map(float, d)), float(t))
    n_joints = len(joints)
    bind = np.tile(np.eye(4), (n_joints, 1, 1)) if bind is None else np.asarray(bind, dtype=np.float64)
    skeleton = UsdSkel.Skeleton.Define(stage, f"{root}/Skeleton")
    skeleton.CreateJointsAttr(Vt.TokenArray(list(joints)))
    skeleton.CreateBindTransformsAttr(Vt.Matrix4dArray.FromNumpy(np.ascontiguousarray(bind)))
    skeleton.CreateRestTransformsAttr(Vt.Matrix4dArray.FromNumpy(np.ascontiguousarray(local[0])))
    anim = UsdSkel.Animation.Define(stage, f"{root}/Anim")
    anim.CreateJointsAttr(Vt.TokenArray(list(joints)))
    tr_attr, rot_attr, sc_attr = anim.CreateTranslationsAttr(), anim.CreateRotationsAttr(), anim.CreateScalesAttr()
    for t, m in zip(times, local):
        tr, rot, sc = UsdSkel.DecomposeTransforms(Vt.Matrix4dArray.FromNumpy(np.ascontiguousarray(m)))
        tr_attr.Set(tr, float(t))
        rot_attr.Set(rot, float(t))
        sc_attr.Set(sc, float(t))
    UsdSkel.BindingAPI.Apply(skeleton.GetPrim()).CreateAnimationSourceRel().SetTargets([anim.GetPath()])
    mesh = UsdGeom.Mesh.Define(stage, f"{root}/Mesh")
    mesh.GetFaceVertexCountsAttr().Set(Vt.IntArray([int(c) for c in counts]))
    mesh.GetFaceVertexIndicesAttr().Set(Vt.IntArray([int(i) for i in indices]))
    mesh.GetSubdivisionSchemeAttr().Set("none")
    mesh.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(np.asarray(rest, dtype=np.float32)))
    if mesh_translate is not None:
        mesh.AddTranslateOp().Set(Gf.Vec3d(*map(float, mesh_translate)))
    binding = UsdSkel.BindingAPI.Apply(mesh.GetPrim())
    binding.CreateSkeletonRel().SetTargets([skeleton.GetPath()])
    joint_indices = np.asarray(joint_indices, dtype=np.int32).reshape(len(rest), -1)
    k = joint_indices.shape[1]
    binding.CreateJointIndicesPrimvar(False, k).Set(Vt.IntArray.FromNumpy(joint_indices.reshape(-1)))
    binding.CreateJointWeightsPrimvar(False, k).Set(
        Vt.FloatArray.FromNumpy(np.asarray(joint_weights, dtype=np.float32).reshape(-1)))
    if extra is not None:
        extra(stage, mesh, skeleton, anim)
    stage.GetRootLayer().Save()
    return pathlib.Path(path)


def rigid_rig(path, anim, vertex_labels, root="/Rig"):
    """An animation re-expressed as a UsdSkel rig of rigid bones: one joint per label, its local
    transform per frame the least-squares rigid fit (Kabsch) of its vertices from the first frame;
    each vertex fully bound to its label's joint. The mesh's points are the first frame."""
    from usd_retarget.geometry.rigid import fit_groups

    points = np.asarray(anim.points, dtype=np.float64)
    labels = np.asarray(vertex_labels, dtype=np.int64)
    fits = fit_groups(points[0], points, labels)
    n_frames, n_joints = fits.rotations.shape[:2]
    local = np.tile(np.eye(4), (n_frames, n_joints, 1, 1))
    local[:, :, :3, :3] = np.swapaxes(fits.rotations, -1, -2)        # row vectors: p' = p R^T + t
    local[:, :, 3, :3] = fits.translations
    tri = anim.topology.triangles
    return write_rig_stage(path, points[0], np.full(len(tri), 3), tri.reshape(-1),
                           [f"bone_{j:02d}" for j in range(n_joints)], local, labels[:, None],
                           np.ones((len(labels), 1)), times=anim.time_codes, root=root,
                           tcps=anim.time_codes_per_second, up_axis=anim.up_axis,
                           meters_per_unit=anim.meters_per_unit)

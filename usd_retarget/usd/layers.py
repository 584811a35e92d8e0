"""What a run or a stage authors in its layer: segments, masses and COM curves, the retargeted points with both bodies' analyses, the articulated model's guide skeleton."""

from __future__ import annotations

import numpy as np

from . import schema
from ..geometry.mesh import MeshAnimation
from ..segmentation.partition import Segmentation
from ..models.base import Analysis


def write_segmentation(layer, anim: MeshAnimation, seg: Segmentation) -> list[str]:
    """Author seg under the animation's mesh in layer; returns the subset paths."""
    from ..usd.writing import write_segments

    return write_segments(layer.stage, anim.prim_path, seg.face_labels, seg.names,
                          adjacency=seg.adjacency, residuals=seg.segment_residuals)


def write_analysis(layer, analysis: Analysis, subset_paths, *, prefix: str = "",
                   weights=None, com_scope: str | None = None) -> None:
    """Author masses, COM/velocity/momentum curves and the usdview trajectories of an analysis."""
    from ..usd.writing import write_body_physics, write_com_curves, write_segment_physics

    anim, mass, curves = analysis.animation, analysis.mass, analysis.curves
    mpu = anim.meters_per_unit
    units = {"meters_per_unit": mpu, "kilograms_per_unit": anim.kilograms_per_unit}
    times = anim.time_codes
    if not prefix:
        write_body_physics(layer.stage, anim.prim_path, times, total_mass=mass.total_mass,
                           density=mass.density, volume=mass.exact_volume, voxel_volume=mass.voxel_volume,
                           voxel_size=mass.voxel_size, com=curves.body_com / mpu,
                           velocity=curves.body_velocity, momentum=curves.body_momentum, **units)
        write_segment_physics(layer.stage, subset_paths, times, masses=mass.masses, volumes=mass.volumes,
                              voxel_counts=mass.voxel_counts, density=mass.density,
                              principal_moments=mass.principal_moments,
                              principal_axes=mass.principal_axes, com=curves.com / mpu,
                              velocity=curves.velocity, acceleration=curves.acceleration,
                              momentum=curves.momentum, weights=weights, **units)
        write_com_curves(layer.stage, anim.prim_path, times, curves.com / mpu, curves.body_com / mpu,
                         periodic=curves.periodic, names=analysis.segmentation.names,
                         scope_name=com_scope)
    else:
        write_body_physics(layer.stage, anim.prim_path, times, total_mass=mass.total_mass,
                           density=mass.density, com=curves.body_com / mpu,
                           momentum=curves.body_momentum, prefix=prefix)
        write_segment_physics(layer.stage, subset_paths, times, com=curves.com / mpu,
                              momentum=curves.momentum, prefix=prefix)


SOURCE_ROOT = "RetargetSource"


def source_reference_path(source: MeshAnimation) -> tuple[str, str]:
    """Where the source appears in the output: (root prim, mesh path) under /RetargetSource."""
    parts = source.prim_path.strip("/").split("/")
    return f"/{SOURCE_ROOT}", "/" + "/".join([SOURCE_ROOT] + parts[1:])


def write_retarget_layer(layer, source: MeshAnimation, target: MeshAnimation, src: Analysis,
                         ini: Analysis, after, new_points: np.ndarray, target_to_source, problem,
                         P_goal, source_offset=None, points: bool = True) -> None:
    """The retargeted layer: new points, both bodies' segments and masses, COM and momentum
    curves before (retarget:initial*) and after, and the relationships target → source.

    The source stage is referenced at /RetargetSource (purpose guide, so hidden in usdview's
    default view) so that its segments can be authored and pointed at within the output. On a
    retimed timeline (motion.retime) the reference has source_offset, so that the source plays on
    it too, beside the analysis authored there. points False leaves the points to a rig
    (write_rig_layer).
    """
    from pxr import Sdf, UsdGeom

    from ..usd.writing import set_relationship, set_vec3d_samples

    stage = layer.stage
    if points:
        layer.set_points(target, new_points)
    tgt_paths = write_segmentation(layer, target, ini.segmentation)
    write_analysis(layer, Analysis(target, ini.segmentation, ini.mass, after), tgt_paths,
                   weights=problem.weights)
    write_analysis(layer, ini, tgt_paths, prefix="initial")
    set_vec3d_samples(schema.attribute(stage.GetPrimAtPath(target.prim_path), schema.GOAL_LINEAR_MOMENTUM),
                      target.time_codes, P_goal)

    root, src_mesh_path = source_reference_path(source)
    src_root_prim = source.prim_path.strip("/").split("/")[0]
    ref_prim = stage.DefinePrim(root)
    ref_prim.GetReferences().AddReference(Sdf.Reference(source.stage_path, Sdf.Path("/" + src_root_prim))
                                          if source_offset is None else
                                          Sdf.Reference(source.stage_path, Sdf.Path("/" + src_root_prim),
                                                        source_offset))
    UsdGeom.Imageable(ref_prim).CreatePurposeAttr(UsdGeom.Tokens.guide)
    src_view = MeshAnimation(**{**source.__dict__, "prim_path": src_mesh_path})
    src_paths = write_segmentation(layer, src_view, src.segmentation)
    write_analysis(layer, Analysis(src_view, src.segmentation, src.mass, src.curves), src_paths,
                   com_scope="SourceMesh_comCurves")
    for i, path in enumerate(tgt_paths):
        if int(target_to_source[i]) >= 0:        # a segment without a partner has no source segment
            set_relationship(stage, path, schema.SOURCE_SEGMENT, [src_paths[int(target_to_source[i])]])
    set_relationship(stage, target.prim_path, schema.SOURCE_BODY, [src_mesh_path])


def write_skeleton_layer(layer, target: MeshAnimation, seg: Segmentation, run,
                         path_after: np.ndarray, after_L: np.ndarray) -> str:
    """The articulated optimum as a guide UsdSkel skeleton beside the target mesh
    (writing.write_skeleton), one joint per segment in the tree's order, with RetargetSkeletonAPI:
    each joint's segment, limits and fit residual, and the angular momentum curves. Returns the
    Skeleton's path."""
    from pxr import Gf, Vt

    from ..usd.writing import set_vec3d_samples, write_skeleton

    p, res = run.problem, run.result
    skel = p.skeleton
    mpu = target.meters_per_unit
    order = skel.order
    at = np.empty((skel.segment_count, 3))
    at[skel.root] = p.pivot
    at[skel.joint_child] = skel.joints
    tokens = {}
    for s in order:
        tokens[s] = seg.names[s] if skel.parents[s] < 0 else f"{tokens[skel.parents[s]]}/{seg.names[s]}"
    place = np.empty(skel.segment_count, np.int64)
    place[order] = np.arange(order.size)
    parents = np.where(skel.parents[order] >= 0, place[np.maximum(skel.parents[order], 0)], -1)
    world = np.einsum("fsij,sj->fsi", res.rotations, at) + res.translations + path_after[:, None, :]
    prim = write_skeleton(layer.stage, target.prim_path, [tokens[s] for s in order], at[order] / mpu, parents,
                          res.rotations[:, order], world[:, order] / mpu, target.time_codes)
    prim.ApplyAPI(schema.SKELETON_API)
    lower = np.full((skel.segment_count, 3), -np.inf)
    upper = np.full((skel.segment_count, 3), np.inf)
    lower[skel.joint_child], upper[skel.joint_child] = p.joint_lower, p.joint_upper
    residual = np.zeros(skel.segment_count)
    residual[skel.joint_child] = skel.fit_residuals
    schema.attribute(prim, schema.JOINT_SEGMENTS).Set(Vt.TokenArray([seg.names[s] for s in order]))
    for name, values in ((schema.JOINT_LOWER_LIMITS, lower), (schema.JOINT_UPPER_LIMITS, upper)):
        schema.attribute(prim, name).Set(Vt.Vec3dArray([Gf.Vec3d(*map(float, v)) for v in values[order]]))
    schema.attribute(prim, schema.JOINT_FIT_RESIDUALS).Set(Vt.DoubleArray([float(r) for r in residual[order]]))
    bound = np.zeros(skel.segment_count)
    bound[skel.joint_child] = run.change_bounds
    schema.attribute(prim, schema.JOINT_CHANGE_BOUNDS).Set(Vt.DoubleArray([float(b) for b in bound[order]]))
    for name, values in ((schema.ANGULAR_MOMENTUM, after_L), (schema.INITIAL_ANGULAR_MOMENTUM, run.target_L),
                         (schema.GOAL_ANGULAR_MOMENTUM, run.source_L)):
        set_vec3d_samples(schema.attribute(prim, name), target.time_codes, values)
    return str(prim.GetPath())


def write_rig_layer(layer, target: MeshAnimation, seg: Segmentation, new_points: np.ndarray, blend,
                    parents: np.ndarray, order: np.ndarray) -> dict:
    """The written points (stage units, world) as a live UsdSkel rig over the target mesh
    (usd.rig: joints per segment, parents (S,) −1 at a root, in `order`; blend (V, S) sparse
    weights), with nothing per frame on the mesh. Returns the report's `rig` block. The target
    must not be skinned, and its mesh must have a parent whose transform does not move."""
    from pxr import Gf, Usd, UsdGeom, UsdSkel

    from ..errors import StageError
    from .rig import RIG_MAX, RIG_RMS, fit_rig, write_rig
    from .writing import _ancestors

    stage = layer.stage
    prim = stage.GetPrimAtPath(target.prim_path)
    parent = prim.GetParent()
    if target.rig is not None or UsdSkel.Root.Find(prim):
        raise StageError("--write rig of our own onto a mesh under a SkelRoot: a skinned target takes its own "
                         "rig (usd.rig.write_target_animation)", target.stage_path, target.prim_path)
    if not parent or parent.IsPseudoRoot():
        raise StageError("--write rig needs the mesh under a parent prim (it becomes the SkelRoot)",
                         target.stage_path, target.prim_path)
    if any(UsdGeom.Xformable(p).TransformMightBeTimeVarying() for p in _ancestors(parent) if UsdGeom.Xformable(p)):
        raise StageError("--write rig needs the mesh's parents to hold still (their transforms are time-sampled)",
                         target.stage_path, target.prim_path)
    cache = UsdGeom.XformCache()
    to_parent = np.linalg.inv(np.array(cache.GetLocalToWorldTransform(parent)))        # world -> skeleton space
    mesh_to_skel = np.array(cache.GetLocalToWorldTransform(prim)) @ to_parent          # row convention
    mesh = UsdGeom.Mesh(prim)
    default = mesh.GetPointsAttr().Get(Usd.TimeCode.Default())
    if default is None or len(default) != target.vertex_count:      # no rest points: the first frame's
        default = None
        first = np.linalg.inv(np.asarray(target.local_to_world[0]))
        bind_local = np.asarray(target.points[0], dtype=np.float64) @ first[:3, :3] + first[3, :3]
    else:
        bind_local = np.asarray(default, dtype=np.float64)
    bind = bind_local @ mesh_to_skel[:3, :3] + mesh_to_skel[3, :3]
    to_mesh = np.linalg.inv(mesh_to_skel)
    # the points in skeleton space, float32 as written (fit_rig reads them a block of frames at a
    # time in float64), and the box in the mesh's space that holds every frame, a block at a time
    skel_points = np.empty(np.shape(new_points), dtype=np.float32)
    low, high = np.full(3, np.inf), np.full(3, -np.inf)
    step = max(1, (1 << 22) // max(target.vertex_count, 1))
    for lo in range(0, skel_points.shape[0], step):                  # a loop over blocks of frames
        block = np.asarray(new_points[lo:lo + step], dtype=np.float64) @ to_parent[:3, :3] + to_parent[3, :3]
        skel_points[lo:lo + step] = block
        local = block.reshape(-1, 3) @ to_mesh[:3, :3] + to_mesh[3, :3]
        low, high = np.minimum(low, local.min(axis=0)), np.maximum(high, local.max(axis=0))
    fit = fit_rig(skel_points, bind, blend, mesh_to_skel[:3, :3].T)
    tokens = {}
    for s in order:
        tokens[s] = seg.names[s] if parents[s] < 0 else f"{tokens[parents[s]]}/{seg.names[s]}"
    path = write_rig(stage, target.prim_path, fit, [tokens[s] for s in order], parents, order, target.time_codes,
                     bind_local, Gf.Matrix4d(*mesh_to_skel.ravel().tolist()), np.stack([low, high]))
    return {"skeleton": path, "joints": int(len(order)), "influences": int(fit.indices.shape[1]),
            "blend_shapes": len(fit.shapes),
            "blend_shapes_by_segment": {seg.names[k]: int(n) for k, n in
                                        enumerate(np.bincount(fit.shape_segments[1:], minlength=seg.count)) if n},
            "bind": "the target's rest points" if default is not None
            else "the target's first frame", "rms_relative": fit.rms, "max_relative": fit.max,
            "frame_max_relative": [float(e) for e in fit.frame_max],
            "frame_rms_relative": [float(e) for e in fit.frame_rms], "bounds": {"rms": RIG_RMS, "max": RIG_MAX},
            "diagonal": fit.diagonal, "units": "of the bounding-box diagonal of the written points"}


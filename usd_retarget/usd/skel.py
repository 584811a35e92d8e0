"""UsdSkel input and output: read a skinned mesh's motion, and switch a binding off over it.

A rigged character's mesh holds only its bind pose; the motion is a ``SkelAnimation`` driving a
``Skeleton`` that the mesh is bound to (``UsdSkel.BindingAPI``). Reading evaluates it with
usd-core's own skinning, in memory and never baked into an input:

- per time code, ``UsdSkel.SkeletonQuery.ComputeSkinningTransforms``, the mesh's blend shapes
  (``UsdSkel.BlendShapeQuery``) when it has any, then ``UsdSkel.SkinningQuery.ComputeSkinnedPoints``;
- skinned points are in the skeleton's space (UsdSkel ignores the mesh's own transform), so
  the world points are those times the Skeleton prim's local-to-world.

Before any of that the binding is checked: a bound skeleton with joints and bind transforms,
joint names the skeleton has, influences of the right size with indices in range and weights
that are finite, non-negative and sum to 1 per point. Anything else is a StageError naming the
file and the prim.

A layer that overrides the points of a skinned mesh must also stop the skinning, or the old
animation would deform the new points a second time: :func:`unbind` authors an empty
``skel:skeleton`` target list on the mesh, the block UsdSkel documents for an inherited
binding. UsdSkel then gives the mesh no skinning target (``UsdSkel.Cache.ComputeSkelBindings``),
the validators accept it (removing ``SkelBindingAPI`` instead leaves its primvars behind, which
``usdSkelValidators:SkelBindingApiAppliedValidator`` reports), and the joint influences stay
in the asset for a later rebind.
"""

from __future__ import annotations

import numpy as np
from pxr import Gf, Usd, UsdGeom, UsdSkel, Vt

from ..errors import StageError
from ..geometry.mesh import Rig

#: largest |sum of a point's weights - 1| accepted (weights are stored as float32)
WEIGHT_SUM_TOLERANCE = 1e-3


def _stage_path(prim: Usd.Prim) -> str:
    layer = prim.GetStage().GetRootLayer()
    return layer.realPath or layer.identifier


def claims_binding(prim: Usd.Prim) -> bool:
    """Whether a prim asks to be skinned: SkelBindingAPI applied and a skeleton bound to it or
    to an ancestor (an empty skel:skeleton on the prim blocks an inherited one)."""
    if not prim.HasAPI(UsdSkel.BindingAPI):
        return False
    p = prim
    while p and not p.IsPseudoRoot():
        rel = p.GetRelationship(UsdSkel.Tokens.skelSkeleton)
        if rel and rel.HasAuthoredTargets():
            return bool(rel.GetTargets())
        p = p.GetParent()
    return False


def rig_of(mesh: UsdGeom.Mesh) -> Rig | None:
    """The rig skinning a mesh, checked, or None when the mesh is not bound to a skeleton.

    Raises StageError for bad skinning data: a skeleton that is missing or has no joints, joint
    names it does not have, influences of the wrong size, out-of-range indices, weights that do
    not sum to 1, or an animation source that is not a SkelAnimation. A mesh outside any SkelRoot
    is not skinned (USD skins only under a SkelRoot), so it gives None.
    """
    prim = mesh.GetPrim()
    if not claims_binding(prim) or not UsdSkel.Root.Find(prim):
        return None         # outside a SkelRoot USD skins nothing (UsdSkel.BakeSkinning leaves meshes so)
    path, name = _stage_path(prim), str(prim.GetPath())

    def bad(what):
        return StageError(what, path, name)

    binding = UsdSkel.BindingAPI(prim)
    skeleton = binding.GetInheritedSkeleton()
    if not skeleton:
        targets = [str(t) for t in binding.GetSkeletonRel().GetForwardedTargets()] if \
            binding.GetSkeletonRel() else []
        raise bad(f"skel:skeleton targets {', '.join(targets) or 'nothing'}, which is not a Skeleton")
    skel_path = str(skeleton.GetPath())
    root = UsdSkel.Root.Find(prim)
    skel_joints = [str(j) for j in (skeleton.GetJointsAttr().Get() or [])]
    if not skel_joints:
        raise bad(f"its Skeleton {skel_path} has no joints")
    bind = skeleton.GetBindTransformsAttr().Get()
    if bind is None or len(bind) != len(skel_joints):
        raise bad(f"its Skeleton {skel_path} has {0 if bind is None else len(bind)} bindTransforms "
                  f"for {len(skel_joints)} joints")
    mesh_joints = binding.GetJointsAttr().Get() if binding.GetJointsAttr() else None
    joint_order = skel_joints
    if mesh_joints:
        joint_order = [str(j) for j in mesh_joints]
        known = set(skel_joints)
        missing = [j for j in joint_order if j not in known]
        if missing:
            raise bad(f"skel:joints names joint {missing[0]!r}, which its Skeleton {skel_path} does not have"
                      + (f" ({len(missing)} such joints)" if len(missing) > 1 else ""))

    animation = None
    anim_source = UsdSkel.BindingAPI(skeleton.GetPrim()).GetAnimationSourceRel()
    if anim_source and anim_source.GetTargets():
        target = prim.GetStage().GetPrimAtPath(anim_source.GetTargets()[0])
        if not target or not UsdSkel.IsSkelAnimationPrim(target):
            raise bad(f"its Skeleton {skel_path} has skel:animationSource {anim_source.GetTargets()[0]}, "
                      "which is not a SkelAnimation")
        animation = str(target.GetPath())
        anim_joints = [str(j) for j in (UsdSkel.Animation(target).GetJointsAttr().Get() or [])]
        unknown = [j for j in anim_joints if j not in set(skel_joints)]
        if unknown:
            raise bad(f"its SkelAnimation {animation} animates joint {unknown[0]!r}, which the "
                      f"Skeleton {skel_path} does not have")

    n_points = len(mesh.GetPointsAttr().Get() or [])
    indices_pv, weights_pv = binding.GetJointIndicesPrimvar(), binding.GetJointWeightsPrimvar()
    has_indices = bool(indices_pv) and indices_pv.HasAuthoredValue()
    has_weights = bool(weights_pv) and weights_pv.HasAuthoredValue()
    blend_shapes = [str(b) for b in (binding.GetBlendShapesAttr().Get() or [])] \
        if binding.GetBlendShapesAttr() else []
    if has_indices != has_weights:
        raise bad("has primvars:skel:joint" + ("Indices" if has_indices else "Weights")
                  + " but no primvars:skel:joint" + ("Weights" if has_indices else "Indices"))
    influences, interpolation = 0, ""
    if has_indices:
        influences = int(indices_pv.GetElementSize())
        interpolation = str(indices_pv.GetInterpolation())
        if influences < 1 or int(weights_pv.GetElementSize()) != influences:
            raise bad(f"jointIndices has elementSize {influences} but jointWeights "
                      f"{int(weights_pv.GetElementSize())}")
        if interpolation not in (UsdGeom.Tokens.vertex, UsdGeom.Tokens.constant) or \
                str(weights_pv.GetInterpolation()) != interpolation:
            raise bad(f"joint influences have interpolation {interpolation!r} / "
                      f"{str(weights_pv.GetInterpolation())!r}; UsdSkel needs 'vertex' or 'constant' on both")
        idx = np.asarray(indices_pv.Get(), dtype=np.int64)
        w = np.asarray(weights_pv.Get(), dtype=np.float64)
        rows = n_points if interpolation == UsdGeom.Tokens.vertex else 1
        if idx.size != rows * influences or w.size != rows * influences:
            raise bad(f"joint influences hold {idx.size} indices and {w.size} weights; "
                      f"{rows} point(s) x {influences} influences = {rows * influences} expected")
        out = (idx < 0) | (idx >= len(joint_order))
        if out.any():
            i = int(np.flatnonzero(out)[0])
            raise bad(f"joint index {int(idx[i])} (point {i // influences}) is out of range for "
                      f"{len(joint_order)} joints")
        w = w.reshape(rows, influences)
        if not np.isfinite(w).all() or (w < 0).any():
            i = int(np.flatnonzero(~np.isfinite(w).all(axis=1) | (w < 0).any(axis=1))[0])
            raise bad(f"point {i} has a negative or non-finite joint weight")
        sums = w.sum(axis=1)
        off = np.abs(sums - 1.0) > WEIGHT_SUM_TOLERANCE
        if off.any():
            i = int(np.flatnonzero(off)[0])
            raise bad(f"joint weights of point {i} sum to {sums[i]:.6g}, not 1 "
                      f"({int(off.sum())} points; UsdSkel.NormalizeWeights fixes them)")
    elif not blend_shapes:
        raise bad(f"is bound to the Skeleton {skel_path} but has no joint influences "
                  "(primvars:skel:jointIndices/jointWeights) and no blend shapes")
    return Rig(skel_root=str(root.GetPath()), skeleton=skel_path, animation=animation,
               joints=len(joint_order), influences=influences, interpolation=interpolation,
               blend_shapes=tuple(blend_shapes))


def queries(mesh: UsdGeom.Mesh, rig: Rig):
    """UsdSkel's (skeleton query, skinning query) for a mesh, after rig_of has checked it: one
    UsdSkel.Cache population, to hand to sample_times and skinned_points."""
    stage = mesh.GetPrim().GetStage()
    cache = UsdSkel.Cache()
    root = UsdSkel.Root(stage.GetPrimAtPath(rig.skel_root))
    cache.Populate(root, Usd.PrimDefaultPredicate)
    for binding in cache.ComputeSkelBindings(root, Usd.PrimDefaultPredicate):
        for query in binding.GetSkinningTargets():
            if query.GetPrim() == mesh.GetPrim():
                return cache.GetSkelQuery(binding.GetSkeleton()), query
    raise StageError(f"UsdSkel does not skin it with the Skeleton {rig.skeleton} (see USD's warnings)",
                     _stage_path(mesh.GetPrim()), str(mesh.GetPath()))


def sample_times(mesh: UsdGeom.Mesh, rig: Rig, found=None) -> np.ndarray:
    """Every time at which the skinned points can change: the animation's joint transforms and
    blend-shape weights, the mesh's own points, and the skeleton's transforms (sorted, unique).
    found: queries(mesh, rig), when the caller has them already."""
    skel_query, _ = found or queries(mesh, rig)
    times = list(mesh.GetPointsAttr().GetTimeSamples())
    anim = skel_query.GetAnimQuery()
    if anim:
        times += list(anim.GetJointTransformTimeSamples()) + list(anim.GetBlendShapeWeightTimeSamples())
    p = skel_query.GetSkeleton().GetPrim()
    while p and not p.IsPseudoRoot():
        xf = UsdGeom.Xformable(p)
        if xf:
            times += list(xf.GetTimeSamples())
        p = p.GetParent()
    return np.unique(np.asarray(times, dtype=np.float64))


def skinned_points(mesh: UsdGeom.Mesh, rig: Rig, time_codes, out: np.ndarray | None = None,
                   found=None) -> np.ndarray:
    """World-space skinned points at each time code: (frames, V, 3) float64 (or into out).
    found: queries(mesh, rig), when the caller has them already."""
    skel_query, query = found or queries(mesh, rig)
    name, path = str(mesh.GetPath()), _stage_path(mesh.GetPrim())
    anim = skel_query.GetAnimQuery()
    shapes = None
    if query.HasBlendShapes() and anim:
        shapes = UsdSkel.BlendShapeQuery(UsdSkel.BindingAPI(mesh.GetPrim()))
        point_indices = shapes.ComputeBlendShapePointIndices()
        offsets = shapes.ComputeSubShapePointOffsets()
        mapper = query.GetBlendShapeMapper()
    points_attr = mesh.GetPointsAttr()
    skel_prim = skel_query.GetSkeleton().GetPrim()
    xf_cache = UsdGeom.XformCache()
    time_codes = np.asarray(time_codes, dtype=np.float64)
    if out is None:
        out = np.empty((len(time_codes), len(points_attr.Get(Usd.TimeCode(time_codes[0])) or []), 3))
    for i, t in enumerate(time_codes):
        time = Usd.TimeCode(float(t))
        points = points_attr.Get(time)
        if shapes is not None:
            weights = anim.ComputeBlendShapeWeights(time)
            if mapper and not mapper.IsIdentity():
                weights = mapper.Remap(Vt.FloatArray(weights), Vt.FloatArray(shapes.GetNumBlendShapes()))
            sub_weights, shape_idx, sub_idx = shapes.ComputeSubShapeWeights(Vt.FloatArray(weights))
            if not shapes.ComputeDeformedPoints(sub_weights, shape_idx, sub_idx, point_indices, offsets, points):
                raise StageError(f"UsdSkel could not apply the blend shapes at time {t:g}", path, name)
        xforms = skel_query.ComputeSkinningTransforms(time)
        if xforms is None or not query.ComputeSkinnedPoints(xforms, points, time):
            raise StageError(f"UsdSkel could not skin the points at time {t:g} (check the SkelAnimation's "
                             f"arrays and the Skeleton {rig.skeleton}'s restTransforms)", path, name)
        xf_cache.SetTime(time)
        m = np.array(xf_cache.GetLocalToWorldTransform(skel_prim))
        skinned = np.asarray(points)          # a float32 view of the Vt array, no copy
        if np.array_equal(m, np.eye(4)):
            out[i] = skinned
        else:                                 # into out directly: no (V, 3) float64 temporaries
            np.matmul(skinned, m[:3, :3], out=out[i])
            out[i] += m[3, :3]
    return out


def bind_pose(mesh: UsdGeom.Mesh, points: np.ndarray) -> np.ndarray:
    """A skinned mesh's authored points in the world space of its bind pose (geomBindTransform)."""
    attr = UsdSkel.BindingAPI(mesh.GetPrim()).GetGeomBindTransformAttr()
    value = attr.Get() if attr else None
    m = np.array(value if value is not None else Gf.Matrix4d(1.0))
    return np.asarray(points, dtype=np.float64) @ m[:3, :3] + m[3, :3]


def unbind(stage: Usd.Stage, prim_path: str) -> bool:
    """Switch a skinned mesh's binding off in the stage's edit target; True when it was bound.

    Authors an explicit empty ``skel:skeleton`` (the documented block of an inherited binding);
    the SkelBindingAPI and the joint influences stay, so a later layer can rebind."""
    prim = stage.GetPrimAtPath(prim_path)
    if not claims_binding(prim):
        return False
    UsdSkel.BindingAPI(prim).CreateSkeletonRel().SetTargets([])
    return True


def describe(rig: Rig) -> str:
    """One line for `inspect`."""
    what = [f"skeleton {rig.skeleton} ({rig.joints} joints)",
            f"animation {rig.animation}" if rig.animation else "no animation (rest pose)"]
    if rig.influences:
        what.append(f"{rig.influences} influence{'s' if rig.influences != 1 else ''} per "
                    + ("point" if rig.interpolation == UsdGeom.Tokens.vertex else "mesh (rigid)"))
    if rig.blend_shapes:
        what.append(f"{len(rig.blend_shapes)} blend shape{'s' if len(rig.blend_shapes) != 1 else ''}")
    return "skinned by " + ", ".join(what)

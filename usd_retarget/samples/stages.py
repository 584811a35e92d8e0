"""Generate the sample stages: a procedural quadruped galloping (and walking on planted feet) and a camel-like target.

Writing them (the point-cache and bind-pose stages, the UsdSkel rig, the markers JSON), generate(),
the cache folder of an installed package (ensure) and the command line (main, whose --help
description is the line above).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys

import numpy as np

from pxr import Gf, Sdf, Usd, UsdGeom, UsdPhysics, Vt

from ..usd import schema
from .body import BONE_INDEX, BONES, PARENT, camel, quadruped
from .gallop import CYCLE_FRAMES, FPS, FRAMES, TIME_CODES, Built, bone_matrices, build, check, skin
from .walk import SPEED, walk_matrices


GENERATOR = "usd-retarget sample_stages/generate.py"
GENERATOR_VERSION = "1.0"
SEED = 0  # recorded for provenance; the generator uses no random numbers


# ---------------------------------------------------------------- USD


def _new_stage(animated: bool) -> Usd.Stage:
    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    UsdPhysics.SetStageKilogramsPerUnit(stage, 1.0)
    stage.SetTimeCodesPerSecond(FPS)
    stage.SetFramesPerSecond(FPS)
    if animated:
        stage.SetStartTimeCode(float(TIME_CODES[0]))
        stage.SetEndTimeCode(float(TIME_CODES[-1]))
    return stage


def _extent(p: np.ndarray) -> Vt.Vec3fArray:
    return Vt.Vec3fArray.FromNumpy(np.stack([p.min(axis=0), p.max(axis=0)]).astype(np.float32))


def _define_mesh(stage: Usd.Stage, path: str, built: Built, animated: bool) -> UsdGeom.Mesh:
    """The character's mesh: faces, points (the gallop when animated, else the bind pose),
    ground-truth subsets and markers."""
    mesh = UsdGeom.Mesh.Define(stage, path)
    tri = built.triangles
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(tri), 3, dtype=np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(tri.reshape(-1).astype(np.int32)))
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    mesh.CreateOrientationAttr(UsdGeom.Tokens.rightHanded)
    mesh.CreateDisplayColorAttr(Vt.Vec3fArray([Gf.Vec3f(*built.character.color)]))
    points_attr, extent_attr = mesh.CreatePointsAttr(), mesh.CreateExtentAttr()
    if animated:
        for t, p in zip(TIME_CODES, built.animation):
            points_attr.Set(Vt.Vec3fArray.FromNumpy(p.astype(np.float32)), Usd.TimeCode(t))
            extent_attr.Set(_extent(p), Usd.TimeCode(t))
    else:
        points_attr.Set(Vt.Vec3fArray.FromNumpy(built.rest.astype(np.float32)))
        extent_attr.Set(_extent(built.rest))

    for j, bone in enumerate(BONES):
        UsdGeom.Subset.CreateGeomSubset(
            mesh, bone, UsdGeom.Tokens.face,
            Vt.IntArray.FromNumpy(np.flatnonzero(built.parts == j).astype(np.int32)),
            schema.GROUND_TRUTH_FAMILY)
    UsdGeom.Subset.SetFamilyType(mesh, schema.GROUND_TRUTH_FAMILY, UsdGeom.Tokens.partition)

    prim = mesh.GetPrim()
    prim.CreateAttribute(schema.MARKER_INDICES, Sdf.ValueTypeNames.IntArray, custom=False).Set(
        Vt.IntArray.FromNumpy(built.marker_indices.astype(np.int32)))
    prim.CreateAttribute(schema.MARKER_NAMES, Sdf.ValueTypeNames.TokenArray, custom=False).Set(
        Vt.TokenArray(built.marker_names))
    return mesh


def _export(stage: Usd.Stage, path: pathlib.Path, description: str) -> None:
    stage.GetRootLayer().customLayerData = {
        "generator": GENERATOR, "generatorVersion": GENERATOR_VERSION, "seed": SEED,
        "description": description,
    }
    path = pathlib.Path(path)
    tmp = path.with_name(path.stem + ".tmp" + path.suffix)
    if not stage.GetRootLayer().Export(str(tmp)):
        raise RuntimeError(f"could not write {path}")
    tmp.replace(path)


def write_stage(path: pathlib.Path, built: Built, animated: bool, description: str) -> None:
    """Write one character as a binary USD stage (Xform /Name, Mesh /Name/Mesh)."""
    stage = _new_stage(animated)
    root = UsdGeom.Xform.Define(stage, f"/{built.character.name}")
    stage.SetDefaultPrim(root.GetPrim())
    _define_mesh(stage, f"/{built.character.name}/Mesh", built, animated)
    _export(stage, path, description)


def joint_paths() -> list[str]:
    """UsdSkel joint paths of the bones, in BONES order (parents first): body, body/neck, ..."""
    paths = {}
    for bone in BONES:
        paths[bone] = bone if PARENT[bone] is None else f"{paths[PARENT[bone]]}/{bone}"
    return [paths[b] for b in BONES]


def skeleton_transforms(built: Built) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The gallop as a UsdSkel skeleton, row-vector matrices as USD stores them.

    A joint sits at its bone's pivot with the world axes in the bind pose: bind (12, 4, 4) is a
    translation to the pivot, rest (12, 4, 4) the same in the parent's frame, and the animated
    local transforms (frames, 12, 4, 4) are J_parent^-1 J_j with J_j = M_j T(pivot_j), M_j the
    bone's skinning matrix. UsdSkel's skinning J_j bind_j^-1 then equals M_j, so skinning the
    bind-pose mesh with these joints gives exactly the point-cache gallop.
    """
    pivots = np.array([built.character.pivots[b] for b in BONES], dtype=np.float64)
    bind = np.tile(np.eye(4), (len(BONES), 1, 1))
    bind[:, 3, :3] = pivots
    parent = np.array([-1 if PARENT[b] is None else BONE_INDEX[PARENT[b]] for b in BONES])
    rest = bind.copy()
    rest[parent >= 0, 3, :3] -= pivots[parent[parent >= 0]]
    world = bone_matrices(built.character, TIME_CODES) @ np.transpose(bind, (0, 2, 1))  # column vectors
    local = world.copy()
    child = parent >= 0
    local[:, child] = np.linalg.solve(world[:, parent[child]], world[:, child])
    return bind, rest, np.transpose(local, (0, 1, 3, 2))


def influences(weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The nonzero skinning weights as UsdSkel influences: (v, k) joint indices and weights,
    k the largest count on any vertex, padded with weight 0 on joint 0."""
    k = int((weights > 0).sum(axis=1).max())
    order = np.argsort(-weights, axis=1, kind="stable")[:, :k]
    w = np.take_along_axis(weights, order, axis=1)
    order[w == 0] = 0
    return order.astype(np.int32), w.astype(np.float32)


def write_skinned_stage(path: pathlib.Path, built: Built, description: str) -> None:
    """Write a character as a UsdSkel rig: SkelRoot /Name, Skeleton /Name/Skeleton driven by the
    SkelAnimation /Name/Gallop, and the bind-pose Mesh /Name/Mesh bound to it."""
    from pxr import UsdSkel

    stage = _new_stage(True)
    name = built.character.name
    root = UsdSkel.Root.Define(stage, f"/{name}")
    stage.SetDefaultPrim(root.GetPrim())
    bind, rest, local = skeleton_transforms(built)
    joints = Vt.TokenArray(joint_paths())

    skeleton = UsdSkel.Skeleton.Define(stage, f"/{name}/Skeleton")
    skeleton.CreateJointsAttr(joints)
    skeleton.CreateJointNamesAttr(Vt.TokenArray(list(BONES)))
    skeleton.CreateBindTransformsAttr(Vt.Matrix4dArray.FromNumpy(bind))
    skeleton.CreateRestTransformsAttr(Vt.Matrix4dArray.FromNumpy(rest))

    anim = UsdSkel.Animation.Define(stage, f"/{name}/Gallop")
    anim.CreateJointsAttr(joints)
    translations, rotations, scales = (anim.CreateTranslationsAttr(), anim.CreateRotationsAttr(),
                                       anim.CreateScalesAttr())
    for t, m in zip(TIME_CODES, local):
        tr, rot, sc = UsdSkel.DecomposeTransforms(Vt.Matrix4dArray.FromNumpy(np.ascontiguousarray(m)))
        # rounded to 1e-7 (about float32's step at 1): the decomposition's last bits (1e-17 where a
        # component is 0) differ between NumPy/BLAS builds, and the file must not
        translations.Set(Vt.Vec3fArray.FromNumpy(np.round(np.asarray(tr, np.float64), 7).astype(np.float32)),
                         Usd.TimeCode(t))
        rotations.Set(Vt.QuatfArray.FromNumpy(np.round(np.asarray(rot, np.float64), 7).astype(np.float32)),
                      Usd.TimeCode(t))
        scales.Set(sc, Usd.TimeCode(t))
    UsdSkel.BindingAPI.Apply(skeleton.GetPrim()).CreateAnimationSourceRel().SetTargets([anim.GetPath()])

    mesh = _define_mesh(stage, f"/{name}/Mesh", built, animated=False)
    binding = UsdSkel.BindingAPI.Apply(mesh.GetPrim())
    binding.CreateSkeletonRel().SetTargets([skeleton.GetPath()])
    indices, weights = influences(built.weights)
    k = indices.shape[1]
    binding.CreateJointIndicesPrimvar(False, k).Set(Vt.IntArray.FromNumpy(indices.reshape(-1)))
    binding.CreateJointWeightsPrimvar(False, k).Set(Vt.FloatArray.FromNumpy(weights.reshape(-1)))
    binding.CreateGeomBindTransformAttr(Gf.Matrix4d(1.0))
    extent = root.CreateExtentAttr()
    for t, p in zip(TIME_CODES, built.animation):
        extent.Set(_extent(p), Usd.TimeCode(t))
    _export(stage, path, description)


# ---------------------------------------------------------------- generating, the cache, the command line


def generate(out: pathlib.Path) -> dict:
    """Build both characters and write every sample file into out; returns {name: Built}."""
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    source, target = build(quadruped()), build(camel())
    for b in (source, target):
        check(b)
    if source.marker_names != target.marker_names:
        raise RuntimeError("marker lists differ between the characters")
    gait = (f"a looping transverse gallop, {FRAMES} frames at {FPS:g} fps "
            f"({CYCLE_FRAMES}-frame stride played twice), linear-blend skinning of 12 bones")
    write_stage(out / "quadruped_gallop.usdc", source, True,
                f"Procedural quadruped source: {gait}. groundTruthParts: the bone each face follows.")
    write_stage(out / "quadruped_rest.usdc", source, False,
                "Procedural quadruped source in its bind pose (the rest mesh of quadruped_gallop).")
    write_stage(out / "camel_rest.usdc", target, False,
                "Camel-like target (longer neck and legs, heavier body, a hump) in its bind pose; "
                "a different mesh from the quadruped.")
    write_skinned_stage(out / "quadruped_skinned.usdc", source,
                        f"Procedural quadruped as a UsdSkel rig: {gait}, as a SkelAnimation of a "
                        "12-joint Skeleton skinning the bind-pose mesh (the same gallop as "
                        "quadruped_gallop.usdc, which is its point cache).")
    walking = dataclasses.replace(source, animation=skin(source.rest, source.weights,
                                                         walk_matrices(source.character, TIME_CODES)))
    write_stage(out / "quadruped_walk.usdc", walking, True,
                f"Procedural quadruped walking on planted feet (the known-contact clip): {FRAMES} frames at "
                f"{FPS:g} fps, two {CYCLE_FRAMES}-frame strides travelling {SPEED:g} m/s along +Z; each foot's "
                "sole exactly still in its stance (two-link inverse kinematics of each leg).")
    write_stage(out / "camel_gallop.usdc", target, True,
                f"Camel-like target driven by the same gait through its own skeleton: {gait}. "
                "A ground truth for the target motion.")
    markers = {
        "description": ("Marker pairs [quadruped vertex, camel vertex], zero-based, between "
                        "quadruped_rest.usdc /Quadruped/Mesh and camel_rest.usdc /Camel/Mesh "
                        "(the same as retarget:markerIndices on the two meshes, paired by "
                        "retarget:markerNames). Made by sample_stages/generate.py."),
        "names": source.marker_names,
        "pairs": np.stack([source.marker_indices, target.marker_indices], axis=1).tolist(),
    }
    tmp = out / "quadruped_camel_markers.json.tmp"
    tmp.write_text(json.dumps(markers, indent=1) + "\n", encoding="utf-8")
    tmp.replace(out / "quadruped_camel_markers.json")
    return {"quadruped": source, "camel": target}


#: the files generate() writes
FILES = ("quadruped_gallop.usdc", "quadruped_rest.usdc", "quadruped_skinned.usdc", "quadruped_walk.usdc",
         "camel_rest.usdc", "camel_gallop.usdc", "quadruped_camel_markers.json")


def cache_folder() -> pathlib.Path:
    """Where an installed package keeps its generated samples: $USD_RETARGET_CACHE, else
    $XDG_CACHE_HOME/usd-retarget, else ~/.cache/usd-retarget; one folder per generator version."""
    import os

    root = os.environ.get("USD_RETARGET_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache"), "usd-retarget")
    return pathlib.Path(root) / f"samples-{GENERATOR_VERSION}"


def ensure(folder: pathlib.Path | None = None, say=None) -> pathlib.Path:
    """The sample stages in folder (default cache_folder()), generated there when any is missing.

    Generation writes into a temporary sibling folder that is renamed into place, so a crash
    leaves no half-made set; a concurrent run that finished first wins."""
    import shutil
    import tempfile

    folder = pathlib.Path(folder) if folder is not None else cache_folder()
    if all((folder / name).exists() for name in FILES):
        return folder
    if say:
        say(f"generating the sample stages into {folder} (once)")
    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = pathlib.Path(tempfile.mkdtemp(prefix=folder.name + ".", dir=folder.parent))
    try:
        generate(tmp)
        if folder.exists():
            shutil.rmtree(folder)
        tmp.rename(folder)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return folder


def main(argv=None, default_out: pathlib.Path | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=pathlib.Path, default=default_out or cache_folder(),
                        help="output folder (default: the script's folder, or the cache)")
    args = parser.parse_args(argv)
    built = generate(args.out)
    for name, b in built.items():
        print(f"{name}: {len(b.rest)} vertices, {len(b.triangles)} triangles, "
              f"{len(b.marker_indices)} markers -> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

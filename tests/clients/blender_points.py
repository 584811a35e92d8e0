"""Run with a Python that has Blender's `bpy` (pip install bpy): import a USD layer with Blender's
own importer and save what it plays.

    python blender_points.py LAYER OBJECT OUT.npz

OUT.npz holds `points` (frames, V, 3), the evaluated mesh of OBJECT in Blender's world space at
every frame of the scene, `modifiers`, the modifier types on it (an ARMATURE modifier would
mean Blender still skins the mesh), and `frame_range`, the scene's first and last frame. tests/test_skinning.py compares them with the written layer.
"""

import sys

import bpy
import numpy as np


def main(layer: str, name: str, out: str) -> None:
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.wm.usd_import(filepath=layer)
    scene = bpy.context.scene
    obj = bpy.data.objects[name]
    frames = []
    for frame in range(scene.frame_start, scene.frame_end + 1):
        scene.frame_set(frame)
        evaluated = obj.evaluated_get(bpy.context.evaluated_depsgraph_get())
        mesh = evaluated.to_mesh()
        co = np.empty(len(mesh.vertices) * 3)
        mesh.vertices.foreach_get("co", co)
        m = np.array(evaluated.matrix_world)
        frames.append(co.reshape(-1, 3) @ m[:3, :3].T + m[:3, 3])
        evaluated.to_mesh_clear()
    np.savez(out, points=np.array(frames), modifiers=np.array([m.type for m in obj.modifiers]),
             frame_range=np.array([scene.frame_start, scene.frame_end]))


if __name__ == "__main__":
    main(*sys.argv[1:4])

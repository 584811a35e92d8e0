"""Generate the sample stages: a procedural quadruped galloping and a camel-like target.

``python sample_stages/generate.py [--out DIR]`` (default: that script's folder) writes the
checked-in copies; :func:`ensure` makes them in a cache folder for an installed package
(``usd-retarget demo`` outside a checkout). It writes

- ``quadruped_gallop.usdc``  /Quadruped/Mesh, 48 frames at 24 fps, a looping gallop;
- ``quadruped_rest.usdc``    the same mesh in its bind pose (untimed points);
- ``camel_rest.usdc``        /Camel/Mesh, a different mesh with camel proportions, bind pose;
- ``camel_gallop.usdc``      the camel driven by the same gait through its own skeleton;
- ``quadruped_walk.usdc``    the quadruped walking on planted feet (the known-contact clip, walk.py);
- ``quadruped_camel_markers.json``  marker pairs ``[[quadruped_vertex, camel_vertex], ...]``.

How a character is made, all from our own code and deterministic (no random numbers):

1. **Shape.** Each of the 12 bones (body, neck, head, tail, four upper and four lower legs) owns
   one or more tapered capsules. The body is the implicit surface where the log-sum-exp smooth
   minimum of the capsule distance fields is zero; it is extracted with a vectorised marching
   tetrahedra on a regular grid (a closed, manifold, outward-oriented triangle mesh by
   construction), its vertices Newton-projected onto the exact implicit surface, then decimated
   to a few thousand vertices with pymeshlab's quadric edge collapse (topology preserved) and
   evened out by a few umbrella-smoothing steps, each projected back onto the surface.
2. **Skinning.** Each vertex gets linear-blend-skinning weights from the capsule distances,
   ``w_b ∝ exp(-(d_b - min_b d_b) / tau)`` with a small ``tau``: mostly rigid per bone, with a
   narrow blend at the joints.
3. **Gait.** A transverse gallop, one 24-frame stride (1 s) played twice: the upper legs swing
   about their hip/shoulder, the lower legs fold during the swing, the body surges and pitches,
   neck, head and tail nod; the body is lifted per frame so that the lowest foot (a soft
   minimum over the four soles) is on the ground, which makes it bob. Frame 49 would equal
   frame 1, so the loop is seamless.
4. **Ground truth.** ``groundTruthParts``: a face GeomSubset partition, one subset per bone,
   each face assigned to the bone with the largest summed weight over its vertices.
5. **Markers.** 56 named landmarks placed by the same rule on both characters (a ray from a
   bone-axis point to where it leaves the body, then the vertex of that bone nearest to the
   exit point, one vertex per marker): four around the middle of every bone (left/right, or
   outer/inner on the legs, and the two sagittal sides), plus nose, tail tip, chest, rump and
   the four soles. They are stored as
   ``retarget:markerIndices`` / ``retarget:markerNames`` on each mesh and as JSON pairs.

Units: metres, kilograms (metersPerUnit = kilogramsPerUnit = 1), Y up, head toward +Z, the
character's left toward +X, the feet on y = 0 in the bind pose.
"""

from __future__ import annotations

from .body import (
    BONE_INDEX, BONES, LEGS, PARENT, RELAX_ITERATIONS, Capsule, Character, body_field, bone_distances,
    build_surface, camel, capsule_distances, grid_field, marching_tetrahedra, project_to_surface, quadruped, relax,
)
from .gallop import (
    CYCLE_FRAMES, FPS, FRAMES, LEG_PHASE, SAGITTAL_NAMES, SOLE_SOFTNESS, TIME_CODES, Built, bone_matrices, build,
    check, face_parts, forward_kinematics, gallop_angles, marker_rays, place_markers, skin, skin_weights,
)
from .stages import (
    FILES, GENERATOR, GENERATOR_VERSION, SEED, cache_folder, ensure, generate, influences, joint_paths, main,
    skeleton_transforms, write_skinned_stage, write_stage,
)

__all__ = [
    # body: the bones, the two characters, their bind-pose meshes
    "BONES", "BONE_INDEX", "PARENT", "LEGS", "RELAX_ITERATIONS", "Capsule", "Character", "quadruped", "camel",
    "capsule_distances", "bone_distances", "body_field", "project_to_surface", "marching_tetrahedra",
    "grid_field", "build_surface", "relax",
    # gallop: the clip, skinning, the gait, ground truth, markers, the built character
    "FRAMES", "FPS", "CYCLE_FRAMES", "TIME_CODES", "SOLE_SOFTNESS", "LEG_PHASE", "SAGITTAL_NAMES",
    "skin_weights", "gallop_angles", "bone_matrices", "forward_kinematics", "skin", "face_parts", "marker_rays", "place_markers",
    "Built", "build", "check",
    # stages: writing the stages, generate, the cache, the command line
    "GENERATOR", "GENERATOR_VERSION", "SEED", "write_stage", "joint_paths", "skeleton_transforms", "influences",
    "write_skinned_stage", "generate", "FILES", "cache_folder", "ensure", "main",
]

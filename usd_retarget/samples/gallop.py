"""The gallop and the rest of a built character: the clip's frames, skinning weights, the gait's bone transforms, ground-truth parts, markers; Built, build() and check()."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from ..geometry.mesh import boundary_and_nonmanifold_edges, signed_volume
from .body import BONE_INDEX, BONES, PARENT, Character, body_field, bone_distances, build_surface, project_to_surface


FRAMES = 48
FPS = 24.0
CYCLE_FRAMES = 24  # one stride; the 48 frames hold two
TIME_CODES = np.arange(1, FRAMES + 1, dtype=np.float64)
SOLE_SOFTNESS = 0.01  # m, soft minimum over the feet that sets the body height per frame
# gait phase of each leg in strides (transverse gallop: hind pair, then fore pair)
LEG_PHASE = {"hind_left": 0.0, "hind_right": 0.1, "front_left": 0.3, "front_right": 0.4}
# names of the two sides of the sagittal perpendicular cross(axis, +X), then its opposite
SAGITTAL_NAMES = {"body": ("top", "belly"), "neck": ("crest", "throat"), "head": ("forehead", "jaw"),
                  "tail": ("under", "top")}


# ---------------------------------------------------------------- skinning and gait


def skin_weights(vertices: np.ndarray, character: Character) -> np.ndarray:
    """Linear-blend-skinning weights, mostly rigid per bone: (v, 12) float64, rows sum to 1."""
    d = bone_distances(vertices, character)
    w = np.exp(-(d - d.min(axis=1, keepdims=True)) / character.tau)
    w[w < 1e-3] = 0.0
    return w / w.sum(axis=1, keepdims=True)


def _rotation(axis: int, angle: np.ndarray) -> np.ndarray:
    """Rotations about coordinate axis 0, 1 or 2: angle (f,) radians -> (f, 3, 3), column vectors."""
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    c, s = np.cos(angle), np.sin(angle)
    r = np.zeros(angle.shape + (3, 3))
    r[..., axis, axis] = 1.0
    r[..., i, i], r[..., i, j] = c, -s
    r[..., j, i], r[..., j, j] = s, c
    return r


def gallop_angles(time_codes: np.ndarray) -> dict:
    """Joint angles per frame, radians about +X (positive turns +Z toward +Y, i.e. a hanging
    limb swings back), and the body's surge along +Z in units of the gait scale (m).

    Returns {bone: (f,) angle, "surge": (f,), "sway": {bone: (yaw (f,), roll (f,))}}; "body"
    is the body's pitch. The sway is a smaller turn about +Y (yaw) and +Z (roll) of a few bones,
    so that the motion is not confined to the sagittal plane. One stride lasts CYCLE_FRAMES
    frames, so everything repeats exactly after it.
    """
    phase = 2.0 * np.pi * (time_codes - 1.0) / CYCLE_FRAMES
    out = {
        "body": 0.06 * np.sin(phase + 0.6),
        "neck": 0.16 * np.sin(phase - 0.9),
        "head": -0.2 * np.sin(phase - 0.4),
        "tail": 0.25 * np.sin(phase + 1.8),
        "surge": 0.03 * np.sin(phase - 0.5),
        "sway": {"body": (0.025 * np.sin(phase + 0.3), 0.03 * np.sin(phase - 1.0)),
                 "neck": (0.06 * np.sin(phase + 1.2), 0.0 * phase),
                 "head": (-0.04 * np.sin(phase + 0.7), 0.03 * np.sin(phase)),
                 "tail": (0.2 * np.sin(phase - 0.8), 0.0 * phase)},
    }
    for leg, offset in LEG_PHASE.items():
        p = phase - 2.0 * np.pi * offset
        front = leg.startswith("front")
        swing = 0.42 * np.sin(p)                   # > 0: the leg reaches forward; stance while it sweeps back
        # the lower leg folds back during the swing: a fore leg late (hoof tucked under the
        # raised forearm), a hind leg early (hoof picked up behind)
        fold = np.maximum(np.cos(p - (0.5 if front else -0.3)), 0.0) ** 3
        out[f"leg_{leg}_upper"] = -swing
        out[f"leg_{leg}_lower"] = (0.8 if front else 0.6) * fold
    return out


def bone_matrices(character: Character, time_codes: np.ndarray) -> np.ndarray:
    """World transforms of the bones per frame: (f, 12, 4, 4), column vectors (x' = M @ [x, 1]).

    Forward kinematics of the gallop angles about each bone's rest pivot; then the whole body
    is lifted per frame so that the lowest sole (a soft minimum over the four feet) is on y = 0:
    the vertical bob follows from the legs.
    """
    angles = gallop_angles(time_codes)
    n = len(time_codes)
    rotations = {}
    for bone in BONES:
        rot = _rotation(0, angles[bone])
        if bone in angles["sway"]:
            yaw, roll = angles["sway"][bone]
            rot = _rotation(2, roll) @ _rotation(1, yaw) @ rot
        rotations[bone] = rot
    surge = np.zeros((n, 3))
    surge[:, 2] = character.gait_scale * angles["surge"]
    world = forward_kinematics(character, rotations, surge)
    soles = []
    for c in character.capsules:
        if c.bone.endswith("_lower"):
            tip = world[:, BONE_INDEX[c.bone]] @ np.append(c.b, 1.0)
            soles.append(tip[:, 1] - c.rb)
    soles = np.stack(soles, axis=1)                                             # (f, 4)
    k = SOLE_SOFTNESS
    lowest = soles.min(axis=1)
    soft = lowest - k * np.log(np.exp(-(soles - lowest[:, None]) / k).sum(axis=1))
    world[:, :, 1, 3] -= soft[:, None]
    return world


def forward_kinematics(character: Character, rotations: dict, root_translation: np.ndarray) -> np.ndarray:
    """World transforms of the bones (f, 12, 4, 4), column vectors: each bone turns by its rotation
    (f, 3, 3) about its rest pivot, in its parent's frame (parents come first in BONES); the root
    also moves by root_translation (f, 3)."""
    n = root_translation.shape[0]
    world = np.zeros((n, len(BONES), 4, 4))
    for j, bone in enumerate(BONES):
        pivot = np.asarray(character.pivots[bone], dtype=np.float64)
        rot = rotations[bone]
        local = np.zeros((n, 4, 4))
        local[:, :3, :3] = rot
        local[:, :3, 3] = pivot - rot @ pivot
        local[:, 3, 3] = 1.0
        if PARENT[bone] is None:
            local[:, :3, 3] += root_translation
            world[:, j] = local
        else:
            world[:, j] = world[:, BONE_INDEX[PARENT[bone]]] @ local
    return world


def skin(vertices: np.ndarray, weights: np.ndarray, matrices: np.ndarray) -> np.ndarray:
    """Linear-blend skinning: vertices (v, 3), weights (v, 12), matrices (f, 12, 4, 4) -> (f, v, 3)."""
    blended = np.einsum("vb,fbij->fvij", weights, matrices[:, :, :3, :])   # (f, v, 3, 4)
    return np.einsum("fvij,vj->fvi", blended[..., :3], vertices) + blended[..., 3]


# ---------------------------------------------------------------- ground truth and markers


def face_parts(triangles: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Bone of each face: the largest summed weight over its vertices: (t,) int64."""
    return weights[triangles].sum(axis=1).argmax(axis=1).astype(np.int64)


def marker_rays(character: Character) -> list[tuple[str, str, np.ndarray, np.ndarray]]:
    """(name, bone, origin (3,), direction (3,)) of every landmark, the same list for any character."""
    main = {}
    for c in character.capsules:
        main.setdefault(c.bone, c)
    rays = []
    x_axis = np.array([1.0, 0.0, 0.0])
    for bone in BONES:
        c = main[bone]
        a, b = np.asarray(c.a, dtype=np.float64), np.asarray(c.b, dtype=np.float64)
        axis = (b - a) / np.linalg.norm(b - a)
        mid = (a + b) / 2
        sag = np.cross(axis, x_axis)
        sag /= np.linalg.norm(sag)
        first, second = SAGITTAL_NAMES.get(bone, ("front", "back"))
        if bone.startswith("leg_"):  # the sides of a leg: away from and toward the midline
            out = x_axis if "_left_" in bone else -x_axis
            rays += [(f"{bone}_outer", bone, mid, out), (f"{bone}_inner", bone, mid, -out)]
        else:
            rays += [(f"{bone}_left", bone, mid, x_axis), (f"{bone}_right", bone, mid, -x_axis)]
        rays += [(f"{bone}_{first}", bone, mid, sag), (f"{bone}_{second}", bone, mid, -sag)]
        if bone == "head":
            rays.append(("nose", bone, b, axis))
        elif bone == "tail":
            rays.append(("tail_tip", bone, b, axis))
        elif bone == "body":
            rays += [("chest", bone, b, axis), ("rump", bone, a, -axis)]
        elif bone.endswith("_lower"):
            rays.append((bone.replace("_lower", "_sole"), bone, b, axis))
    return rays


def place_markers(vertices: np.ndarray, triangles: np.ndarray, parts: np.ndarray,
                  character: Character) -> tuple[list[str], np.ndarray]:
    """Marker names and distinct vertex indices (m,) int64.

    Each ray is marched to where it first leaves the implicit body; the markers then take the
    vertices of their bones nearest to those exit points, one vertex per marker (an
    assignment, so two markers never share a vertex).
    """
    rays = marker_rays(character)
    origin = np.array([r[2] for r in rays])
    direction = np.array([r[3] for r in rays])
    s = np.arange(0.0, 0.6, 0.002)                                               # (s,) metres
    samples = origin[:, None, :] + s[None, :, None] * direction[:, None, :]     # (m, s, 3)
    f, _ = body_field(samples.reshape(-1, 3), character)
    outside = f.reshape(len(rays), len(s)) > 0
    first = np.argmax(outside, axis=1)                                          # first sample outside
    exit_point = origin + s[first][:, None] * direction
    exit_point = project_to_surface(exit_point, character)
    vertex_bone = np.full(len(vertices), -1)
    vertex_bone[triangles.reshape(-1)] = np.repeat(parts, 3)  # a vertex takes one of its faces' parts
    cost = np.linalg.norm(exit_point[:, None, :] - vertices[None], axis=2)       # (m, v)
    bone = np.array([BONE_INDEX[r[1]] for r in rays])
    cost[vertex_bone[None, :] != bone[:, None]] = 1e3
    rows, cols = linear_sum_assignment(cost)
    indices = np.empty(len(rays), dtype=np.int64)
    indices[rows] = cols
    return [r[0] for r in rays], indices


# ---------------------------------------------------------------- the whole character


@dataclass(frozen=True)
class Built:
    """A generated character: bind pose, topology, animation, ground truth and markers."""

    character: Character
    rest: np.ndarray          # (v, 3) float64
    triangles: np.ndarray     # (t, 3) int64
    weights: np.ndarray       # (v, 12) float64
    animation: np.ndarray     # (48, v, 3) float64
    parts: np.ndarray         # (t,) int64 bone per face
    marker_names: list
    marker_indices: np.ndarray


def build(character: Character) -> Built:
    """Make one character from its description."""
    rest, triangles = build_surface(character)
    weights = skin_weights(rest, character)
    animation = skin(rest, weights, bone_matrices(character, TIME_CODES))
    parts = face_parts(triangles, weights)
    names, indices = place_markers(rest, triangles, parts, character)
    return Built(character, rest, triangles, weights, animation, parts, names, indices)


def check(built: Built) -> None:
    """Fail loudly when a generated mesh is not closed, manifold and outward (volume > 0)."""
    boundary, nonmanifold = boundary_and_nonmanifold_edges(built.triangles)
    name = built.character.name
    if len(boundary) or len(nonmanifold):
        raise RuntimeError(f"{name}: {len(boundary)} boundary, {len(nonmanifold)} non-manifold edges")
    if signed_volume(built.rest, built.triangles) <= 0:
        raise RuntimeError(f"{name}: mesh is not outward oriented")
    if len(set(built.marker_indices.tolist())) != len(built.marker_indices):
        raise RuntimeError(f"{name}: two markers landed on one vertex")
    if len(np.unique(built.parts)) != len(BONES):
        raise RuntimeError(f"{name}: a bone owns no faces")

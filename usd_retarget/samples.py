"""Generate the sample stages: a procedural quadruped galloping and a camel-like target.

``python sample_stages/generate.py [--out DIR]`` (default: that script's folder) writes the
checked-in copies; :func:`ensure` makes them in a cache folder for an installed package
(``usd-retarget demo`` outside a checkout). It writes

- ``quadruped_gallop.usdc``  /Quadruped/Mesh, 48 frames at 24 fps, a looping gallop;
- ``quadruped_rest.usdc``    the same mesh in its bind pose (untimed points);
- ``camel_rest.usdc``        /Camel/Mesh, a different mesh with camel proportions, bind pose;
- ``camel_gallop.usdc``      the camel driven by the same gait through its own skeleton;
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

import argparse
import json
import pathlib
import sys
from dataclasses import dataclass

import numpy as np
import pymeshlab
import scipy.sparse as sp
from scipy.optimize import linear_sum_assignment

from pxr import Gf, Sdf, Usd, UsdGeom, UsdPhysics, Vt

from .usd import schema
from .geometry.mesh import boundary_and_nonmanifold_edges, signed_volume  # noqa: E402

GENERATOR = "usd-retarget sample_stages/generate.py"
GENERATOR_VERSION = "1.0"
SEED = 0  # recorded for provenance; the generator uses no random numbers
FRAMES = 48
FPS = 24.0
CYCLE_FRAMES = 24  # one stride; the 48 frames hold two
TIME_CODES = np.arange(1, FRAMES + 1, dtype=np.float64)

BONES = (
    "body", "neck", "head", "tail",
    "leg_front_left_upper", "leg_front_left_lower",
    "leg_front_right_upper", "leg_front_right_lower",
    "leg_hind_left_upper", "leg_hind_left_lower",
    "leg_hind_right_upper", "leg_hind_right_lower",
)
BONE_INDEX = {name: i for i, name in enumerate(BONES)}
PARENT = {"body": None, "neck": "body", "head": "neck", "tail": "body"}
for _side in ("front_left", "front_right", "hind_left", "hind_right"):
    PARENT[f"leg_{_side}_upper"] = "body"
    PARENT[f"leg_{_side}_lower"] = f"leg_{_side}_upper"
# names of the two sides of the sagittal perpendicular cross(axis, +X), then its opposite
SAGITTAL_NAMES = {"body": ("top", "belly"), "neck": ("crest", "throat"), "head": ("forehead", "jaw"),
                  "tail": ("under", "top")}
LEGS = ("front_left", "front_right", "hind_left", "hind_right")
RELAX_ITERATIONS = 6  # smoothing steps that even out the decimated triangles
SOLE_SOFTNESS = 0.01  # m, soft minimum over the feet that sets the body height per frame
# gait phase of each leg in strides (transverse gallop: hind pair, then fore pair)
LEG_PHASE = {"hind_left": 0.0, "hind_right": 0.1, "front_left": 0.3, "front_right": 0.4}


@dataclass(frozen=True)
class Capsule:
    """A tapered capsule owned by a bone: axis a -> b (3,), radii ra at a and rb at b (m)."""

    bone: str
    a: tuple
    b: tuple
    ra: float
    rb: float


@dataclass(frozen=True)
class Character:
    """Everything that makes one character: shape, skeleton pivots and mesh resolution."""

    name: str            # root prim name, e.g. "Quadruped"
    capsules: tuple      # Capsule, the first one of each bone is its main axis
    pivots: dict         # bone -> (3,) rest position of the joint the bone rotates about
    blend: float         # smooth-minimum width k of the implicit union (m)
    tau: float           # skinning blend width (m)
    grid: float          # marching-tetrahedra cell size (m)
    faces: int           # target triangle count after decimation
    gait_scale: float    # scales the body surge with the size of the character
    color: tuple         # displayColor


def _legs(hip_x, front_z, hind_z, hip_y, knee_y, foot_y, r_hip, r_knee, r_foot, hind_dz=0.0):
    caps, piv = [], {}
    for side in LEGS:
        x = hip_x if "left" in side else -hip_x
        z = front_z if "front" in side else hind_z
        dz = 0.0 if "front" in side else hind_dz
        hip, knee, foot = (x, hip_y, z), (x, knee_y, z + dz), (x, foot_y, z)
        caps.append(Capsule(f"leg_{side}_upper", hip, knee, r_hip, r_knee))
        caps.append(Capsule(f"leg_{side}_lower", knee, foot, r_knee * 0.85, r_foot))
        piv[f"leg_{side}_upper"], piv[f"leg_{side}_lower"] = hip, knee
    return caps, piv


def quadruped() -> Character:
    """A pony-like quadruped about 1.5 m long (tail tip to nose), withers ~0.95 m."""
    legs, leg_piv = _legs(hip_x=0.095, front_z=0.33, hind_z=-0.33, hip_y=0.70, knee_y=0.36,
                          foot_y=0.032, r_hip=0.065, r_knee=0.042, r_foot=0.032, hind_dz=-0.05)
    caps = (
        Capsule("body", (0.0, 0.76, -0.36), (0.0, 0.79, 0.33), 0.165, 0.175),
        Capsule("neck", (0.0, 0.86, 0.38), (0.0, 1.13, 0.60), 0.085, 0.06),
        Capsule("head", (0.0, 1.15, 0.62), (0.0, 1.03, 0.86), 0.07, 0.045),
        Capsule("tail", (0.0, 0.86, -0.50), (0.0, 0.58, -0.62), 0.035, 0.018),
    ) + tuple(legs)
    piv = {"body": (0.0, 0.78, 0.0), "neck": (0.0, 0.86, 0.38), "head": (0.0, 1.14, 0.61),
           "tail": (0.0, 0.86, -0.48), **leg_piv}
    return Character("Quadruped", caps, piv, blend=0.012, tau=0.004, grid=0.022, faces=4800,
                     gait_scale=1.0, color=(0.55, 0.38, 0.24))


def camel() -> Character:
    """A camel-like target: longer legs and neck, heavier body with a hump, short tail."""
    legs, leg_piv = _legs(hip_x=0.13, front_z=0.47, hind_z=-0.47, hip_y=1.18, knee_y=0.62,
                          foot_y=0.04, r_hip=0.085, r_knee=0.05, r_foot=0.04, hind_dz=-0.06)
    caps = (
        Capsule("body", (0.0, 1.24, -0.45), (0.0, 1.27, 0.42), 0.235, 0.245),
        Capsule("body", (0.0, 1.39, -0.18), (0.0, 1.41, 0.04), 0.22, 0.19),  # the hump
        Capsule("neck", (0.0, 1.30, 0.55), (0.0, 1.72, 1.12), 0.11, 0.07),
        Capsule("head", (0.0, 1.76, 1.14), (0.0, 1.66, 1.45), 0.085, 0.05),
        Capsule("tail", (0.0, 1.30, -0.66), (0.0, 1.02, -0.76), 0.035, 0.02),
    ) + tuple(legs)
    piv = {"body": (0.0, 1.26, 0.0), "neck": (0.0, 1.30, 0.55), "head": (0.0, 1.74, 1.13),
           "tail": (0.0, 1.30, -0.64), **leg_piv}
    return Character("Camel", caps, piv, blend=0.025, tau=0.005, grid=0.027, faces=5800,
                     gait_scale=1.6, color=(0.78, 0.64, 0.42))


# ---------------------------------------------------------------- implicit shape

def capsule_distances(points: np.ndarray, capsules) -> np.ndarray:
    """Signed distance-like field of each capsule: points (n, 3) -> (n, capsules) float64."""
    a = np.array([c.a for c in capsules], dtype=np.float64)          # (c, 3)
    b = np.array([c.b for c in capsules], dtype=np.float64)
    ra = np.array([c.ra for c in capsules])
    rb = np.array([c.rb for c in capsules])
    ab = b - a
    length2 = np.einsum("ci,ci->c", ab, ab)
    ap = points[:, None, :] - a[None]                                  # (n, c, 3)
    t = np.clip(np.einsum("nci,ci->nc", ap, ab) / length2, 0.0, 1.0)
    closest = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(points[:, None, :] - closest, axis=2) - (ra + t * (rb - ra))


def bone_distances(points: np.ndarray, character: Character) -> np.ndarray:
    """Distance field of each bone (the minimum over its capsules): (n, 12) float64."""
    d = capsule_distances(points, character.capsules)
    owner = np.array([BONE_INDEX[c.bone] for c in character.capsules])
    out = np.full((len(points), len(BONES)), np.inf)
    for j in range(len(BONES)):
        out[:, j] = d[:, owner == j].min(axis=1)
    return out


def body_field(points: np.ndarray, character: Character) -> tuple[np.ndarray, np.ndarray]:
    """The implicit body at points (n, 3): log-sum-exp smooth minimum of the capsule fields
    (< 0 inside) as (n,), and its gradient (n, 3) (the radius taper's term left out)."""
    a = np.array([c.a for c in character.capsules], dtype=np.float64)
    ab = np.array([c.b for c in character.capsules], dtype=np.float64) - a
    t = np.clip(np.einsum("nci,ci->nc", points[:, None, :] - a[None], ab) / (ab * ab).sum(axis=1), 0, 1)
    offset = points[:, None, :] - (a[None] + t[..., None] * ab[None])          # (n, c, 3)
    dist = np.linalg.norm(offset, axis=2)
    ra = np.array([c.ra for c in character.capsules])
    rb = np.array([c.rb for c in character.capsules])
    d = dist - (ra + t * (rb - ra))
    k = character.blend
    m = d.min(axis=1, keepdims=True)
    e = np.exp(-(d - m) / k)
    field = m[:, 0] - k * np.log(e.sum(axis=1))
    share = e / e.sum(axis=1, keepdims=True)
    grad = np.einsum("nc,nci->ni", share / np.maximum(dist, 1e-12), offset)
    return field, grad


def project_to_surface(points: np.ndarray, character: Character, steps: int = 3) -> np.ndarray:
    """Newton steps moving points (n, 3) onto the zero level set of the implicit body."""
    p = np.array(points, dtype=np.float64)
    for _ in range(steps):
        f, g = body_field(p, character)
        p -= (f / np.maximum((g * g).sum(axis=1), 1e-12))[:, None] * g
    return p


# Kuhn split of the unit cube into 6 tetrahedra around the diagonal 0-7 (corner id = x + 2y + 4z);
# neighbouring cubes agree on their face diagonals, so the tetrahedra form a conforming mesh.
_KUHN = np.array([[0, 1, 3, 7], [0, 2, 3, 7], [0, 2, 6, 7], [0, 4, 6, 7], [0, 4, 5, 7], [0, 1, 5, 7]])
_CORNER = np.array([[(c >> 0) & 1, (c >> 1) & 1, (c >> 2) & 1] for c in range(8)], dtype=np.float64)
_TET_EDGES = ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))


def _tet_table() -> np.ndarray:
    """(6 tet types, 16 inside masks, 2 triangles, 3) local edge ids, outward oriented; -1 = none."""
    table = np.full((6, 16, 2, 3), -1, dtype=np.int64)
    edge_id = {e: i for i, e in enumerate(_TET_EDGES)}
    edge_id.update({(j, i): k for (i, j), k in list(edge_id.items())})
    for t in range(6):
        x = _CORNER[_KUHN[t]]
        for mask in range(1, 15):
            inside = [v for v in range(4) if mask >> v & 1]
            outside = [v for v in range(4) if not mask >> v & 1]
            if len(inside) == 1 or len(outside) == 1:
                lone = inside[0] if len(inside) == 1 else outside[0]
                rest = outside if len(inside) == 1 else inside
                polys = [[edge_id[(lone, r)] for r in rest]]
            else:
                i, j = inside
                k, l_ = outside
                quad = [edge_id[(i, k)], edge_id[(i, l_)], edge_id[(j, l_)], edge_id[(j, k)]]
                polys = [[quad[0], quad[1], quad[2]], [quad[0], quad[2], quad[3]]]
            into = x[outside].mean(axis=0) - x[inside].mean(axis=0)  # inside -> outside
            for n, tri in enumerate(polys):
                mid = np.array([(x[_TET_EDGES[e][0]] + x[_TET_EDGES[e][1]]) / 2 for e in tri])
                normal = np.cross(mid[1] - mid[0], mid[2] - mid[0])
                table[t, mask, n] = tri if normal @ into > 0 else tri[::-1]
    return table


_TABLE = _tet_table()


def marching_tetrahedra(field: np.ndarray, origin: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero level set of a grid field (< 0 inside) as a closed triangle mesh, normals outward.

    field: (nx, ny, nz) float64 values at origin + h * (i, j, k); the field must be positive on
    the grid's border. Returns vertices (v, 3) float64 and triangles (t, 3) int64; vertices on
    the same grid edge are shared, so the mesh is closed and manifold.
    """
    f = np.where(field == 0.0, 1e-12, field)
    nx, ny, nz = f.shape
    inside = f < 0
    cube = np.stack([inside[dx:nx - 1 + dx, dy:ny - 1 + dy, dz:nz - 1 + dz]
                     for dz in (0, 1) for dy in (0, 1) for dx in (0, 1)], axis=-1)  # corner order
    active = np.argwhere(cube.any(axis=-1) & ~cube.all(axis=-1))                    # (a, 3)
    corner_ijk = active[:, None, :] + _CORNER.astype(np.int64)[None]                 # (a, 8, 3)
    corner_id = np.ravel_multi_index(corner_ijk.reshape(-1, 3).T, f.shape).reshape(-1, 8)
    tet_vid = corner_id[:, _KUHN]                                                     # (a, 6, 4)
    tet_in = inside.reshape(-1)[tet_vid]
    mask = (tet_in * (1 << np.arange(4))).sum(axis=-1)                                # (a, 6)
    tris = _TABLE[np.arange(6)[None, :], mask]                                        # (a, 6, 2, 3)
    tet_index = np.broadcast_to(np.arange(tet_vid.shape[0] * 6).reshape(-1, 6, 1, 1), tris.shape)
    keep = tris[..., 0] >= 0
    local_edges = tris[keep]                                                          # (T, 3)
    owner = tet_index[..., 0][keep]
    edges = np.array(_TET_EDGES)
    flat_vid = tet_vid.reshape(-1, 4)
    va = flat_vid[owner[:, None], edges[local_edges, 0]]                              # (T, 3)
    vb = flat_vid[owner[:, None], edges[local_edges, 1]]
    lo, hi = np.minimum(va, vb), np.maximum(va, vb)
    key = lo * f.size + hi
    unique_key, tri = np.unique(key.reshape(-1), return_inverse=True)
    lo_u, hi_u = unique_key // f.size, unique_key % f.size
    flat = f.reshape(-1)
    s = flat[lo_u] / (flat[lo_u] - flat[hi_u])
    pos = lambda v: origin + h * np.stack(np.unravel_index(v, f.shape), axis=1)  # noqa: E731
    vertices = pos(lo_u) + s[:, None] * (pos(hi_u) - pos(lo_u))
    return vertices, tri.reshape(-1, 3).astype(np.int64)


def grid_field(character: Character, h: float) -> tuple[np.ndarray, np.ndarray]:
    """The implicit body sampled on a regular grid: (field (nx, ny, nz), origin (3,)).

    Each capsule is evaluated only inside its own box (capsule plus a margin of many blend
    widths); the log-sum-exp terms it would add farther out are below exp(-margin / k).
    """
    caps = character.capsules
    k = character.blend
    margin = max(12.0 * k, 3.0 * h)
    ends = np.array([c.a for c in caps] + [c.b for c in caps])
    radius = max(max(c.ra, c.rb) for c in caps)
    lo = ends.min(axis=0) - radius - margin
    shape = np.ceil((ends.max(axis=0) + radius + margin - lo) / h).astype(int) + 1
    total = np.zeros(shape)
    for c in caps:
        a, b = np.asarray(c.a), np.asarray(c.b)
        r = max(c.ra, c.rb) + margin
        i0 = np.maximum(np.floor((np.minimum(a, b) - r - lo) / h).astype(int), 0)
        i1 = np.minimum(np.ceil((np.maximum(a, b) + r - lo) / h).astype(int) + 1, shape)
        axes = [lo[i] + h * np.arange(i0[i], i1[i]) for i in range(3)]
        pts = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
        d = capsule_distances(pts.reshape(-1, 3), (c,)).reshape(pts.shape[:3])
        total[i0[0]:i1[0], i0[1]:i1[1], i0[2]:i1[2]] += np.exp(-np.minimum(d, margin) / k)
    floor = np.exp(-margin / k)
    field = -k * np.log(np.maximum(total, floor))
    return field, lo


def build_surface(character: Character) -> tuple[np.ndarray, np.ndarray]:
    """Closed manifold triangle mesh of the character's bind pose: vertices (v, 3), triangles (t, 3)."""
    field, origin = grid_field(character, character.grid)
    vertices, triangles = marching_tetrahedra(field, origin, character.grid)
    vertices = project_to_surface(vertices, character)  # exact shape despite a coarse grid

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=vertices, face_matrix=triangles.astype(np.int32)))
    ms.meshing_decimation_quadric_edge_collapse(targetfacenum=character.faces, preservetopology=True,
                                                preservenormal=True, qualitythr=0.6,
                                                optimalplacement=True, planarquadric=True)
    ms.meshing_remove_unreferenced_vertices()
    mesh = ms.current_mesh()
    vertices = np.asarray(mesh.vertex_matrix(), dtype=np.float64)
    triangles = np.asarray(mesh.face_matrix(), dtype=np.int64)
    return relax(vertices, triangles, character), triangles


def relax(vertices: np.ndarray, triangles: np.ndarray, character: Character,
          iterations: int = RELAX_ITERATIONS) -> np.ndarray:
    """Even out the triangles: damped umbrella smoothing, each step projected back onto the body."""
    edges = np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]])
    n = len(vertices)
    adj = sp.csr_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
    adj = ((adj + adj.T) > 0).astype(np.float64)
    mean = sp.diags(1.0 / np.asarray(adj.sum(axis=1)).ravel()) @ adj
    p = vertices
    for _ in range(iterations):
        p = project_to_surface(p + 0.5 * (mean @ p - p), character, steps=2)
    return p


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
    world = np.zeros((n, len(BONES), 4, 4))
    for j, bone in enumerate(BONES):  # parents come first in BONES
        pivot = np.asarray(character.pivots[bone], dtype=np.float64)
        local = np.zeros((n, 4, 4))
        rot = _rotation(0, angles[bone])
        if bone in angles["sway"]:
            yaw, roll = angles["sway"][bone]
            rot = _rotation(2, roll) @ _rotation(1, yaw) @ rot
        local[:, :3, :3] = rot
        local[:, :3, 3] = pivot - rot @ pivot
        local[:, 3, 3] = 1.0
        if PARENT[bone] is None:
            local[:, 2, 3] += character.gait_scale * angles["surge"]
            world[:, j] = local
        else:
            world[:, j] = world[:, BONE_INDEX[PARENT[bone]]] @ local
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
        translations.Set(tr, Usd.TimeCode(t))
        rotations.Set(rot, Usd.TimeCode(t))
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
FILES = ("quadruped_gallop.usdc", "quadruped_rest.usdc", "quadruped_skinned.usdc", "camel_rest.usdc",
         "camel_gallop.usdc", "quadruped_camel_markers.json")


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

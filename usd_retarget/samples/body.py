"""The sample characters' bodies: the bones, the quadruped and the camel as tapered capsules, and their closed bind-pose meshes (implicit surface, marching tetrahedra, decimation)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pymeshlab
import scipy.sparse as sp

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
LEGS = ("front_left", "front_right", "hind_left", "hind_right")
RELAX_ITERATIONS = 6  # smoothing steps that even out the decimated triangles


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

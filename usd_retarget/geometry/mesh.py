"""Mesh data the pipeline passes around: topology, animations and rest meshes as NumPy arrays.

Nothing here imports ``pxr``; the reading module fills these containers from USD.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp


@dataclass(frozen=True)
class Topology:
    """Authored faces plus their fan triangulation.

    face_vertex_counts: (faces,) int64, authored ``faceVertexCounts``
    face_vertex_indices: (sum(counts),) int64, authored ``faceVertexIndices``
    triangles: (triangles, 3) int64 vertex indices, fan-triangulated faces
    triangle_face: (triangles,) int64, the authored face each triangle came from
    vertex_count: number of points
    """

    face_vertex_counts: np.ndarray
    face_vertex_indices: np.ndarray
    triangles: np.ndarray
    triangle_face: np.ndarray
    vertex_count: int

    @property
    def face_count(self) -> int:
        return int(self.face_vertex_counts.shape[0])

    @property
    def triangle_count(self) -> int:
        return int(self.triangles.shape[0])

    @classmethod
    def from_faces(cls, counts, indices, vertex_count: int) -> "Topology":
        counts = np.asarray(counts, dtype=np.int64).reshape(-1)
        indices = np.asarray(indices, dtype=np.int64).reshape(-1)
        triangles, triangle_face = fan_triangulate(counts, indices)
        return cls(counts, indices, triangles, triangle_face, int(vertex_count))

    @classmethod
    def from_triangles(cls, triangles, vertex_count: int) -> "Topology":
        triangles = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
        counts = np.full(len(triangles), 3, dtype=np.int64)
        return cls(counts, triangles.reshape(-1).copy(), triangles,
                   np.arange(len(triangles), dtype=np.int64), int(vertex_count))

    def same_as(self, other: "Topology") -> bool:
        """True when both have the same vertex count and the same authored faces."""
        return (self.vertex_count == other.vertex_count
                and np.array_equal(self.face_vertex_counts, other.face_vertex_counts)
                and np.array_equal(self.face_vertex_indices, other.face_vertex_indices))

    def face_labels_from_triangles(self, triangle_labels: np.ndarray) -> np.ndarray:
        """Majority label over each authored face's triangles: (faces,) int64."""
        triangle_labels = np.asarray(triangle_labels, dtype=np.int64)
        n_labels = int(triangle_labels.max()) + 1 if triangle_labels.size else 0
        votes = sp.coo_matrix((np.ones(self.triangle_count), (self.triangle_face, triangle_labels)),
                              shape=(self.face_count, max(n_labels, 1))).toarray()
        return votes.argmax(axis=1).astype(np.int64)

    def triangle_labels_from_faces(self, face_labels: np.ndarray) -> np.ndarray:
        """Spread per-face labels onto the triangulation: (triangles,) int64."""
        return np.asarray(face_labels, dtype=np.int64)[self.triangle_face]


@dataclass(frozen=True)
class Rig:
    """The UsdSkel binding that deforms a mesh (paths are prim paths in its stage)."""

    skel_root: str
    skeleton: str
    animation: str | None     # the Skeleton's skel:animationSource, None: the rest pose
    joints: int               # joints the influences index (the mesh's skel:joints, else the skeleton's)
    influences: int           # per point (elementSize); 0 when only blend shapes deform it
    interpolation: str        # "vertex", or "constant" for a rigidly bound mesh
    blend_shapes: tuple = ()

    def as_dict(self) -> dict:
        return {"skel_root": self.skel_root, "skeleton": self.skeleton, "animation": self.animation,
                "joints": self.joints, "influences": self.influences,
                "interpolation": self.interpolation, "blend_shapes": list(self.blend_shapes)}


@dataclass(frozen=True)
class MeshAnimation:
    """A deforming mesh read from a stage.

    points: (frames, vertices, 3) float32 or float64, world space, stage units (the reader keeps
        float32, as stored, where that is exact or within its tolerance: reading.read_animation;
        every measure reads it a block of frames at a time in float64)
    time_codes: (frames,) float64 USD time codes
    seconds: (frames,) float64, time_codes / timeCodesPerSecond
    local_to_world: (frames, 4, 4) float64, USD row-vector convention (p_world = [p,1] @ M)
    """

    points: np.ndarray
    time_codes: np.ndarray
    seconds: np.ndarray
    topology: Topology
    local_to_world: np.ndarray
    meters_per_unit: float = 1.0
    kilograms_per_unit: float = 1.0
    up_axis: str = "Y"
    time_codes_per_second: float = 24.0
    prim_path: str = "/Mesh"
    stage_path: str = ""
    subset_families: tuple = field(default_factory=tuple)
    rig: Rig | None = None    # set when UsdSkel skinning made the points

    @property
    def frame_count(self) -> int:
        return int(self.points.shape[0])

    @property
    def vertex_count(self) -> int:
        return int(self.points.shape[1])

    @property
    def triangles(self) -> np.ndarray:
        return self.topology.triangles

    @property
    def points_m(self) -> np.ndarray:
        """Points in metres: (frames, vertices, 3), read-only. At metersPerUnit 1 this is a view of
        `points` in their dtype (no copy of the clip), else a new float64 array (float32 cannot
        hold stored values times metersPerUnit exactly)."""
        out = (self.points.view() if self.meters_per_unit == 1.0
               else np.multiply(self.points, self.meters_per_unit, dtype=np.float64))
        out.flags.writeable = False
        return out

    def frame_m(self, index: int) -> np.ndarray:
        """One frame's points in metres: (vertices, 3) float64, a new array."""
        return np.asarray(self.points[index], dtype=np.float64) * self.meters_per_unit

    @property
    def up_index(self) -> int:
        return {"X": 0, "Y": 1, "Z": 2}[self.up_axis]


@dataclass(frozen=True)
class RestMesh:
    """A static mesh (the rest pose of a character).

    points: (vertices, 3) float64, world space, stage units
    """

    points: np.ndarray
    topology: Topology
    meters_per_unit: float = 1.0
    kilograms_per_unit: float = 1.0
    up_axis: str = "Y"
    prim_path: str = "/Mesh"
    stage_path: str = ""

    @property
    def vertex_count(self) -> int:
        return int(self.points.shape[0])

    @property
    def triangles(self) -> np.ndarray:
        return self.topology.triangles


def lowest(points: np.ndarray, up: int) -> np.ndarray:
    """Each frame's lowest coordinate along axis `up`: (F,) float64 from (F, V, 3) points of any
    float dtype (the min is exact in the points' own dtype; the result is widened)."""
    return np.asarray(points)[:, :, up].min(axis=1).astype(np.float64)


def highest(points: np.ndarray, up: int) -> np.ndarray:
    """Each frame's highest coordinate along axis `up`: (F,) float64 (see lowest)."""
    return np.asarray(points)[:, :, up].max(axis=1).astype(np.float64)


def body_height_m(anim: "MeshAnimation") -> float:
    """The body's height in metres: its extent along the up axis, averaged over the frames (a
    property of the body, not of the pose the clip starts in)."""
    return height_m(anim.points, anim.up_index, anim.meters_per_unit)


def height_m(points: np.ndarray, up: int, meters_per_unit: float = 1.0) -> float:
    """body_height_m of points (F, V, 3) in stage units: the mean over frames of their extent
    along axis `up`, in metres."""
    return float((highest(points, up) - lowest(points, up)).mean()) * meters_per_unit


def fan_triangulate(counts: np.ndarray, indices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Fan-triangulate polygons without a Python loop over faces.

    counts: (faces,) int, indices: (sum(counts),) int
    Returns triangles (sum(counts - 2), 3) int64 and triangle_face (same length,) int64.
    """
    counts = np.asarray(counts, dtype=np.int64)
    indices = np.asarray(indices, dtype=np.int64)
    if counts.size and indices.size == 3 * counts.size and (counts == 3).all():   # already triangles
        return indices.reshape(-1, 3).copy(), np.arange(counts.size, dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]) if counts.size else counts
    n_tri = np.maximum(counts - 2, 0)
    triangle_face = np.repeat(np.arange(counts.size, dtype=np.int64), n_tri)
    # k-th triangle of a face: (v0, v_{k+1}, v_{k+2})
    first = np.repeat(starts, n_tri)
    k = np.arange(triangle_face.size, dtype=np.int64) - np.repeat(np.cumsum(n_tri) - n_tri, n_tri)
    triangles = np.stack([indices[first], indices[first + k + 1], indices[first + k + 2]], axis=1)
    return triangles, triangle_face


def unique_edges(triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Undirected edges of a triangle mesh.

    Returns edges (edges, 2) int64 sorted per row, and edge_of_half (triangles*3,) mapping
    each directed half-edge (tri t, corner k: tri[k] -> tri[(k+1)%3]) to its edge row.
    """
    tri = np.asarray(triangles, dtype=np.int64)
    half = np.stack([tri, np.roll(tri, -1, axis=1)], axis=2).reshape(-1, 2)
    lo, hi = half.min(axis=1), half.max(axis=1)
    # one int64 per edge, lo · base + hi, orders as the rows (lo, hi) do: np.unique over it gives
    # np.unique(axis=0)'s edges and inverse, 8x faster (no sort of void rows) on 269 488 triangles
    base = int(hi.max()) + 1 if hi.size else 1
    code, inverse = np.unique(lo * base + hi, return_inverse=True)
    return np.stack([code // base, code % base], axis=1), inverse.reshape(-1)


def triangle_adjacency(triangles: np.ndarray) -> np.ndarray:
    """Pairs of triangles that share an edge: (pairs, 2) int64 with pairs[:,0] < pairs[:,1].

    On non-manifold edges every pair of incident triangles is listed.
    """
    tri = np.asarray(triangles, dtype=np.int64)
    edges, edge_of_half = unique_edges(tri)
    owner = np.repeat(np.arange(len(tri), dtype=np.int64), 3)
    inc = sp.csr_matrix((np.ones(owner.size), (edge_of_half, owner)), shape=(len(edges), len(tri)))
    shared = (inc.T @ inc).tocoo()
    keep = shared.row < shared.col
    return np.stack([shared.row[keep], shared.col[keep]], axis=1).astype(np.int64)


def vertex_adjacency(triangles: np.ndarray, vertex_count: int) -> sp.csr_matrix:
    """Symmetric (vertices, vertices) 0/1 CSR matrix of mesh edges."""
    edges, _ = unique_edges(triangles)
    data = np.ones(2 * len(edges))
    rows = np.concatenate([edges[:, 0], edges[:, 1]])
    cols = np.concatenate([edges[:, 1], edges[:, 0]])
    return sp.csr_matrix((data, (rows, cols)), shape=(vertex_count, vertex_count))


def boundary_and_nonmanifold_edges(triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Edges used by one triangle (boundary) and by more than two (non-manifold)."""
    edges, edge_of_half = unique_edges(triangles)
    use = np.bincount(edge_of_half, minlength=len(edges))
    return edges[use == 1], edges[use > 2]


def triangle_normals(points: np.ndarray, triangles: np.ndarray, normalize: bool = True) -> np.ndarray:
    """Triangle normals for points (..., vertices, 3): returns (..., triangles, 3)."""
    p = np.asarray(points)
    a = p[..., triangles[:, 0], :]
    n = np.cross(p[..., triangles[:, 1], :] - a, p[..., triangles[:, 2], :] - a)
    if normalize:
        n = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-300)
    return n


def signed_volume(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Enclosed signed volume by the divergence theorem for points (..., vertices, 3)."""
    p = np.asarray(points)
    a = p[..., triangles[:, 0], :]
    b = p[..., triangles[:, 1], :]
    c = p[..., triangles[:, 2], :]
    return np.einsum("...i,...i->...", a, np.cross(b, c)).sum(axis=-1) / 6.0


def tetra_moments(points: np.ndarray, triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Signed volumes (..., T) and centroids (..., T, 3) of the tetrahedra (origin, triangle).

    Summed over a closed surface they give the solid's volume and, as vol-weighted centroids,
    its centre of volume (the divergence theorem), whatever the vertex density.
    """
    p = np.asarray(points)
    a, b, c = p[..., triangles[:, 0], :], p[..., triangles[:, 1], :], p[..., triangles[:, 2], :]
    vol = np.einsum("...i,...i->...", a, np.cross(b, c)) / 6.0
    return vol, (a + b + c) / 4.0


def solid_centroid(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Centre of volume of the solid a closed triangle surface bounds: (..., 3)."""
    vol, cen = tetra_moments(points, triangles)
    return np.einsum("...t,...ti->...i", vol, cen) / vol.sum(axis=-1)[..., None]

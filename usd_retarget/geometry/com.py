"""Centres of mass measured on the mesh in every frame: the solid's COM by the divergence theorem, and each segment's share of it carried with the material.

The rule (the reports' "physical-truth rule"; ``com_method="carried"``, the default):

* **Body.** The body COM of a frame is the centre of volume of the solid its surface bounds
  (uniform density), by the divergence theorem over the closed surface of the mass step: the
  input triangles plus pymeshlab's hole caps when those use only mesh vertices, else the
  input triangles as they are.
* **Segments.** The mass step's cubes (first frame) are carried through every frame with
  the material. Each cube moves with its segment's rigid fit (rigid.fit_groups, first frame to
  frame), plus the non-rigid residual of the segment vertex nearest to it. The mean of a
  segment's cubes is then c_i(t) = W_i · X(t) + R_i(t) b_i: W_i puts each cube on its nearest
  vertex (:func:`vertex_weights`), and b_i = c_i(0) − W_i · X(0) is the cubes' offset from those
  vertices, turned with the segment. This is exact for a rigid segment. It follows a bending
  one, conserves every segment's mass (the cubes stay the segment's) and is linear in the
  points but for R_i.
* **Closure.** The carried cubes are not the solid of a later frame exactly. One shift per
  frame, the same for every segment, makes the mass-weighted mean of the segment COMs equal the
  body COM (``closure`` in :class:`VolumeComs`).

``com_method="voxel"`` voxelises every frame as the mass step voxelises the first (the same
cube size, each cube to the segment whose faces are nearest): the cut then moves with the pose
(the horse's hip segments gain or lose up to a third of their volume over the gallop). That
is not the material, and a deformation cannot steer it, so it is the reference of the tests
and benchmarks, not the default. ``com_method="rigid"`` carries each segment's first-frame COM
by the rigid fit alone. That is the earlier model, exact for rigid segments only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from .mass import surface_centroids, voxel_cubes

__all__ = ["VolumeComs", "CarriedCubes", "body_triangles", "body_moments", "solid_angular_momentum", "angular_sensitivity",
           "central_differences", "analysis_surface", "analysis_solid", "ANALYSIS_FACES",
           "voxel_segment_coms",
           "carried_cubes", "carried_segment_coms", "volume_coms", "vertex_weights", "BLOCK_ELEMENTS",
           "PartlyMovingCentre"]

#: frames are processed in blocks of about this many frame × triangle elements
BLOCK_ELEMENTS = 1 << 16


def body_triangles(triangles: np.ndarray, exact, vertex_count: int) -> np.ndarray:
    """The closed surface the rule integrates over: the mass step's capped triangles
    (ExactMassProperties.closed_triangles) when they use only the mesh's own vertices, else
    the input triangles."""
    closed = getattr(exact, "closed_triangles", None)
    if closed is not None and len(closed) and int(np.max(closed)) < int(vertex_count):
        return np.asarray(closed, dtype=np.int64)
    return np.asarray(triangles, dtype=np.int64)


def _tetrahedra(block: np.ndarray, tri: np.ndarray) -> tuple:
    """The tetrahedra of each triangle with the origin, for a block of frames (b, V, 3) float64:
    (the coordinates as contiguous (V, b) columns x, y, z; six times each tetrahedron's signed
    volume (T, b); the sums of its three corners per coordinate, three (T, b)). Plain elementwise
    arithmetic on the columns (3.4x faster than np.cross on 67k triangles)."""
    x, y, z = (np.ascontiguousarray(c) for c in block.transpose(2, 1, 0))          # (V, b)
    i0, i1, i2 = tri[:, 0], tri[:, 1], tri[:, 2]
    ax, ay, az = x[i0], y[i0], z[i0]
    bx, by, bz = x[i1], y[i1], z[i1]
    cx, cy, cz = x[i2], y[i2], z[i2]
    six = ax * (by * cz - bz * cy) + ay * (bz * cx - bx * cz) + az * (bx * cy - by * cx)
    return (x, y, z), six, (ax + bx + cx, ay + by + cy, az + bz + cz)


def _moment_sums(block: np.ndarray, tri: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Six times the signed volume (b,) and six times the first moment (b, 3) of the tetrahedra of
    tri with the origin, for a block of frames (b, V, 3) (_tetrahedra): the centre of volume is
    their ratio."""
    _, six, corner_sums = _tetrahedra(block, tri)
    return six.sum(axis=0), np.stack([(six * c).sum(axis=0) for c in corner_sums], axis=1) / 4.0


def body_moments(points: np.ndarray, triangles: np.ndarray, block_elements: int = BLOCK_ELEMENTS
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Volume (F,) and centre of volume (F, 3) of the solid of each frame (divergence theorem).

    points: (F, V, 3) float64 or float32 (taken a block at a time as float64); triangles: (T, 3)
    int closed surface. Each frame's tetrahedra are taken from its vertex mean (less
    cancellation than the world origin). Frames run in blocks of about block_elements frame ×
    triangle values (at least one frame), the tetrahedra by _tetrahedra.
    """
    p = np.asarray(points)
    if p.ndim == 2:
        p = p[None]
    tri = np.asarray(triangles, dtype=np.int64)
    f_all = p.shape[0]
    vol = np.empty(f_all)
    com = np.empty((f_all, 3))
    step = max(1, int(block_elements) // max(len(tri), 1))
    for lo in range(0, f_all, step):
        blk = np.asarray(p[lo:lo + step], dtype=np.float64)
        origin = blk.mean(axis=1)
        total, first = _moment_sums(blk - origin[:, None, :], tri)
        vol[lo:lo + len(blk)] = total / 6.0
        com[lo:lo + len(blk)] = origin + first / np.where(total != 0, total, 1.0)[:, None]
    return np.abs(vol), com


class PartlyMovingCentre:
    """body_moments' centre of volume of a clip of which only some vertices move, along one axis
    (ground.planting: the legs, along up): the tetrahedra of the triangles that touch no moving
    vertex are summed once, per frame about its vertex mean (as body_moments), and each call
    (com) sums only those that do.

    points (F, V, 3) m (kept, not copied); closed: the closed triangles; moving (n,) vertex
    indices; axis: the one they move along."""

    def __init__(self, points: np.ndarray, closed: np.ndarray, moving: np.ndarray, axis: int,
                 block_elements: int = 1 << 20):
        self.points, self.axis = points, axis
        closed = np.asarray(closed, dtype=np.int64)
        mask = np.zeros(points.shape[1], dtype=bool)
        mask[moving] = True
        touch = mask[closed].any(axis=1)
        self.verts, local = np.unique(closed[touch], return_inverse=True)
        self.local = local.reshape(-1, 3)
        place = np.full(points.shape[1], -1, dtype=np.int64)
        place[self.verts] = np.arange(self.verts.size)
        self.slot = place[moving]                                     # each moving vertex among verts
        f = points.shape[0]
        self.origin = np.empty((f, 3))
        self.six, self.first = np.empty(f), np.empty((f, 3))
        rest = closed[~touch]
        self.step = max(1, int(block_elements) // max(len(closed), 1))
        for lo in range(0, f, self.step):                             # a loop over frame blocks
            blk = np.asarray(points[lo:lo + self.step], dtype=np.float64)
            o = blk.mean(axis=1)
            self.origin[lo:lo + len(blk)] = o
            self.six[lo:lo + len(blk)], self.first[lo:lo + len(blk)] = _moment_sums(blk - o[:, None, :], rest)

    def com(self, u: np.ndarray) -> np.ndarray:
        """(F, 3) m with the moving vertices moved by u (F, n) m along the axis."""
        f = self.points.shape[0]
        out = np.empty((f, 3))
        for lo in range(0, f, self.step):                             # a loop over frame blocks
            hi = min(f, lo + self.step)
            blk = np.asarray(self.points[lo:hi][:, self.verts], dtype=np.float64) - self.origin[lo:hi, None, :]
            blk[:, self.slot, self.axis] += u[lo:hi]
            six, first = _moment_sums(blk, self.local)
            total, first = self.six[lo:hi] + six, self.first[lo:hi] + first
            out[lo:hi] = self.origin[lo:hi] + first / np.where(total != 0, total, 1.0)[:, None]
        return out


def density_for(points: np.ndarray, triangles: np.ndarray, mass: float) -> float:
    """The constant density (kg/m³) that gives the solid bounded by the closed triangles over
    points (V, 3) m the mass (kg)."""
    volume = float(body_moments(np.asarray(points)[None], triangles)[0][0])
    return float(mass) / max(volume, 1e-300)


def solid_angular_momentum(points: np.ndarray, triangles: np.ndarray, seconds: np.ndarray, periodic: bool,
                           density: float = 1000.0, block_elements: int = BLOCK_ELEMENTS) -> np.ndarray:
    """The solid's angular momentum about its centre of volume (F, 3) kg·m²/s, uniform density.

    points: (F, V, 3) metres (float32 or float64, taken a block at a time as float64); triangles:
    (T, 3) the closed surface (body_triangles); seconds (F,); periodic: the vertex trajectories'
    splines are periodic. A velocity common to every vertex adds nothing about the centre of
    volume (Σ_i A_i = 0 below), so a travel needs no co-moving frame: the seam error a periodic
    spline makes of a steady travel is the same at every vertex.
    Each triangle makes a tetrahedron with the frame's centre c, the velocity linear inside it
    (c's and the three corners'); the integral is then exact, ∫ (x − c) × v dV = V/20 (R × Σv + Σ r_k
    × v_k) with r_k = x_k − c, R = Σ r_k, over the corners and c. Σ_tets V R = 0 about the centre
    of volume, so it is Σ_i A_i × v_i with A_i = Σ_{tets ∋ i} V (R + r_i): geometry per frame, a
    frame block at a time, then each vertex's velocity from the cubic B-spline through its
    trajectory (kinematics.SplineBasis, the COM curves' derivative), a vertex block at a time.
    """
    from ..motion.splines import SplineBasis

    p = np.asarray(points)
    tri = np.asarray(triangles, dtype=np.int64)
    f, v = p.shape[0], p.shape[1]
    _, centre = body_moments(p, tri, block_elements)
    # A_i = Σ_{tets ∋ i} V R + r_i Σ_{tets ∋ i} V: two sums over each vertex's triangles, one
    # sparse product with the (V, T) incidence, on body_moments' tetrahedra (_tetrahedra)
    incidence = sp.csr_matrix((np.ones(tri.size), (tri.reshape(-1), np.repeat(np.arange(len(tri)), 3))),
                              shape=(v, len(tri)))
    arm = np.empty((f, v, 3))
    step = max(1, int(block_elements) // max(len(tri), 1))
    for lo in range(0, f, step):                                              # geometry: frame blocks
        blk = np.asarray(p[lo:lo + step], dtype=np.float64) - centre[lo:lo + step, None, :]
        n = blk.shape[0]
        columns, six, corner_sums = _tetrahedra(blk, tri)
        vol = six / 6.0                                                       # (T, b)
        sums = incidence @ np.concatenate([vol * c for c in corner_sums] + [vol], axis=1)   # (V, 4b): V R, V
        for k, c in enumerate(columns):
            arm[lo:lo + n, :, k] = (sums[:, k * n:(k + 1) * n] + c * sums[:, 3 * n:]).T
    basis = SplineBasis.of(np.asarray(seconds, np.float64), bool(periodic))
    out = np.zeros((f, 3))
    vstep = max(1, int(block_elements) // max(3 * f, 1))
    for lo in range(0, v, vstep):                                             # velocities: vertex blocks
        out += np.cross(arm[:, lo:lo + vstep], basis.derivative(p[:, lo:lo + vstep])).sum(axis=1)
    return density * out / 20.0


#: a closed surface above this many triangles is decimated for the angular figures (analysis_surface)
ANALYSIS_FACES = 20000


def analysis_surface(reference: np.ndarray, triangles: np.ndarray, faces: int = ANALYSIS_FACES
                     ) -> tuple[np.ndarray, np.ndarray]:
    """A closed surface of at most `faces` triangles on a subset of the mesh's own vertices, for
    volume integrals that do not need every vertex (the angular figures): (vertices (k,) int64
    indices into the mesh, triangles (T', 3) into that subset). The surface as it is when it is small
    enough; else pymeshlab's quadric edge collapse with no vertex moved (optimalplacement off,
    topology kept), so every vertex left is one of the mesh's and follows it in every frame.
    reference: (V, 3) one frame's points."""
    tri = np.asarray(triangles, dtype=np.int64)
    used = np.unique(tri)
    if len(tri) <= faces:
        return used, np.searchsorted(used, tri)
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=np.asarray(reference, np.float64), face_matrix=tri.astype(np.int32)))
    ms.meshing_decimation_quadric_edge_collapse(targetfacenum=int(faces), preservetopology=True,
                                                optimalplacement=False, preserveboundary=True)
    ms.meshing_remove_unreferenced_vertices()
    mesh = ms.current_mesh()
    kept = np.asarray(mesh.vertex_matrix(), np.float64)
    dist, index = cKDTree(np.asarray(reference, np.float64)[used]).query(kept)
    scale = float(np.ptp(np.asarray(reference, np.float64), axis=0).max())
    if np.any(dist > 1e-9 * max(scale, 1e-300)):               # a vertex moved: keep the surface as it is
        return used, np.searchsorted(used, tri)
    vertices = used[index]
    order = np.argsort(vertices)
    local = np.empty_like(order)
    local[order] = np.arange(order.size)
    return vertices[order], local[np.asarray(mesh.face_matrix(), np.int64)]


def analysis_solid(reference: np.ndarray, triangles: np.ndarray, mass: float, decimate: bool = True) -> tuple:
    """(vertices (k,) into the mesh, triangles (T', 3) into them, density kg/m³): the closed surface
    the angular figures integrate over, analysis_surface (decimate) or the surface as given, with
    the constant density that gives its solid the mass (density_for). reference: (V, 3) m."""
    if decimate:
        keep, tri = analysis_surface(reference, triangles)
    else:
        keep, tri = np.arange(len(reference)), np.asarray(triangles, dtype=np.int64)
    return keep, tri, density_for(np.asarray(reference)[keep], tri, mass)


def central_differences(seconds: np.ndarray, periodic: bool) -> sp.csr_matrix:
    """(F, F) d/dt at the frames by central differences, as the outside figures take velocities
    (tests/physics_check.py): (x(t+1) − x(t−1)) / (s(t+1) − s(t−1)), a loop wrapping its last frame
    onto its first (at the median step), a clip that does not loop one-sided at its ends. A velocity
    common to every vertex (a travelling loop's jump across its seam) adds nothing about the COM."""
    t = np.asarray(seconds, np.float64)
    f = t.size
    if f < 2:
        return sp.csr_matrix((f, f))
    rows = np.arange(f)
    if periodic:
        dt = float(np.median(np.diff(t)))
        return sp.csr_matrix((np.r_[np.full(f, 0.5 / dt), np.full(f, -0.5 / dt)],
                              (np.r_[rows, rows], np.r_[(rows + 1) % f, (rows - 1) % f])), shape=(f, f))
    after, before = np.minimum(rows + 1, f - 1), np.maximum(rows - 1, 0)
    span = t[after] - t[before]
    return sp.csr_matrix((np.r_[1.0 / span, -1.0 / span], (np.r_[rows, rows], np.r_[after, before])), shape=(f, f))


def angular_sensitivity(points: np.ndarray, triangles: np.ndarray, seconds: np.ndarray, periodic: bool,
                        field_rows: np.ndarray, density: float = 1000.0, block_elements: int = BLOCK_ELEMENTS
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The solid's angular momentum about its centre of volume and its first-order change when
    segment j's displacement δ_j(t) moves every vertex by Σ_j G[v, j] δ_j (G = field_rows, (V, S):
    the carry's linear field, geometry.deformation.carry_field): (L (F, 3) kg·m²/s, a (F, S, 3),
    b (F, S, 3)) with

        δL(t) = Σ_j δ_j(t) × b_j(t) + a_j(t) × δ̇_j(t).

    L is solid_angular_momentum's (the same arms A_i, L = ρ/20 Σ_i A_i × v_i) with the vertices'
    velocities v_i by central differences (central_differences), as the outside figures take them
    (on the sample gallop the spline's velocities put the run's L 1 % better than its input's and
    the outside 1.6 % worse); δ̇ is then the same differences of δ. a_j = ρ/20 Σ_i G[i, j] A_i is exact: the velocities' change at fixed arms. b_j = Σ_i m_i
    G[i, j] (v_i − v̄) is the arms' change, with each vertex's lumped mass m_i (a third of the
    tetrahedra at it) and v̄ their mean velocity. One pass over the triangles, a frame block at a
    time; the vertices' velocities are kept (float32, (F, V, 3)) between the two passes."""
    p = np.asarray(points)
    tri = np.asarray(triangles, dtype=np.int64)
    f, v = p.shape[0], p.shape[1]
    g = np.asarray(field_rows, np.float64)
    gt = np.ascontiguousarray(g.T)
    _, centre = body_moments(p, tri, block_elements)
    diff = central_differences(seconds, periodic)
    vel = np.empty((f, v, 3), np.float32)
    vstep = max(1, int(block_elements) * 4 // max(3 * f, 1))
    for lo in range(0, v, vstep):                                             # velocities: vertex blocks
        blk = np.asarray(p[:, lo:lo + vstep], np.float64)
        vel[:, lo:lo + vstep] = (diff @ blk.reshape(f, -1)).reshape(blk.shape)
    t_count = len(tri)
    incidence = sp.csr_matrix((np.ones(3 * t_count), (tri.T.reshape(-1), np.tile(np.arange(t_count), 3))),
                              shape=(v, t_count))
    L, a, b = np.empty((f, 3)), np.empty((f, g.shape[1], 3)), np.empty((f, g.shape[1], 3))
    step = max(1, int(block_elements) // max(t_count, 1))
    for lo in range(0, f, step):                                              # geometry: frame blocks
        blk = np.asarray(p[lo:lo + step], dtype=np.float64) - centre[lo:lo + step, None, :]   # (n, V, 3)
        n = blk.shape[0]
        r0, r1, r2 = blk[:, tri[:, 0]], blk[:, tri[:, 1]], blk[:, tri[:, 2]]
        vol = np.einsum("bti,bti->bt", r0, np.cross(r1, r2)) / 6.0            # (n, T)
        total = (r0 + r1 + r2) * vol[..., None]                               # (n, T, 3)
        # A_i = Σ_{tets ∋ i} V (R + r_i) = Σ V R + r_i Σ V over the triangles at i
        near = (incidence @ vol.T).T                                          # (n, V): Σ V at each vertex
        arm = (incidence @ total.transpose(1, 0, 2).reshape(t_count, 3 * n)).reshape(v, n, 3).transpose(1, 0, 2)
        arm += blk * near[..., None]
        w = np.asarray(vel[lo:lo + n], np.float64)
        L[lo:lo + n] = density / 20.0 * np.cross(arm, w).sum(axis=1)
        a[lo:lo + n] = density / 20.0 * np.matmul(gt, arm)
        mass = density * near / 3.0                                           # (n, V) lumped
        total_mass = mass.sum(axis=1)[:, None]
        mean = np.matmul(mass[:, None, :], w)[:, 0] / np.where(total_mass != 0, total_mass, 1.0)
        w -= mean[:, None, :]
        w *= mass[..., None]
        b[lo:lo + n] = np.matmul(gt, w)
    return L, a, b


def voxel_segment_coms(points: np.ndarray, triangles: np.ndarray, triangle_labels: np.ndarray,
                       segments: int, voxel_size: float, closed: np.ndarray | None = None
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Each segment's share of the body volume in every frame, by voxel counting anew.

    points: (F, V, 3) float64 metres; triangles: (T, 3) int; triangle_labels: (T,) int
    closed: (T', 3) the closed surface for the inside test (default: triangles)
    Returns the mean of each segment's cubes (F, S, 3) and its volume (F, S) (m³), by the mass
    step's rule (mass.voxel_cubes). A segment that gets no cube in a frame takes the
    area-weighted centroid of its faces there.
    """
    p = np.asarray(points)
    tri = np.asarray(triangles, dtype=np.int64)
    lab = np.asarray(triangle_labels, dtype=np.int64)
    closed = tri if closed is None else np.asarray(closed, dtype=np.int64)
    h = float(voxel_size)
    s = int(segments)
    com = np.empty((p.shape[0], s, 3))
    vol = np.empty((p.shape[0], s))
    for f in range(p.shape[0]):                       # one frame at a time: bounded memory
        frame = np.asarray(p[f], dtype=np.float64)
        centres, cube_lab = voxel_cubes(frame, tri, lab, frame, closed, h)
        count = np.bincount(cube_lab, minlength=s).astype(np.float64)
        sums = np.stack([np.bincount(cube_lab, weights=centres[:, k], minlength=s) for k in range(3)], 1)
        com[f] = np.where(count[:, None] > 0, sums / np.maximum(count, 1.0)[:, None],
                          surface_centroids(frame, tri, lab, s) if np.any(count == 0) else 0.0)
        vol[f] = count * h ** 3
    return com, vol


@dataclass(frozen=True)
class VolumeComs:
    """Per-frame COMs by the rule of the module docstring (metres).

    com: (F, S, 3) segment COMs, closure shift included; body_com: (F, 3) the solid's COM
    body_volume: (F,) the solid's volume, m³
    closure: (F, 3) the shift added to every segment so that Σ m_i com_i / M = body_com
    """

    com: np.ndarray
    body_com: np.ndarray
    body_volume: np.ndarray
    closure: np.ndarray


def volume_coms(points: np.ndarray, segment_com: np.ndarray, masses: np.ndarray,
                closed: np.ndarray) -> VolumeComs:
    """The body COM by the divergence theorem and the segment COMs closed onto it.

    points: (F, V, 3) float64 metres; segment_com: (F, S, 3) segment COMs by a COM rule
    (carried_segment_coms or voxel_segment_coms); masses: (S,) kg; closed: the body's closed
    surface (body_triangles). Adds the closure shift (module docstring) to every segment.
    """
    m = np.asarray(masses, dtype=np.float64).reshape(-1)
    body_vol, body = body_moments(points, closed)
    total = m.sum()
    closure = body - np.einsum("s,fsi->fi", m / total, segment_com) if total > 0 else np.zeros_like(body)
    return VolumeComs(com=segment_com + closure[:, None, :], body_com=body, body_volume=body_vol,
                      closure=closure)


@dataclass(frozen=True)
class CarriedCubes:
    """The mass step's cubes of each segment, attached to the mesh (module docstring).

    reference: (V, 3) the pose the cubes were made in (metres)
    vertex_labels: (V,) segment of each vertex (whose rigid fit carries it)
    weights: sparse (S, V) W, each segment's cubes lumped onto its nearest vertices (rows sum to 1)
    offsets: (S, 3) b_i = cube mean − W_i · reference
    segments: S
    """

    reference: np.ndarray
    vertex_labels: np.ndarray
    weights: sp.csr_matrix
    offsets: np.ndarray
    segments: int


def carried_cubes(mass_model, reference: np.ndarray, vertex_labels: np.ndarray) -> CarriedCubes:
    """Attach the mass step's cubes (MassModel.cube_centres / cube_labels) to the vertices of the
    pose they were counted in.

    reference: (V, 3) float64 metres, that pose (the first frame); vertex_labels: (V,) int
    """
    p = np.asarray(reference, dtype=np.float64)
    s = int(mass_model.segment_count)
    w = _lumped(p, np.asarray(vertex_labels, np.int64), s, mass_model.cube_centres, mass_model.cube_labels)
    lumped = np.asarray(w @ p)
    mean = np.where(np.asarray(mass_model.voxel_counts)[:, None] > 0, mass_model.coms, lumped)
    return CarriedCubes(reference=p, vertex_labels=np.asarray(vertex_labels, np.int64), weights=w,
                        offsets=mean - lumped, segments=s)


def carried_segment_coms(points: np.ndarray, cubes: CarriedCubes) -> np.ndarray:
    """Segment COMs (F, S, 3) of the carried cubes: W · X(t) + R(t) b (module docstring)."""
    from .rigid import fit_groups

    p = np.asarray(points)
    if p.ndim == 2:
        p = p[None]
    fits = fit_groups(cubes.reference, p, cubes.vertex_labels, groups=cubes.segments, residuals=False)
    f, v = p.shape[0], p.shape[1]
    lumped = np.empty((f, cubes.segments, 3))
    step = max(1, BLOCK_ELEMENTS // max(v, 1))
    for lo in range(0, f, step):                      # blocks of frames: no clip-sized transpose
        blk = np.asarray(p[lo:lo + step], dtype=np.float64)
        b = blk.shape[0]
        lumped[lo:lo + b] = np.asarray(cubes.weights @ blk.transpose(1, 0, 2).reshape(v, b * 3)
                                       ).reshape(-1, b, 3).transpose(1, 0, 2)
    return lumped + np.einsum("fsij,sj->fsi", fits.rotations, cubes.offsets)


def _lumped(p: np.ndarray, vlab: np.ndarray, s: int, centres: np.ndarray, cube_lab: np.ndarray
            ) -> sp.csr_matrix:
    """Each cube onto the nearest vertex of its segment: sparse (S, V), rows summing to 1 (a
    segment without a cube weighs its vertices equally)."""
    v = p.shape[0]
    rows, cols = [], []
    for g in range(s):                                # a loop over segments (few)
        mine = np.flatnonzero(vlab == g)
        cubes = centres[cube_lab == g]
        if mine.size == 0:
            continue
        if len(cubes) == 0:
            rows.append(np.full(mine.size, g))
            cols.append(mine)
            continue
        _, nearest = cKDTree(p[mine]).query(cubes)
        rows.append(np.full(len(cubes), g))
        cols.append(mine[nearest])
    if not rows:
        return sp.csr_matrix((s, v))
    r, c = np.concatenate(rows), np.concatenate(cols)
    w = sp.coo_matrix((np.ones(r.size), (r, c)), shape=(s, v)).tocsr()
    return (sp.diags(1.0 / np.maximum(np.asarray(w.sum(axis=1)).ravel(), 1e-300)) @ w).tocsr()


def vertex_weights(cubes: CarriedCubes, triangles: np.ndarray, rings: int = 3) -> sp.csr_matrix:
    """Each vertex's weight in its segment's volume COM, for the deformation's constraint rows:
    sparse (S, V), rows non-negative summing to 1.

    The carried cubes' lumped weights (each cube on its nearest vertex of the segment) spread
    over `rings` edge rings within the segment. The lumping puts a whole column of cubes on
    the vertex nearest to it; spreading keeps the smoothest field that moves such a row from
    pulling single vertices (on the samples the largest edge change falls from 10.7 % to
    6.4 %). Moving all of a segment's vertices by u still moves the weighted mean by u.
    """
    from .mesh import vertex_adjacency

    vlab = cubes.vertex_labels
    v = vlab.size
    adj = (vertex_adjacency(np.asarray(triangles, dtype=np.int64), v) + sp.identity(v)).tocsr()
    own = sp.csr_matrix((np.ones(v), (vlab, np.arange(v))), shape=(cubes.segments, v))
    w = cubes.weights
    for _ in range(int(rings)):
        w = (w @ adj).multiply(own).tocsr()            # spread, kept on the segment's vertices
    sums = np.asarray(w.sum(axis=1)).ravel()
    return (sp.diags(1.0 / np.maximum(sums, 1e-300)) @ w).tocsr()

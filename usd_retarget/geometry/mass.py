"""Mass properties of a segmented body: exact closed-surface reference and per-segment voxel masses, COMs and inertias."""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..errors import TopologyError
from .mesh import Topology, boundary_and_nonmanifold_edges

__all__ = [
    "ExactMassProperties", "MassModel", "METHODS", "DEFAULT_VOLUME_TOLERANCE",
    "exact_mass_properties", "polyhedron_mass_properties", "segment_masses",
    "voxelize_inside", "default_voxel_size", "principal_inertia", "oriented_boxes", "BOX_MARGIN",
]

#: default voxel size is refined until |voxel volume - exact volume| <= this fraction of exact
DEFAULT_VOLUME_TOLERANCE = 0.005

#: voxel_obb: each segment box is grown by this fraction of its longest side on every side, so
#: the part of the body nearest to the segment but outside its surface box is counted too
BOX_MARGIN = 0.1


# --------------------------------------------------------------------------------------------
# exact reference
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class ExactMassProperties:
    """Volume, centre of mass and inertia of the solid a (closed) triangle surface bounds.

    volume: enclosed volume, m³ (>= 0: an inward-wound surface is measured reversed, see messages)
    center_of_mass: (3,) m
    inertia: (3, 3) inertia tensor about the COM per unit density, m⁵ (× density kg/m³ gives kg·m²)
    surface_area: m² of the input surface (before hole closing)
    boundary_edges, nonmanifold_edges, holes: counts on the input surface (holes: pymeshlab's
        count, -1 where it cannot count them, e.g. on a non-manifold surface)
    closed: the input surface had no boundary and no non-manifold edge
    holes_closed: holes were capped and no boundary edge is left (for these measures only;
        input vertices never change)
    added_triangles: how many more triangles the capped surface has than the input
    closed_triangles: (T', 3) int64 triangles of the capped surface (the input triangles plus
        caps; on a non-manifold input, minus the faces on non-manifold edges)
    closed_points: (V', 3) float64 points of the capped surface (the input points, unchanged,
        possibly followed by new cap vertices)
    method: "pymeshlab+divergence" or "divergence"
    pymeshlab_volume: pymeshlab's mesh_volume of the capped surface (nan if unavailable), m³
    messages: notes on what was found or done
    """

    volume: float
    center_of_mass: np.ndarray
    inertia: np.ndarray
    surface_area: float
    boundary_edges: int
    nonmanifold_edges: int
    holes: int
    closed: bool
    holes_closed: bool
    added_triangles: int
    closed_triangles: np.ndarray
    closed_points: np.ndarray
    method: str
    pymeshlab_volume: float
    messages: tuple = ()


def polyhedron_mass_properties(points: np.ndarray, triangles: np.ndarray
                               ) -> tuple[float, np.ndarray, np.ndarray]:
    """Volume, COM and inertia about the COM (unit density) of a closed triangle surface.

    Divergence theorem with the polyhedral integrals of Eberly ("Polyhedral Mass Properties").
    points: (V, 3) float64; triangles: (T, 3) int
    Returns (volume m³, com (3,), inertia (3, 3) m⁵).
    """
    p = np.asarray(points, dtype=np.float64)
    tri = np.asarray(triangles, dtype=np.int64)
    shift = p.mean(axis=0) if len(p) else np.zeros(3)    # centre first: less cancellation
    p0, p1, p2 = (p[tri[:, k]] - shift for k in range(3))
    t0 = p0 + p1
    f1 = t0 + p2
    t1 = p0 * p0
    t2 = t1 + p1 * t0
    f2 = t2 + p2 * f1
    f3 = p0 * t1 + p1 * t2 + p2 * f2
    g0 = f2 + p0 * (f1 + p0)
    g1 = f2 + p1 * (f1 + p1)
    g2 = f2 + p2 * (f1 + p2)
    d = np.cross(p1 - p0, p2 - p0)
    vol = (d[:, 0] * f1[:, 0]).sum() / 6.0
    first = (d * f2).sum(axis=0) / 24.0                              # ∫x, ∫y, ∫z
    second = (d * f3).sum(axis=0) / 60.0                             # ∫x², ∫y², ∫z²
    xy = (d[:, 0] * (p0[:, 1] * g0[:, 0] + p1[:, 1] * g1[:, 0] + p2[:, 1] * g2[:, 0])).sum() / 120.0
    yz = (d[:, 1] * (p0[:, 2] * g0[:, 1] + p1[:, 2] * g1[:, 1] + p2[:, 2] * g2[:, 1])).sum() / 120.0
    zx = (d[:, 2] * (p0[:, 0] * g0[:, 2] + p1[:, 0] * g1[:, 2] + p2[:, 0] * g2[:, 2])).sum() / 120.0
    if vol == 0.0:
        return 0.0, shift.copy(), np.zeros((3, 3))
    c = first / vol
    sxx, syy, szz = second - vol * c * c                             # central second moments
    sxy = xy - vol * c[0] * c[1]
    syz = yz - vol * c[1] * c[2]
    szx = zx - vol * c[2] * c[0]
    inertia = np.array([[syy + szz, -sxy, -szx],
                        [-sxy, sxx + szz, -syz],
                        [-szx, -syz, sxx + syy]])
    return float(vol), c + shift, inertia


def _pymeshlab_close(points: np.ndarray, tri: np.ndarray, max_hole_edges: int, repair: bool):
    """Topological measures and hole capping with pymeshlab on a copy of the surface.

    Returns (topology dict of the input, points, triangles, volume, notes). pymeshlab refuses to
    close holes next to non-manifold edges; with repair, the faces on those edges are first
    removed from the copy (``meshing_repair_non_manifold_edges``), which opens more holes
    that are then capped too.
    """
    import pymeshlab  # local: heavy import

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=points, face_matrix=tri.astype(np.int32)))
    topo = ms.get_topological_measures()
    notes = []
    if repair and int(topo.get("non_two_manifold_edges", 0)) > 0:
        ms.meshing_repair_non_manifold_edges(method="Remove Faces")
        notes.append("removed the faces on non-manifold edges from the copy used for the volume")
    if max_hole_edges > 0 and int(ms.get_topological_measures().get("boundary_edges", 0)) > 0:
        try:
            ms.meshing_close_holes(maxholesize=int(max_hole_edges), selfintersection=False,
                                   refinehole=False)
        except Exception as exc:  # pymeshlab refuses e.g. some non-manifold meshes
            notes.append(f"pymeshlab could not close holes: {str(exc).splitlines()[-1]}")
    m = ms.current_mesh()
    cp = np.asarray(m.vertex_matrix(), dtype=np.float64)
    ct = np.asarray(m.face_matrix(), dtype=np.int64)
    try:
        vol = ms.get_geometric_measures().get("mesh_volume", None)
        vol = float("nan") if vol is None else float(vol)
    except Exception:
        vol = float("nan")
    return topo, cp, ct, vol, notes


def exact_mass_properties(points: np.ndarray, triangles, close_holes: bool = True,
                          use_pymeshlab: bool = True) -> ExactMassProperties:
    """Exact volume, COM and inertia of the body a triangle surface bounds, with a closedness report.

    points: (V, 3) float64 metres; triangles: (T, 3) int or a Topology
    Holes are capped with pymeshlab's ``meshing_close_holes`` for these measures only (the
    input arrays are never changed; capped points/triangles are returned for inside tests).
    The volume, COM and inertia come from the divergence theorem on the capped surface;
    pymeshlab's ``get_geometric_measures`` volume is kept as a cross-check.
    """
    p = np.ascontiguousarray(points, dtype=np.float64)
    tri = _triangles_of(triangles)
    if tri.size and (tri.min() < 0 or tri.max() >= len(p)):
        raise TopologyError(f"triangle vertex index out of range 0..{len(p) - 1}")
    boundary, nonmanifold = boundary_and_nonmanifold_edges(tri)
    a = p[tri[:, 1]] - p[tri[:, 0]]
    b = p[tri[:, 2]] - p[tri[:, 0]]
    area = float(0.5 * np.linalg.norm(np.cross(a, b), axis=1).sum())
    messages = []
    holes = 0
    cp, ct = p, tri
    pml_vol = float("nan")
    method = "divergence"
    if use_pymeshlab:
        try:
            topo, cp2, ct2, pml_vol, notes = _pymeshlab_close(
                p, tri, max(len(boundary) + 1, 30) if close_holes else 0,
                repair=close_holes and len(nonmanifold) > 0)
            holes = int(topo.get("number_holes", 0))
            messages.extend(notes)
            b_new, _ = boundary_and_nonmanifold_edges(ct2) if len(ct2) else (boundary, None)
            if (close_holes and len(cp2) >= len(p) and np.array_equal(cp2[: len(p)], p)
                    and len(ct2) and len(b_new) < len(boundary)):
                cp, ct = cp2, ct2
            elif close_holes and len(boundary):
                messages.append("kept the input surface for the volume: capping left "
                                f"{len(b_new)} boundary edges (input {len(boundary)})")
            method = "pymeshlab+divergence"
        except ImportError:
            messages.append("pymeshlab not available: no hole closing")
    if len(boundary):
        messages.append(f"surface not closed: {len(boundary)} boundary edges in {holes} holes")
    if len(nonmanifold):
        messages.append(f"surface not manifold: {len(nonmanifold)} non-manifold edges")
    b2, nm2 = boundary_and_nonmanifold_edges(ct)
    added = int(max(len(ct) - len(tri), 0)) if ct is not tri else 0
    if ct is not tri:
        messages.append(f"capped holes ({len(ct)} triangles instead of {len(tri)}, "
                        f"{len(b2)} boundary edges left) for the volume only")
    holes_closed = bool(len(boundary) > 0 and len(b2) == 0)
    vol, com, inertia = polyhedron_mass_properties(cp, ct)
    if vol < 0:                     # wound inwards (e.g. a leftHanded mesh read as right-handed)
        ct = ct[:, ::-1].copy()
        vol, com, inertia = polyhedron_mass_properties(cp, ct)
        messages.append("surface is wound inwards: measured with the winding reversed")
    return ExactMassProperties(
        volume=vol, center_of_mass=com, inertia=inertia, surface_area=area,
        boundary_edges=int(len(boundary)), nonmanifold_edges=int(len(nonmanifold)), holes=holes,
        closed=bool(len(boundary) == 0 and len(nonmanifold) == 0), holes_closed=holes_closed,
        added_triangles=added, closed_triangles=ct, closed_points=cp, method=method,
        pymeshlab_volume=pml_vol, messages=tuple(messages))


# --------------------------------------------------------------------------------------------
# voxelisation: inside test by ray parity on a grid
# --------------------------------------------------------------------------------------------

#: sub-voxel shift of every grid (fractions of a cube); zero: exact ties are broken symbolically
_JITTER = np.zeros(3)


def _edge_function(p: np.ndarray, ia: np.ndarray, ib: np.ndarray, qx: np.ndarray, qy: np.ndarray
                   ) -> np.ndarray:
    """2D orientation of query (qx, qy) against edge ia -> ib, exactly antisymmetric in (ia, ib),
    with zeros broken by a symbolic perturbation of the query (so shared edges are watertight)."""
    swap = ia > ib
    a = np.where(swap, ib, ia)
    b = np.where(swap, ia, ib)
    ax, ay = p[a, 0], p[a, 1]
    dx, dy = p[b, 0] - ax, p[b, 1] - ay
    e = dx * (qy - ay) - dy * (qx - ax)
    # query perturbed by (eps, eps²): first order -dy*eps, then dx*eps²
    tie = np.where(dy != 0, -np.sign(dy), np.sign(dx))
    e = np.where(e == 0, tie * np.finfo(float).tiny, e)
    return np.where(swap, -e, e)


def voxelize_inside(points: np.ndarray, triangles: np.ndarray, origin: np.ndarray,
                    shape: tuple[int, int, int], voxel_size: float) -> np.ndarray:
    """Grid indices (N, 3) int64 of the cube centres origin + voxel_size*(i, j, k) inside a closed surface.

    Ray parity along the grid's last axis: every triangle is intersected with the grid columns
    its (x, y) footprint covers (vectorised over all triangle/column pairs), crossings are
    counted below each centre by a histogram + cumulative sum. Exact ties (a column through an
    edge or vertex) are broken by a symbolic perturbation, so a closed surface is watertight.
    points: (V, 3) float64 in the grid's frame; triangles: (T, 3) int
    """
    p = np.asarray(points, dtype=np.float64)
    tri = np.asarray(triangles, dtype=np.int64)
    h = float(voxel_size)
    nx, ny, nz = (int(s) for s in shape)
    o = np.asarray(origin, dtype=np.float64)
    tp = p[tri]                                                    # (T, 3, 3)
    ix0 = np.clip(np.ceil((tp[:, :, 0].min(axis=1) - o[0]) / h), 0, nx).astype(np.int64)
    ix1 = np.clip(np.floor((tp[:, :, 0].max(axis=1) - o[0]) / h), -1, nx - 1).astype(np.int64)
    iy0 = np.clip(np.ceil((tp[:, :, 1].min(axis=1) - o[1]) / h), 0, ny).astype(np.int64)
    iy1 = np.clip(np.floor((tp[:, :, 1].max(axis=1) - o[1]) / h), -1, ny - 1).astype(np.int64)
    cx = np.maximum(ix1 - ix0 + 1, 0)
    cy = np.maximum(iy1 - iy0 + 1, 0)
    count = cx * cy
    total = int(count.sum())
    if total == 0:
        return np.zeros((0, 3), dtype=np.int64)
    t_id = np.repeat(np.arange(len(tri)), count)
    local = np.arange(total) - np.repeat(np.cumsum(count) - count, count)
    ncx = cx[t_id]
    gx = ix0[t_id] + local % ncx
    gy = iy0[t_id] + local // ncx
    qx = o[0] + h * gx
    qy = o[1] + h * gy
    v0, v1, v2 = tri[t_id, 0], tri[t_id, 1], tri[t_id, 2]
    w0 = _edge_function(p, v1, v2, qx, qy)                         # weight of v0
    w1 = _edge_function(p, v2, v0, qx, qy)
    w2 = _edge_function(p, v0, v1, qx, qy)
    hit = ((w0 > 0) & (w1 > 0) & (w2 > 0)) | ((w0 < 0) & (w1 < 0) & (w2 < 0))
    s = w0 + w1 + w2
    hit &= s != 0
    w0, w1, w2, s = w0[hit], w1[hit], w2[hit], s[hit]
    zh = (w0 * p[v0[hit], 2] + w1 * p[v1[hit], 2] + w2 * p[v2[hit], 2]) / s
    col = gx[hit] * ny + gy[hit]
    # crossing strictly below centre k  <=>  k >= floor((zh - oz)/h) + 1
    bins = np.clip(np.floor((zh - o[2]) / h) + 1, 0, nz).astype(np.int64)
    hist = np.bincount(col * (nz + 1) + bins, minlength=nx * ny * (nz + 1))
    parity = (hist.reshape(nx * ny, nz + 1)[:, :nz] & 1).astype(np.uint8)
    inside = (np.cumsum(parity, axis=1, dtype=np.uint8) & 1).astype(bool)
    flat = np.flatnonzero(inside.reshape(-1))
    k = flat % nz
    c = flat // nz
    return np.stack([c // ny, c % ny, k], axis=1).astype(np.int64)


def _grid_for(points: np.ndarray, voxel_size: float) -> tuple[np.ndarray, tuple, np.ndarray]:
    """An axis-aligned grid of cubes covering points, rays along the longest box axis.

    Returns (origin (3,) in the permuted frame, shape, perm) where perm orders the world axes so
    that the last one is the longest. n = ceil(extent / h) cubes per axis, centred on the box (so
    a box whose sides are multiples of h is cut exactly). Columns through vertices or edges are
    resolved by the symbolic perturbation of voxelize_inside.
    """
    lo = points.min(axis=0)
    hi = points.max(axis=0)
    ext = hi - lo
    perm = np.argsort(ext, kind="stable")
    h = float(voxel_size)
    n = np.maximum(np.ceil(ext[perm] / h - 1e-9).astype(np.int64), 1)
    origin = lo[perm] + 0.5 * (ext[perm] - (n - 1) * h) + _JITTER * h
    return origin, tuple(int(v) for v in n), perm


# --------------------------------------------------------------------------------------------
# per-segment nearest-face assignment
# --------------------------------------------------------------------------------------------

def _surface_samples(points: np.ndarray, tri: np.ndarray, labels: np.ndarray, spacing: float
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Dense labelled samples on the triangles, at most ~spacing apart: (N, 3) points, (N,) labels.

    Each triangle of longest edge L is split into n = ceil(L / spacing) rows and sampled at the
    centroids of its upright sub-triangles (n(n+1)/2 points, all strictly inside the triangle).
    """
    tp = points[tri]
    edge = np.linalg.norm(tp - np.roll(tp, 1, axis=1), axis=2).max(axis=1)
    n = np.clip(np.ceil(edge / spacing), 1, 64).astype(np.int64)
    out_p, out_l = [], []
    for level in np.unique(n):                                  # few distinct levels
        sel = np.flatnonzero(n == level)
        i, j = np.meshgrid(np.arange(level), np.arange(level), indexing="ij")
        keep = (i + j) < level
        u = (i[keep] + 1.0 / 3.0) / level
        v = (j[keep] + 1.0 / 3.0) / level
        bary = np.stack([1.0 - u - v, u, v], axis=1)            # (m, 3)
        pts = np.einsum("mk,tkd->tmd", bary, tp[sel])           # (t, m, 3)
        out_p.append(pts.reshape(-1, 3))
        out_l.append(np.repeat(labels[sel], len(bary)))
    return np.concatenate(out_p), np.concatenate(out_l)


def _label_cells(idx: np.ndarray, shape: tuple, origin: np.ndarray, h: float,
                 samples: np.ndarray, sample_labels: np.ndarray) -> np.ndarray:
    """Segment (N,) of the surface nearest to each grid cell idx (N, 3), at grid resolution.

    Cells holding surface samples (samples/origin in the grid's frame) take the label of the
    sample nearest their centre; every other cell takes the label of the nearest such surface
    cell (exact Euclidean distance transform, scipy.ndimage), so the cut between two segments
    inside the body is placed to within about one cube of the true equidistant surface.
    """
    from scipy import ndimage

    if len(idx) == 0:
        return np.zeros(0, dtype=np.int64)
    shape = tuple(int(v) for v in shape)
    cell = np.rint((samples - origin) / h).astype(np.int64)
    # samples on the grid's outer faces may round half a cube out: clamp them back; samples
    # far outside (outside a segment box's padded grid) are dropped
    hi = np.asarray(shape) - 1
    ok = np.all((cell >= -1) & (cell <= hi + 1), axis=1)
    cell, lab, smp = np.clip(cell[ok], 0, hi), sample_labels[ok], samples[ok]
    if len(cell) == 0:
        raise TopologyError("no surface sample falls in the voxel grid")
    flat = np.ravel_multi_index(cell.T, shape)
    d2 = ((smp - (origin + h * cell)) ** 2).sum(axis=1)
    order = np.lexsort((d2, flat))                               # per cell, nearest sample first
    flat, lab = flat[order], lab[order]
    first = np.concatenate([[True], flat[1:] != flat[:-1]])
    feat_flat, feat_lab = flat[first], lab[first]
    label_grid = np.full(int(np.prod(shape)), -1, dtype=np.int32)
    label_grid[feat_flat] = feat_lab
    label_grid = label_grid.reshape(shape)
    near = ndimage.distance_transform_edt(label_grid < 0, return_distances=False,
                                          return_indices=True)
    nearest = tuple(near[k][idx[:, 0], idx[:, 1], idx[:, 2]] for k in range(3))
    return label_grid[nearest].astype(np.int64)


# --------------------------------------------------------------------------------------------
# inertia helpers
# --------------------------------------------------------------------------------------------

def principal_inertia(inertia: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Principal moments ascending (..., 3) and axes (..., 3, 3) (columns, right-handed)."""
    w, v = np.linalg.eigh(np.asarray(inertia, dtype=np.float64))
    det = np.linalg.det(v)
    v[..., :, 2] *= np.where(det < 0, -1.0, 1.0)[..., None]
    return w, v


def _min_rectangle(q2: np.ndarray) -> tuple[float, np.ndarray]:
    """Minimum-area enclosing rectangle of 2D points (rotating calipers over hull edges):
    (area, unit direction (2,) of one side)."""
    from scipy.spatial import ConvexHull, QhullError

    try:
        hull = q2[ConvexHull(q2).vertices]
    except (QhullError, ValueError):                            # degenerate: collinear / too few
        return 0.0, np.array([1.0, 0.0])
    e = np.roll(hull, -1, axis=0) - hull
    e = e / np.maximum(np.linalg.norm(e, axis=1, keepdims=True), 1e-300)
    u = hull @ e.T                                              # (hull, edges)
    v = hull @ np.stack([-e[:, 1], e[:, 0]], axis=1).T
    area = np.ptp(u, axis=0) * np.ptp(v, axis=0)
    best = int(np.argmin(area))
    return float(area[best]), e[best]


def oriented_boxes(points: np.ndarray, triangles: np.ndarray, triangle_labels: np.ndarray,
                   groups: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Small oriented bounding box of the vertices of each segment's triangles.

    One box axis is a principal (PCA) axis of the vertices; the other two come from the
    minimum-area rectangle of the vertices projected along it (rotating calipers); of the three
    choices the box of least volume is kept (minimal for a box with distinct principal axes,
    near minimal in general).
    points: (V, 3); triangles: (T, 3) int; triangle_labels: (T,) int
    Returns centres (S, 3), axes (S, 3, 3) (columns, right-handed), extents (S, 3) full edge lengths.
    Empty segments get a zero box at the origin.
    """
    tri = np.asarray(triangles, dtype=np.int64)
    labels = np.asarray(triangle_labels, dtype=np.int64)
    centres = np.zeros((groups, 3))
    axes = np.tile(np.eye(3), (groups, 1, 1))
    extents = np.zeros((groups, 3))
    for g in range(groups):                                     # loop over segments (few)
        q = points[np.unique(tri[labels == g])]
        if len(q) == 0:
            continue
        m = q.mean(axis=0)
        _, _, vt = np.linalg.svd(q - m, full_matrices=False)
        pca = vt.T if vt.shape[0] == 3 else np.eye(3)
        best = None
        for k in range(3):                                      # fixed PCA axis
            a = pca[:, k]
            b1, b2 = pca[:, (k + 1) % 3], pca[:, (k + 2) % 3]
            q2 = np.stack([(q - m) @ b1, (q - m) @ b2], axis=1)
            area, d = _min_rectangle(q2)
            u = d[0] * b1 + d[1] * b2
            r = np.stack([u, np.cross(a, u), a], axis=1)
            loc = (q - m) @ r
            vol = float(np.prod(np.ptp(loc, axis=0)))
            if best is None or vol < best[0] - 1e-15 * max(abs(vol), 1e-300):
                best = (vol, r)
        r = best[1]
        if np.linalg.det(r) < 0:
            r[:, 2] *= -1
        loc = (q - m) @ r
        lo, hi = loc.min(axis=0), loc.max(axis=0)
        centres[g] = m + r @ (0.5 * (lo + hi))
        axes[g] = r
        extents[g] = hi - lo
    return centres, axes, extents


# --------------------------------------------------------------------------------------------
# mass model
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class MassModel:
    """Segment masses of a body from its first frame.

    method: the estimator (a key of METHODS)
    voxel_size: cube edge, m; density: kg/m³
    masses: (S,) kg; volumes: (S,) m³; voxel_counts: (S,) int64
    coms: (S, 3) m, first-frame centre of mass of each segment
    inertia: (S, 3, 3) kg·m² about each segment's COM (world axes)
    principal_moments: (S, 3) kg·m² ascending; principal_axes: (S, 3, 3), columns
    box_centers, box_axes, box_extents: (S, 3), (S, 3, 3), (S, 3): each segment's small oriented
        bounding box (oriented_boxes; axes are columns, extents full edge lengths)
    total_mass: kg (the sum of the segment masses); body_com: (3,) m; body_inertia: (3, 3) kg·m²
    voxel_volume: m³ (sum of segment volumes); exact: the ExactMassProperties reference
    volume_error: (voxel_volume - exact.volume) / exact.volume
    cube_centres: (N, 3) m, the counted cubes; cube_labels: (N,) the segment of each (the
        per-frame COM rule carries them, usd_retarget.com)
    """

    method: str
    voxel_size: float
    density: float
    masses: np.ndarray
    volumes: np.ndarray
    voxel_counts: np.ndarray
    coms: np.ndarray
    inertia: np.ndarray
    principal_moments: np.ndarray
    principal_axes: np.ndarray
    box_centers: np.ndarray
    box_axes: np.ndarray
    box_extents: np.ndarray
    total_mass: float
    body_com: np.ndarray
    body_inertia: np.ndarray
    voxel_volume: float
    exact: ExactMassProperties
    volume_error: float
    cube_centres: np.ndarray | None = None
    cube_labels: np.ndarray | None = None

    @property
    def segment_count(self) -> int:
        return int(self.masses.shape[0])

    @property
    def exact_volume(self) -> float:
        return float(self.exact.volume)


def default_voxel_size(volume: float, surface_area: float, extent: np.ndarray) -> float:
    """First-guess cube edge (m): the smaller of a count rule and a thickness rule.

    Count rule: about 40 000 cubes inside the body, h = (V / 40000)^(1/3).
    Thickness rule: h = (V / A) / 4, a quarter of the mean thickness of the body (V/A is a third of
    a sphere's radius), so thin limbs still get several cubes across.
    """
    v = abs(float(volume))
    if v <= 0:
        return float(np.max(extent)) / 64.0 if np.max(extent) > 0 else 1.0
    h_count = (v / 40000.0) ** (1.0 / 3.0)
    h_thick = v / max(float(surface_area), 1e-300) / 4.0
    return float(min(h_count, h_thick))


def voxel_cubes(points: np.ndarray, triangles: np.ndarray, labels: np.ndarray, closed_points: np.ndarray,
                closed_triangles: np.ndarray, voxel_size: float) -> tuple[np.ndarray, np.ndarray]:
    """The global-grid voxel rule: (centres (N, 3), segment label (N,)) of the cubes inside a body.

    One axis-aligned grid of cubes covers the closed surface (closed_points, closed_triangles);
    each inside cube goes to the segment owning the surface sample nearest to it (samples of
    points/triangles/labels), so the segments partition the voxelised body exactly. The mass
    step uses it on the first frame, com.voxel_segment_coms on every frame.
    """
    origin, shape, perm = _grid_for(closed_points, voxel_size)
    idx = voxelize_inside(closed_points[:, perm], closed_triangles, origin, shape, voxel_size)
    samples, sample_labels = _surface_samples(points, triangles, labels, 0.5 * voxel_size)
    lab = _label_cells(idx, shape, origin, voxel_size, samples[:, perm], sample_labels)
    centres = np.empty((len(idx), 3))
    centres[:, perm] = origin + voxel_size * idx
    return centres, lab


def surface_centroids(points: np.ndarray, triangles: np.ndarray, labels: np.ndarray, groups: int) -> np.ndarray:
    """Area-weighted centroid of each segment's triangles: (groups, 3) (the COM of a segment
    that gets no cube)."""
    tp = points[triangles]
    area = 0.5 * np.linalg.norm(np.cross(tp[:, 1] - tp[:, 0], tp[:, 2] - tp[:, 0]), axis=1)
    cen = tp.mean(axis=1)
    a_sum = np.bincount(labels, weights=area, minlength=groups)
    fb = np.stack([np.bincount(labels, weights=area * cen[:, k], minlength=groups) for k in range(3)], 1)
    return fb / np.maximum(a_sum, 1e-300)[:, None]


def _voxel_global(points: np.ndarray, tri: np.ndarray, labels: np.ndarray, groups: int,
                  exact: ExactMassProperties, voxel_size: float
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Global-grid voxel method (voxel_cubes on the mass step's closed surface): one grid of
    cubes over the whole body; every inside cube is assigned to exactly one segment."""
    return voxel_cubes(points, tri, labels, exact.closed_points, exact.closed_triangles, voxel_size)


def _voxel_obb(points: np.ndarray, tri: np.ndarray, labels: np.ndarray, groups: int,
               exact: ExactMassProperties, voxel_size: float
               ) -> tuple[np.ndarray, np.ndarray]:
    """The paper's literal procedure: each segment's own small oriented bounding box
    (oriented_boxes, grown by BOX_MARGIN of its longest side, since the part of the body nearest
    to a segment's faces can bulge past its surface box at the cuts) is cut into cubes aligned
    with the box; a cube counts for the segment when its centre is inside the body and nearest
    to that segment's faces (nearest-surface labels on the box grid padded by another quarter
    of the box, so faces just outside compete too). Grids of different segments differ, so the
    segment volumes partition the body only up to the voxel resolution at the cuts (see
    "voxel" for an exact partition)."""
    bc, ba, be = oriented_boxes(points, tri, labels, groups)
    samples, sample_labels = _surface_samples(points, tri, labels, 0.5 * voxel_size)
    cp, ct = exact.closed_points, exact.closed_triangles
    h = float(voxel_size)
    jitter = _JITTER * h
    all_c, all_l = [], []
    for g in range(groups):                                     # loop over segments (few)
        if be[g].max() <= 0:
            continue
        r = ba[g]
        half = 0.5 * be[g] + 0.5 * h + BOX_MARGIN * be[g].max()   # counting box
        pad = half + 0.25 * be[g].max()                         # labelling grid
        n = np.maximum(np.ceil(2 * pad / h).astype(np.int64), 1)
        origin = -0.5 * (n - 1) * h + jitter
        local = (cp - bc[g]) @ r                                # body in the box frame
        idx = voxelize_inside(local, ct, origin, tuple(int(v) for v in n), h)
        c_loc = origin + h * idx
        in_box = np.all(np.abs(c_loc) <= half, axis=1)
        idx, c_loc = idx[in_box], c_loc[in_box]
        lab = _label_cells(idx, tuple(int(v) for v in n), origin, h,
                           (samples - bc[g]) @ r, sample_labels)
        keep = lab == g
        all_c.append(c_loc[keep] @ r.T + bc[g])
        all_l.append(np.full(int(keep.sum()), g, dtype=np.int64))
    if not all_c:
        return np.zeros((0, 3)), np.zeros(0, dtype=np.int64)
    return np.concatenate(all_c), np.concatenate(all_l)


#: mass estimators: name -> function(points, triangles, labels, groups, exact, voxel_size)
#:   returning (cube centres (N, 3), segment of each cube (N,))
METHODS: dict[str, Callable] = {
    "voxel": _voxel_global,
    "voxel_obb": _voxel_obb,
}


def _triangles_of(topology_or_triangles) -> np.ndarray:
    if isinstance(topology_or_triangles, Topology):
        return np.asarray(topology_or_triangles.triangles, dtype=np.int64)
    tri = np.asarray(topology_or_triangles, dtype=np.int64)
    if tri.ndim != 2 or tri.shape[1] != 3:
        raise TopologyError(f"triangles must have shape (T, 3), got {tri.shape}")
    return tri


def _from_cubes(centres: np.ndarray, lab: np.ndarray, groups: int, h: float, density: float,
                fallback_coms: np.ndarray) -> dict:
    """Per-segment mass, volume, count, COM and inertia from cube centres."""
    cube = h ** 3
    counts = np.bincount(lab, minlength=groups).astype(np.int64)
    volumes = counts * cube
    masses = density * volumes
    safe = np.maximum(counts, 1)
    sums = np.stack([np.bincount(lab, weights=centres[:, k], minlength=groups) for k in range(3)], 1)
    coms = np.where(counts[:, None] > 0, sums / safe[:, None], fallback_coms)
    r = centres - coms[lab]
    outer = np.stack([np.bincount(lab, weights=r[:, a] * r[:, b], minlength=groups)
                      for a in range(3) for b in range(3)], axis=1).reshape(groups, 3, 3)
    m_cube = density * cube
    trace = np.trace(outer, axis1=1, axis2=2)
    inertia = m_cube * (trace[:, None, None] * np.eye(3) - outer)
    inertia += (masses * h * h / 6.0)[:, None, None] * np.eye(3)   # each cube's own inertia
    return dict(counts=counts, volumes=volumes, masses=masses, coms=coms, inertia=inertia)


def segment_masses(points: np.ndarray, topology, triangle_labels: np.ndarray,
                   voxel_size: float | None = None, density: float = 1000.0,
                   total_mass: float | None = None, method: str = "voxel",
                   exact: ExactMassProperties | None = None, segment_count: int | None = None,
                   tolerance: float = DEFAULT_VOLUME_TOLERANCE, max_refinements: int = 6,
                   max_cubes: float = 3e6, **options) -> MassModel:
    """Mass, volume, COM and inertia of each segment of a body, by counting cubes.

    points: (V, 3) float64 first-frame positions in metres
    topology: a Topology or triangles (T, 3) int; triangle_labels: (T,) int segment of each triangle
    voxel_size: cube edge in m; None picks default_voxel_size(), snapped to a whole number of
        cubes across the body's shortest side, and refines it (×0.8, up to max_refinements
        times, while the body holds at most max_cubes cubes) until the voxel volume is within
        `tolerance` of the exact one; the size with the smallest error is kept
    density: kg/m³; total_mass: kg, when given the density is total_mass / voxel volume
    method: a key of METHODS ("voxel": one global grid, an exact partition; "voxel_obb": one
        oriented grid per segment box, the paper's literal procedure)
    exact: a precomputed exact_mass_properties(points, triangles) (computed when None)
    Unknown options are warned about and ignored.
    """
    for key in options:
        warnings.warn(f"segment_masses: unknown option {key!r} ignored", stacklevel=2)
    if method not in METHODS:
        raise ValueError(f"segment_masses: unknown method {method!r}; choose from {sorted(METHODS)}")
    p = np.ascontiguousarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise TopologyError(f"points must have shape (V, 3), got {p.shape}")
    tri = _triangles_of(topology)
    labels = np.asarray(triangle_labels, dtype=np.int64).reshape(-1)
    if labels.shape[0] != tri.shape[0]:
        raise TopologyError(f"{labels.shape[0]} triangle labels for {tri.shape[0]} triangles")
    if labels.size and labels.min() < 0:
        raise TopologyError("negative triangle label")
    groups = int(segment_count) if segment_count is not None else int(labels.max()) + 1
    if labels.size and labels.max() >= groups:
        raise TopologyError(f"triangle label {int(labels.max())} >= segment count {groups}")
    if exact is None:
        exact = exact_mass_properties(p, tri)
    if exact.volume <= 0:
        raise TopologyError(f"enclosed volume is {exact.volume:.3g} m³: the surface bounds no solid")
    if total_mass is not None and total_mass <= 0:
        raise ValueError(f"total_mass must be positive, got {total_mass}")
    if density <= 0:
        raise ValueError(f"density must be positive, got {density}")

    estimator = METHODS[method]
    auto = voxel_size is None
    if auto:
        h0 = default_voxel_size(exact.volume, exact.surface_area, np.ptp(p, axis=0))
        # snap to a whole number of cubes across the shortest side of the body's box (a box
        # aligned with the grid is then cut exactly along that side); refine by 0.8 per step
        shortest = float(np.ptp(exact.closed_points, axis=0).min())
        sizes = [h0 * 0.8 ** k for k in range(max_refinements + 1)]
        if shortest > 0:
            sizes = [shortest / np.ceil(shortest / hk - 1e-9) for hk in sizes]
    else:
        sizes = [float(voxel_size)]
    if sizes[0] <= 0:
        raise ValueError(f"voxel_size must be positive, got {sizes[0]}")
    best = None
    for h in sizes:
        if auto and best is not None and exact.volume / h ** 3 > max_cubes:
            break                                       # too fine: keep the best so far
        centres, lab = estimator(p, tri, labels, groups, exact, h)
        vvol = len(centres) * h ** 3
        err = (vvol - exact.volume) / exact.volume
        if best is None or abs(err) < abs(best[0]):
            best = (err, h, centres, lab, vvol)
        if abs(err) <= tolerance:
            break
    err, h, centres, lab, vvol = best
    if auto and abs(err) > 2 * tolerance:
        warnings.warn(f"segment_masses: voxel volume error {err:.2%} at the default voxel size "
                      f"{h:.3g} m", stacklevel=2)
    if total_mass is not None:
        density = float(total_mass) / vvol if vvol > 0 else float(density)

    seg = _from_cubes(centres, lab, groups, h, float(density), surface_centroids(p, tri, labels, groups))
    empty = np.flatnonzero(seg["counts"] == 0)
    if empty.size:
        warnings.warn(f"segment_masses: segments {empty.tolist()} got no cube at voxel size {h:.3g} m "
                      f"(mass 0, COM = surface centroid)", stacklevel=2)
    moments, axes = principal_inertia(seg["inertia"])
    bc, ba, be = oriented_boxes(p, tri, labels, groups)

    total = float(seg["masses"].sum())
    if total > 0:
        body_com = (seg["masses"][:, None] * seg["coms"]).sum(axis=0) / total
    else:
        body_com = exact.center_of_mass.copy()
    d = seg["coms"] - body_com                                  # parallel-axis theorem
    body_inertia = seg["inertia"].sum(axis=0) + (
        seg["masses"][:, None, None] * ((d * d).sum(axis=1)[:, None, None] * np.eye(3)
                                        - d[:, :, None] * d[:, None, :])).sum(axis=0)
    return MassModel(
        method=method, voxel_size=h, density=float(density), masses=seg["masses"],
        volumes=seg["volumes"], voxel_counts=seg["counts"], coms=seg["coms"],
        inertia=seg["inertia"], principal_moments=moments, principal_axes=axes,
        box_centers=bc, box_axes=ba, box_extents=be, total_mass=total, body_com=body_com,
        body_inertia=body_inertia, voxel_volume=float(seg["volumes"].sum()), exact=exact,
        volume_error=float((seg["volumes"].sum() - exact.volume) / exact.volume),
        cube_centres=centres, cube_labels=lab)

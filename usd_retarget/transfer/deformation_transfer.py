"""The per-frame transfer (paper §4): the factored system (TransferSystem), transfer_animation with its global placement, its result, timings and metrics.

**Transfer** (paper §4, :func:`transfer_animation`).  For every source frame the source
deformation gradients S_j (rest → frame) are carried through the correspondence and the
target vertices solve   min Σ_(j,k) in pairs |T_k(x) - S_j|_F².   The unknowns are the
target vertices plus one fourth vertex per target triangle; the fourth vertices couple
only with their own triangle, so they are eliminated exactly (a diagonal Schur
complement) and the vertex system is factored once (``scipy.sparse.linalg.splu``) and
back-substituted for all frames.  The solve leaves translation free; one vertex per
connected component is pinned and then **global placement** sets the translation:

    centroid_target(t) = centroid_target(rest) + s * (centroid_source(t) - centroid_source(rest))

with centroids the centres of volume of the solids the surfaces bound (divergence theorem;
the vertex mean for a surface that encloses no volume), so the target's body COM travels
like the source's whatever the two meshes' vertex densities, and s the ratio of the rest meshes' heights along
the up axis (``placement_scale="height"``, default) or of their bounding-box diagonals
(``"diagonal"``).  A target with several connected components moves each component's
centroid by the same displacement.
"""

from __future__ import annotations

import dataclasses
import pathlib
import time
import warnings
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.csgraph as csgraph

from ..errors import TopologyError
from .correspondence import (
    Correspondence,
    CorrespondenceOptions,
    _bbox_diagonal,
    _key_matches,
    _options,
    _Progress,
    _try_cache,
    compute_correspondence,
)
from .gradients import _factor_spd, _inverse_frames, deformation_gradients, deformation_matrix
from ..geometry.mesh import (
    boundary_and_nonmanifold_edges,
    signed_volume,
    tetra_moments,
    triangle_normals,
    unique_edges,
    vertex_adjacency,
)


# --------------------------------------------------------------------------- dataclasses


@dataclass(frozen=True)
class TransferMetrics:
    """Per-frame quality figures of a transfer; every array is (frames,) float64.

    residual: Σ over pairs |T_target - S_source|_F², the least-squares objective at the solution
    residual_rms: sqrt(residual / pairs)
    inverted_fraction: fraction of target triangles whose deformation gradient from the rest
        (built with the solved fourth vertex) has det <= 0, i.e. whose normal points against
        the target rest normal carried along by the transferred deformation
    volume_ratio: signed enclosed volume / that of the target rest mesh
    max_edge_ratio, min_edge_ratio: largest and smallest edge length / rest edge length
    """

    residual: np.ndarray
    residual_rms: np.ndarray
    inverted_fraction: np.ndarray
    volume_ratio: np.ndarray
    max_edge_ratio: np.ndarray
    min_edge_ratio: np.ndarray

    def ranges(self) -> dict:
        """{metric: [min, max]} over frames, JSON-able."""
        return {f.name: [float(np.min(getattr(self, f.name))), float(np.max(getattr(self, f.name)))]
                for f in dataclasses.fields(self)}


@dataclass(frozen=True)
class TransferTimings:
    """Seconds per stage: correspondence (0 when reused), factorisation, frames (all)."""

    correspondence: float
    factorisation: float
    frames: float
    frame_count: int

    @property
    def per_frame(self) -> float:
        return self.frames / max(self.frame_count, 1)


@dataclass(frozen=True)
class TransferResult:
    """Target animation made by deformation transfer.

    points: (frames, target vertices, 3) float64, in the target's units and frame
    correspondence: the triangle correspondence used
    metrics: per-frame TransferMetrics
    timings: TransferTimings
    placement_scale: s of the global-placement rule (module docstring)
    warnings: messages about irregular meshes (also issued with warnings.warn)
    correspondence_reused: True when it came from the caller or a cache file
    """

    points: np.ndarray
    correspondence: Correspondence
    metrics: TransferMetrics
    timings: TransferTimings
    placement_scale: float
    warnings: tuple = ()
    correspondence_reused: bool = False

    def summary(self) -> dict:
        """JSON-able figures for a report file."""
        return {
            "frames": int(self.points.shape[0]),
            "target_vertices": int(self.points.shape[1]),
            "correspondence_method": self.correspondence.method,
            "correspondence_size": len(self.correspondence),
            "correspondence_key": self.correspondence.key,
            "correspondence_reused": bool(self.correspondence_reused),
            "correspondence_stats": self.correspondence.stats,
            "placement_scale": float(self.placement_scale),
            "seconds": {"correspondence": self.timings.correspondence,
                        "factorisation": self.timings.factorisation,
                        "frames": self.timings.frames, "per_frame": self.timings.per_frame},
            "metric_ranges": self.metrics.ranges(),
            "per_frame": {f.name: getattr(self.metrics, f.name).tolist()
                          for f in dataclasses.fields(self.metrics)},
            "warnings": list(self.warnings),
        }


# --------------------------------------------------------------------------- mesh checks


def mesh_irregularities(points: np.ndarray, triangles: np.ndarray, name: str) -> list[str]:
    """Messages about boundary / non-manifold edges, degenerate triangles, loose vertices, components."""
    out = []
    boundary, nonmanifold = boundary_and_nonmanifold_edges(triangles)
    if len(boundary):
        out.append(f"{name}: {len(boundary)} boundary edge(s) (the surface has holes)")
    if len(nonmanifold):
        out.append(f"{name}: {len(nonmanifold)} non-manifold edge(s) (shared by more than two triangles)")
    area2 = np.linalg.norm(triangle_normals(points, triangles, normalize=False), axis=1)
    diag = float(np.linalg.norm(np.ptp(points, axis=0))) if len(points) else 0.0
    degenerate = int(np.sum(area2 <= 1e-12 * max(diag, 1e-300) ** 2))
    if degenerate:
        out.append(f"{name}: {degenerate} degenerate (zero-area) triangle(s)")
    loose = len(points) - int(np.unique(triangles).size)
    if loose:
        out.append(f"{name}: {loose} vertex/vertices used by no triangle")
    n_comp, _ = csgraph.connected_components(vertex_adjacency(triangles, len(points)), directed=False)
    if n_comp - loose > 1:
        out.append(f"{name}: {n_comp - loose} connected components")
    return out


# --------------------------------------------------------------------------- transfer system


class TransferSystem:
    """The factored least-squares system of §4 for one target rest mesh and one correspondence.

    Unknowns: target vertices (one pinned per connected component) and one fourth vertex per
    target triangle.  The fourth vertices are eliminated exactly (their block of the normal
    equations is diagonal), so the factorisation is of a (vertices, vertices) sparse matrix
    with the sparsity of the mesh's vertex adjacency.
    """

    def __init__(self, target_points: np.ndarray, target_triangles: np.ndarray,
                 pairs: np.ndarray, source_triangle_count: int, weighting: str = "none"):
        """weighting: "none" (Sumner & Popović: every pair counts once) or "area" (pairs weighted
        by target triangle area; it inverted more triangles on horse → camel)."""
        tp = np.asarray(target_points, dtype=np.float64)
        tt = np.asarray(target_triangles, dtype=np.int64)
        pairs = np.asarray(pairs, dtype=np.int64)
        self.n_v, self.n_t, self.n_s = len(tp), len(tt), int(source_triangle_count)
        self.pairs = pairs
        self.triangles = tt
        vinv, _ = _inverse_frames(tp, tt)
        a = deformation_matrix(tp, tt, vinv)
        rows = (3 * pairs[:, 1, None] + np.arange(3)).ravel()
        a_p = a[rows]                                             # (3P, Vt+Tt)
        if weighting == "area":
            area = np.linalg.norm(triangle_normals(tp, tt, normalize=False), axis=1)
            w = np.sqrt(np.repeat(area[pairs[:, 1]] / area.mean(), 3))
        elif weighting == "none":
            w = np.ones(len(rows))
        else:
            raise ValueError(f"weighting must be 'none' or 'area', not {weighting!r}")
        a_p = sp.diags(w) @ a_p
        n_comp, labels = csgraph.connected_components(vertex_adjacency(tt, self.n_v), directed=False)
        _, pinned = np.unique(labels, return_index=True)
        self.labels, self.n_comp = labels, n_comp
        free = np.ones(self.n_v, dtype=bool)
        free[pinned] = False
        self.free_v = np.flatnonzero(free)
        a_v = a_p[:, self.free_v].tocsc()
        a_q = a_p[:, self.n_v:].tocsc()
        counts = np.bincount(pairs[:, 1], minlength=self.n_t)
        if np.any(counts == 0):
            raise ValueError(f"{int(np.sum(counts == 0))} target triangle(s) have no correspondence pair")
        self.d = np.asarray(a_q.multiply(a_q).sum(axis=0)).ravel()  # diagonal of A_qᵀ A_q
        self.n_vq = (a_v.T @ a_q).tocsr()
        reduced = (a_v.T @ a_v) - self.n_vq @ sp.diags(1.0 / self.d) @ self.n_vq.T
        # right-hand sides straight from stacked source gradients (3Ts, k): select pair rows
        sel_rows = (3 * pairs[:, 0, None] + np.arange(3)).ravel()
        select = sp.csr_matrix((w, (np.arange(len(sel_rows)), sel_rows)),
                               shape=(len(sel_rows), 3 * self.n_s))
        self.select = select
        self.h_v = (a_v.T @ select).tocsr()
        self.h_q = (a_q.T @ select).tocsr()
        self.a_p = a_p
        t0 = time.perf_counter()
        self.lu = _factor_spd(reduced)
        self.factor_seconds = time.perf_counter() - t0

    def solve(self, gradients: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Target points for stacked source gradients.

        gradients: (k, Ts, 3, 3) source deformation gradients S for k frames
        Returns points (k, Vt, 3) (pinned vertices at 0), fourth vertices (k, Tt, 3) and the
        least-squares residual (k,) Σ |T - S|_F².
        """
        k = gradients.shape[0]
        # row 3t + j of the stacked right-hand side is column j of S_t; columns are (frame, xyz)
        b = gradients.transpose(1, 3, 0, 2).reshape(3 * self.n_s, k * 3)
        r_v, r_q = self.h_v @ b, self.h_q @ b
        v = self.lu.solve(r_v - self.n_vq @ (r_q / self.d[:, None]))
        q = (r_q - self.n_vq.T @ v) / self.d[:, None]
        x = np.zeros((self.n_v + self.n_t, k * 3))
        x[self.free_v] = v
        x[self.n_v:] = q
        resid = ((self.a_p @ x - self.select @ b) ** 2).reshape(-1, k, 3).sum(axis=(0, 2))
        x = x.reshape(-1, k, 3).transpose(1, 0, 2)
        return x[:, :self.n_v], x[:, self.n_v:], resid


# --------------------------------------------------------------------------- entry point


def _stage_label(mesh) -> str | None:
    """"file:prim" of a RestMesh read from a stage, else None."""
    label = ":".join(p for p in (getattr(mesh, "stage_path", ""), getattr(mesh, "prim_path", "")) if p)
    return label or None


def _mesh_arrays(mesh, name: str):
    """(points (V,3) float64, triangles (T,3) int64, up_axis or None, label) from RestMesh or tuple."""
    if hasattr(mesh, "points") and hasattr(mesh, "triangles"):
        label = _stage_label(mesh) or name
        return (np.asarray(mesh.points, dtype=np.float64), np.asarray(mesh.triangles, dtype=np.int64),
                getattr(mesh, "up_axis", None), label)
    points, triangles = mesh
    return (np.asarray(points, dtype=np.float64), np.asarray(triangles, dtype=np.int64), None, name)


def transfer_animation(source_points, source_rest, target_rest, markers=None,
                       correspondence: Correspondence | None = None, *,
                       method: str = "auto", options: CorrespondenceOptions | dict | None = None,
                       cache=None, progress=None, markers_path=None,
                       placement_scale: str = "height", up_axis: str | None = None,
                       frames_per_solve: int = 8, weighting: str = "none",
                       **extra) -> TransferResult:
    """Transfer a source animation onto a target rest mesh (Sumner & Popović 2004).

    source_points: (frames, Vs, 3) float64, or a MeshAnimation (its points; its topology must
        match the source rest)
    source_rest, target_rest: RestMesh, or (points (V, 3), triangles (T, 3)) tuples
    markers: (m, 2) [source vertex, target vertex]; needed (>= 4 non-coplanar) unless the
        meshes share vertex count and faces
    correspondence: a precomputed Correspondence to reuse (a key mismatch is warned about)
    cache: path of a .npz correspondence cache: reused when its key matches, else
        (re)computed and written there
    method, options, **extra: correspondence settings (see compute_correspondence); unknown
        keyword names are warned about
    progress: True (tqdm bars for correspondence iterations and frames), a callable
        (stage, done, total), or None/False for silence
    placement_scale: "height" (along up_axis) or "diagonal": s in the placement rule
    up_axis: "X", "Y" or "Z"; default the target RestMesh's, else "Y"
    frames_per_solve: frames back-substituted together (memory vs. speed)
    weighting: "none" (every correspondence pair counts once, as in the paper) or "area"
    Returns TransferResult with points (frames, Vt, 3) float64.
    """
    frames = np.asarray(getattr(source_points, "points", source_points))   # float32 or float64: never widened whole
    if not np.issubdtype(frames.dtype, np.floating):
        frames = frames.astype(np.float64)
    sp_, st, _, s_label = _mesh_arrays(source_rest, "source rest mesh")
    tp, tt, t_up, t_label = _mesh_arrays(target_rest, "target rest mesh")
    if frames.ndim == 2:
        frames = frames[None]
    if frames.ndim != 3 or frames.shape[-1] != 3:
        raise TopologyError(f"source animation points must be (frames, vertices, 3), not {frames.shape}")
    if frames.shape[1] != len(sp_):
        raise TopologyError(f"the source rest mesh has {len(sp_)} vertices but the source "
                            f"animation has {frames.shape[1]}", path=_stage_label(source_rest))
    anim_topology = getattr(source_points, "topology", None)
    if anim_topology is not None and not np.array_equal(anim_topology.triangles, st):
        raise TopologyError("the source animation's faces differ from the source rest mesh's",
                            path=_stage_label(source_rest))
    if placement_scale not in ("height", "diagonal"):
        raise ValueError(f"placement_scale must be 'height' or 'diagonal', not {placement_scale!r}")
    up_axis = (up_axis or t_up or "Y").upper()
    up = {"X": 0, "Y": 1, "Z": 2}[up_axis]

    notes = mesh_irregularities(sp_, st, s_label) + mesh_irregularities(tp, tt, t_label)
    for note in notes:
        warnings.warn(note, stacklevel=2)

    # ---- correspondence: given, cached, or computed
    t0 = time.perf_counter()
    reused = False
    opts = _options(options, extra)
    if correspondence is not None:
        pairs = np.asarray(correspondence.pairs)
        if (pairs.ndim != 2 or pairs.shape[1] != 2 or pairs.size == 0 or pairs.min() < 0
                or pairs[:, 0].max() >= len(st) or pairs[:, 1].max() >= len(tt)):
            raise TopologyError("the given correspondence does not fit these meshes "
                                f"({len(st)} source / {len(tt)} target triangles)")
        reused = True
    elif cache is not None and pathlib.Path(cache).exists():
        corr = _try_cache(cache, sp_, st, tp, tt, markers, method, opts, markers_path)
        if corr is not None:
            correspondence, reused = corr, True
    if correspondence is None:
        correspondence = compute_correspondence(sp_, st, tp, tt, markers, method=method,
                                                options=opts, progress=progress,
                                                markers_path=markers_path)
        if cache is not None:
            correspondence.save(cache)
    elif (markers is not None or correspondence.method == "identity") and \
            not _key_matches(correspondence, sp_, st, tp, tt, markers):
        warnings.warn("the given correspondence was computed for other meshes, markers or "
                      "options (key mismatch); using it anyway", stacklevel=2)
    t_corr = 0.0 if reused else time.perf_counter() - t0

    # ---- factor once
    t0 = time.perf_counter()
    system = TransferSystem(tp, tt, correspondence.pairs, len(st), weighting=weighting)
    t_factor = time.perf_counter() - t0

    # ---- frames
    t0 = time.perf_counter()
    n_f = len(frames)
    s_vinv, _ = _inverse_frames(sp_, st)
    edges, _ = unique_edges(tt)
    rest_len = np.linalg.norm(tp[edges[:, 1]] - tp[edges[:, 0]], axis=1)
    rest_len = np.where(rest_len > 0, rest_len, np.nan)
    rest_volume = float(signed_volume(tp, tt))
    scale = _placement_scale(sp_, tp, up, placement_scale)
    displacement = (_centres(frames, st) - _centres(sp_, st)) * scale         # (F, 3)
    tri_comp = system.labels[tt[:, 0]]
    comp_rest = _component_centres(tp, tt, tri_comp, system.labels, system.n_comp)

    out = np.empty((n_f, len(tp), 3))
    residual = np.empty(n_f)
    inverted = np.empty(n_f)
    volume = np.empty(n_f)
    max_edge = np.empty(n_f)
    min_edge = np.empty(n_f)
    bar = _Progress(progress, "frames", n_f)
    for start in range(0, n_f, max(int(frames_per_solve), 1)):
        chunk = slice(start, min(start + max(int(frames_per_solve), 1), n_f))
        grads = deformation_gradients(sp_, frames[chunk], st, s_vinv)
        pts, q, res = system.solve(grads)
        comp_now = _component_centres(pts, tt, tri_comp, system.labels, system.n_comp)
        shift = comp_rest[None] + displacement[chunk][:, None, :] - comp_now
        pts = pts + shift[:, system.labels]
        q = q + shift[:, tri_comp]
        out[chunk] = pts
        residual[chunk] = res
        v1 = pts[:, tt[:, 0]]
        normal = np.cross(pts[:, tt[:, 1]] - v1, pts[:, tt[:, 2]] - v1)
        inverted[chunk] = np.mean(np.einsum("fti,fti->ft", normal, q - v1) <= 0, axis=1)
        volume[chunk] = signed_volume(pts, tt) / rest_volume
        ratio = np.linalg.norm(pts[:, edges[:, 1]] - pts[:, edges[:, 0]], axis=2) / rest_len
        max_edge[chunk] = np.nanmax(ratio, axis=1)
        min_edge[chunk] = np.nanmin(ratio, axis=1)
        bar.update(pts.shape[0])
    bar.close()
    t_frames = time.perf_counter() - t0
    n_pairs = max(len(correspondence), 1)
    metrics = TransferMetrics(residual=residual, residual_rms=np.sqrt(residual / n_pairs),
                              inverted_fraction=inverted, volume_ratio=volume,
                              max_edge_ratio=max_edge, min_edge_ratio=min_edge)
    timings = TransferTimings(correspondence=t_corr, factorisation=t_factor, frames=t_frames,
                              frame_count=n_f)
    return TransferResult(points=out, correspondence=correspondence, metrics=metrics,
                          timings=timings, placement_scale=scale, warnings=tuple(notes),
                          correspondence_reused=reused)


def _centres(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Centre of volume (..., 3) of a surface (see :func:`_component_centres`)."""
    p = np.asarray(points)
    one = np.zeros(p.shape[-2], np.int64)
    return _component_centres(p, triangles, one[triangles[:, 0]], one, 1)[..., 0, :]


def _component_centres(points, triangles, tri_comp, vertex_comp, n_comp) -> np.ndarray:
    """Centre of volume of each connected component: (..., n_comp, 3) for points (..., V, 3).

    The tetrahedra are taken from each component's vertex mean, so the result moves exactly
    with a translation even for a surface with holes; a component that encloses no volume
    (an open sheet) uses its vertex mean.
    """
    p = np.asarray(points)                                   # each frame is widened to float64 alone
    lead = p.shape[:-2]
    flat = p.reshape((-1,) + p.shape[-2:])
    by_tri = sp.csr_matrix((np.ones(len(tri_comp)), (tri_comp, np.arange(len(tri_comp)))),
                           shape=(n_comp, len(tri_comp)))
    by_vert = sp.csr_matrix((np.ones(len(vertex_comp)), (vertex_comp, np.arange(len(vertex_comp)))),
                            shape=(n_comp, len(vertex_comp)))
    counts = np.asarray(by_vert.sum(axis=1)).reshape(-1)
    out = np.empty((flat.shape[0], n_comp, 3))
    for b in range(flat.shape[0]):
        frame = np.asarray(flat[b], dtype=np.float64)
        mean = (by_vert @ frame) / counts[:, None]
        vol, cen = tetra_moments(frame - mean[vertex_comp], triangles)
        total = by_tri @ vol
        scale = by_tri @ np.abs(vol)
        solid = (by_tri @ (vol[:, None] * cen)) / np.where(total == 0, 1.0, total)[:, None]
        ok = np.abs(total) > 1e-6 * np.maximum(scale, 1e-300)
        out[b] = mean + np.where(ok[:, None], solid, 0.0)
    return out.reshape(lead + (n_comp, 3))


def _placement_scale(source_points, target_points, up: int, rule: str) -> float:
    if rule == "height":
        s, t = np.ptp(source_points[:, up]), np.ptp(target_points[:, up])
    else:
        s, t = _bbox_diagonal(source_points), _bbox_diagonal(target_points)
    return float(t / s) if s > 0 else 1.0


__all__ = ["TransferMetrics", "TransferTimings", "TransferResult", "TransferSystem", "transfer_animation",
           "mesh_irregularities"]

"""Deformation transfer (Sumner & Popović 2004): copy a source mesh animation onto a target rest mesh.

Two stages, each a function over NumPy arrays:

1. **Correspondence** (paper §5, :func:`compute_correspondence`).  The source rest mesh is
   deformed toward the target rest mesh.  Marker vertices are hard constraints (eliminated
   from the unknowns, set to their target vertex positions); the free vertices and one
   "fourth vertex" per triangle minimise

       w_S Σ_adjacent |T_i - T_j|²  +  w_I Σ_i |T_i - I|²  +  w_C Σ_v |v - c_v|² / L²

   where T_i is triangle i's deformation gradient (fourth-vertex construction, below), c_v
   the closest *valid* point of the target (nearest target vertex or triangle centroid whose
   normal is within 90° of the deformed vertex normal, via ``scipy.spatial.cKDTree``), and
   L the target rest bounding-box diagonal (so the weights do not depend on units).  The
   first solve has w_C = 0; w_C then rises over the iterations (``closest_weights``).  Then
   triangles are paired whose centroids are close and whose normals agree within 90°,
   searching from every source triangle and from every target triangle: a many-to-many
   list of (source triangle, target triangle) pairs.  Every target triangle gets at least
   one pair (if none lies within ``match_radius``, its nearest compatible source triangle
   is taken) so that the transfer system is well posed.
   When source and target share vertex count and faces the correspondence is the identity
   and no markers are needed.

2. **Transfer** (paper §4, :func:`transfer_animation`).  For every source frame the source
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

Fourth-vertex construction: for a triangle (v1, v2, v3), v4 = v1 + (e1 × e2) / sqrt(|e1 × e2|)
with e1 = v2 - v1, e2 = v3 - v1, and V = [e1, e2, v4 - v1] (columns).  The deformation gradient
from a rest triangle V to a deformed one Ṽ is T = Ṽ V⁻¹, linear in the deformed vertices.

**Correspondence cache key**: sha256 over a version tag, the source rest points (float64)
and triangles (int64), the target rest points and triangles, the marker pairs (sorted
rows, int64) and the options (JSON with sorted keys, including ``method``).  Any change in
the rest meshes, the markers or the options changes the key; another animation of the
same source rest mesh onto the same target reuses the cached correspondence.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import pathlib
import time
import warnings
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import scipy.sparse as sp
import scipy.sparse.csgraph as csgraph
import scipy.sparse.linalg as spla
from scipy.spatial import cKDTree

from ..errors import MarkerError, TopologyError
from ..usd.files import atomic_path
from .markers import check_marker_spread, validate_markers
from ..geometry.mesh import (
    boundary_and_nonmanifold_edges,
    signed_volume,
    tetra_moments,
    triangle_adjacency,
    triangle_normals,
    unique_edges,
    vertex_adjacency,
)

KEY_VERSION = "usd-retarget/correspondence/v1"

# --------------------------------------------------------------------------- dataclasses

@dataclass(frozen=True)
class CorrespondenceOptions:
    """Settings of the §5 correspondence (defaults follow Sumner & Popović 2004).

    smoothness_weight: w_S; identity_weight: w_I
    closest_weights: w_C per iteration (one sparse factorisation each); 0 = no closest-point term
    closest_k: nearest target candidates examined per vertex for a valid closest point
    max_normal_angle: degrees; closest points and triangle pairs need normals within this angle
    match_k: nearest triangles examined per triangle when pairing
    match_radius: centroid distance limit for pairs, as a fraction of the target rest
        bounding-box diagonal
    match_cover: also pair each target triangle with every compatible source triangle whose
        centroid lies within the target triangle's circumscribing radius
    """

    smoothness_weight: float = 1.0
    identity_weight: float = 0.001
    closest_weights: tuple = (0.0, 1.0, 10.0, 100.0, 1000.0, 5000.0)
    closest_k: int = 8
    max_normal_angle: float = 90.0
    match_k: int = 16
    match_radius: float = 0.02
    match_cover: bool = False

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["closest_weights"] = [float(w) for w in self.closest_weights]
        return d


@dataclass(frozen=True)
class Correspondence:
    """Many-to-many triangle correspondence between a source and a target rest mesh.

    pairs: (pairs, 2) int64, rows [source triangle, target triangle]
    options: dict of the settings used (JSON-able, includes "method")
    key: sha256 hex digest of the inputs (see module docstring, :func:`correspondence_key`)
    deformed_source: (Vs, 3) float64 source rest deformed onto the target, or None (identity)
    stats: dict of figures (iterations, seconds, unmatched counts, fit distances)
    """

    pairs: np.ndarray
    options: dict
    key: str
    deformed_source: np.ndarray | None = None
    stats: dict = field(default_factory=dict)

    @property
    def method(self) -> str:
        return str(self.options.get("method", ""))

    def __len__(self) -> int:
        return int(self.pairs.shape[0])

    def save(self, path) -> pathlib.Path:
        """Write an .npz (atomically: temp file then os.replace); returns the path."""
        path = pathlib.Path(path)
        arrays = {"pairs": self.pairs.astype(np.int64),
                  "meta": np.array(json.dumps({"key": self.key, "options": self.options,
                                               "stats": self.stats, "version": KEY_VERSION}))}
        if self.deformed_source is not None:
            arrays["deformed_source"] = self.deformed_source
        with atomic_path(str(path.resolve()), suffix=".npz") as tmp:
            np.savez_compressed(tmp, **arrays)
        return path

    @classmethod
    def load(cls, path) -> "Correspondence":
        """Read a correspondence written by :meth:`save`."""
        with np.load(pathlib.Path(path), allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            deformed = z["deformed_source"] if "deformed_source" in z.files else None
            return cls(pairs=z["pairs"].astype(np.int64), options=meta["options"], key=meta["key"],
                       deformed_source=deformed, stats=meta.get("stats", {}))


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


# --------------------------------------------------------------------------- geometry

def fourth_vertices(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """v4 = v1 + (e1 × e2)/sqrt(|e1 × e2|) for points (..., V, 3): returns (..., T, 3)."""
    p = np.asarray(points, dtype=np.float64)
    v1 = p[..., triangles[:, 0], :]
    n = np.cross(p[..., triangles[:, 1], :] - v1, p[..., triangles[:, 2], :] - v1)
    length = np.linalg.norm(n, axis=-1, keepdims=True)
    return v1 + n / np.sqrt(np.maximum(length, 1e-300))


def _frames(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """[e1, e2, v4 - v1] as columns for points (..., V, 3): (..., T, 3, 3)."""
    p = np.asarray(points, dtype=np.float64)
    v1 = p[..., triangles[:, 0], :]
    e1 = p[..., triangles[:, 1], :] - v1
    e2 = p[..., triangles[:, 2], :] - v1
    n = np.cross(e1, e2)
    e3 = n / np.sqrt(np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-300))
    return np.stack([e1, e2, e3], axis=-1)


def _inverse_frames(points: np.ndarray, triangles: np.ndarray) -> tuple[np.ndarray, int]:
    """V⁻¹ per rest triangle (T, 3, 3); degenerate triangles get a pseudo-inverse. Also their count."""
    v = _frames(points, triangles)
    det = np.linalg.det(v)
    scale = np.einsum("tij,tij->t", v, v) ** 1.5
    bad = ~(np.abs(det) > 1e-12 * np.maximum(scale, 1e-300))
    vinv = np.empty_like(v)
    vinv[~bad] = np.linalg.inv(v[~bad])
    if bad.any():
        vinv[bad] = np.linalg.pinv(v[bad])
    return vinv, int(bad.sum())


def deformation_gradients(rest_points: np.ndarray, points: np.ndarray, triangles: np.ndarray,
                          rest_inverse: np.ndarray | None = None) -> np.ndarray:
    """T = Ṽ V⁻¹ per triangle from rest (V, 3) to points (..., V, 3): returns (..., T, 3, 3)."""
    if rest_inverse is None:
        rest_inverse, _ = _inverse_frames(rest_points, triangles)
    return _frames(points, triangles) @ rest_inverse


def deformation_matrix(rest_points: np.ndarray, triangles: np.ndarray,
                       rest_inverse: np.ndarray | None = None) -> sp.csr_matrix:
    """Sparse A (3T, V + T) with A @ X = stacked Tᵀ for unknowns X (V + T, 3).

    X holds the deformed vertices then one fourth vertex per triangle; row 3t + j of A @ X is
    row j of T_tᵀ (that is column j of T_t), T_t = Ṽ_t V_t⁻¹ with Ṽ_t = [x2-x1, x3-x1, x4-x1].
    """
    tri = np.asarray(triangles, dtype=np.int64)
    n_tri, n_vert = len(tri), len(rest_points)
    if rest_inverse is None:
        rest_inverse, _ = _inverse_frames(rest_points, tri)
    # row (t, j): coefficient of x_{k+1} is Vinv[t, k, j]; of x1 minus their sum
    coef = np.concatenate([-rest_inverse.sum(axis=1)[:, None, :], rest_inverse], axis=1)  # (T,4,3)
    cols4 = np.concatenate([tri, (n_vert + np.arange(n_tri))[:, None]], axis=1)          # (T,4)
    rows = (3 * np.arange(n_tri)[:, None, None] + np.arange(3)[None, None, :])            # (T,1,3)
    rows = np.broadcast_to(rows, (n_tri, 4, 3))
    cols = np.broadcast_to(cols4[:, :, None], (n_tri, 4, 3))
    return sp.csr_matrix((coef.ravel(), (rows.ravel(), cols.ravel())),
                         shape=(3 * n_tri, n_vert + n_tri))


def vertex_normals(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (V, 3) for points (V, 3)."""
    n = triangle_normals(points, triangles, normalize=False)
    rows = np.asarray(triangles, dtype=np.int64).T.ravel()
    cols = np.tile(np.arange(len(triangles)), 3)
    acc = sp.csr_matrix((np.ones(rows.size), (rows, cols)), shape=(len(points), len(triangles))) @ n
    return acc / np.maximum(np.linalg.norm(acc, axis=1, keepdims=True), 1e-300)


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


def _bbox_diagonal(points: np.ndarray) -> float:
    return float(np.linalg.norm(np.ptp(points, axis=0)))


def _factor_spd(matrix: sp.spmatrix):
    """Sparse LU of a symmetric positive definite matrix without pivoting (keeps the fill low)."""
    return spla.splu(sp.csc_matrix(matrix), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                     options={"SymmetricMode": True})


# --------------------------------------------------------------------------- progress

class _Progress:
    """Progress over `total` steps: a callback(stage, done, total), a tqdm bar, or nothing."""

    def __init__(self, progress, stage: str, total: int):
        self.stage, self.total, self.done = stage, int(total), 0
        self.callback = progress if callable(progress) else None
        self.bar = None
        if progress is True:
            from tqdm import tqdm
            self.bar = tqdm(total=total, desc=stage, unit="step" if stage != "frames" else "frame",
                            leave=False)

    def update(self, n: int = 1) -> None:
        self.done += n
        if self.callback is not None:
            self.callback(self.stage, self.done, self.total)
        if self.bar is not None:
            self.bar.update(n)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


# --------------------------------------------------------------------------- correspondence

def correspondence_key(source_points, source_triangles, target_points, target_triangles,
                       markers, options: dict) -> str:
    """sha256 hex digest keying a correspondence (see the module docstring)."""
    h = hashlib.sha256(KEY_VERSION.encode())
    for arr, dtype in ((source_points, "<f8"), (source_triangles, "<i8"),
                       (target_points, "<f8"), (target_triangles, "<i8")):
        a = np.ascontiguousarray(np.asarray(arr, dtype=dtype))
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    m = np.asarray(markers if markers is not None else np.zeros((0, 2)), dtype="<i8").reshape(-1, 2)
    if len(m):
        m = m[np.lexsort((m[:, 1], m[:, 0]))]
    h.update(str(m.shape).encode())
    h.update(np.ascontiguousarray(m).tobytes())
    h.update(json.dumps(options, sort_keys=True).encode())
    return h.hexdigest()


def _options(options: CorrespondenceOptions | dict | None, extra: dict) -> CorrespondenceOptions:
    """Merge options (dataclass or dict) and keyword overrides; unknown names are warned about."""
    if options is None:
        options = CorrespondenceOptions()
    elif isinstance(options, dict):
        extra = {**options, **extra}
        options = CorrespondenceOptions()
    known = {f.name for f in dataclasses.fields(CorrespondenceOptions)}
    unknown = sorted(set(extra) - known - {"method"})
    if unknown:
        warnings.warn(f"correspondence: unknown option(s) ignored: {unknown}", stacklevel=3)
    updates = {k: v for k, v in extra.items() if k in known}
    if "closest_weights" in updates:
        updates["closest_weights"] = tuple(float(w) for w in updates["closest_weights"])
    return dataclasses.replace(options, **updates)


def _identity_correspondence(source_points, source_triangles, target_points, target_triangles,
                             markers, options: CorrespondenceOptions, progress) -> tuple:
    if not (len(source_points) == len(target_points)
            and np.array_equal(source_triangles, target_triangles)):
        raise TopologyError("identity correspondence needs the same vertex count and faces "
                            f"(source {len(source_points)} vertices / {len(source_triangles)} "
                            f"triangles, target {len(target_points)} / {len(target_triangles)})")
    idx = np.arange(len(source_triangles), dtype=np.int64)
    return np.stack([idx, idx], axis=1), None, {"iterations": 0}


def _closest_valid(tree: cKDTree, cand_normals: np.ndarray, cand_points: np.ndarray,
                   points: np.ndarray, normals: np.ndarray, k: int, cos_limit: float):
    """Nearest candidate with normal agreement for each point: (targets (n,3), valid (n,), dist (n,))."""
    k = min(k, len(cand_points))
    dist, idx = tree.query(points, k=k)
    dist, idx = dist.reshape(len(points), k), idx.reshape(len(points), k)
    agree = np.einsum("nkc,nc->nk", cand_normals[idx], normals) > cos_limit
    first = np.argmax(agree, axis=1)
    valid = agree[np.arange(len(points)), first]
    chosen = idx[np.arange(len(points)), first]
    return cand_points[chosen], valid, dist[np.arange(len(points)), first]


def _match_triangles(from_c, from_n, to_tree, to_n, k: int, cos_limit: float, radius: float,
                     force: bool, cover: np.ndarray | None = None):
    """For every `from` triangle, the nearest `to` triangle with compatible normal within radius.

    Returns (from index, to index) arrays.  With force=True a triangle with no compatible
    neighbour within radius takes its nearest compatible one among the k nearest, failing
    that its nearest one; the count of such fallbacks is returned too.  With cover (from,)
    every compatible one of the k nearest whose centroid lies within cover (and radius) of
    the `from` centroid is paired too (a large triangle then pairs with all it covers).
    """
    k = min(k, to_n.shape[0])
    dist, idx = to_tree.query(from_c, k=k)
    dist, idx = dist.reshape(len(from_c), k), idx.reshape(len(from_c), k)
    agree = np.einsum("nkc,nc->nk", to_n[idx], from_n) > cos_limit
    ok = agree & (dist <= radius)
    rows = np.arange(len(from_c))
    first = np.argmax(ok, axis=1)
    has = ok[rows, first]
    if force:
        fallback = np.where(agree.any(axis=1), np.argmax(agree, axis=1), 0)
        choice = np.where(has, first, fallback)
        out_from, out_to, n_fallback = rows, idx[rows, choice], int((~has).sum())
    else:
        out_from, out_to, n_fallback = rows[has], idx[rows[has], first[has]], 0
    if cover is not None:
        extra_r, extra_c = np.nonzero(ok & (dist <= np.asarray(cover)[:, None]))
        out_from = np.concatenate([out_from, extra_r])
        out_to = np.concatenate([out_to, idx[extra_r, extra_c]])
    return out_from, out_to, n_fallback


def _sumner_correspondence(source_points, source_triangles, target_points, target_triangles,
                           markers, options: CorrespondenceOptions, progress) -> tuple:
    """Deform the source rest onto the target rest (§5), then pair triangles."""
    sp_, st = np.asarray(source_points, np.float64), np.asarray(source_triangles, np.int64)
    tp, tt = np.asarray(target_points, np.float64), np.asarray(target_triangles, np.int64)
    n_v, n_t = len(sp_), len(st)
    n = n_v + n_t
    length = _bbox_diagonal(tp)
    cos_limit = float(np.cos(np.radians(options.max_normal_angle)))

    vinv, _ = _inverse_frames(sp_, st)
    a = deformation_matrix(sp_, st, vinv)
    adj = triangle_adjacency(st)
    n_adj = len(adj)
    inc = sp.csr_matrix((np.r_[np.ones(n_adj), -np.ones(n_adj)],
                         (np.r_[np.arange(n_adj), np.arange(n_adj)], np.r_[adj[:, 0], adj[:, 1]])),
                        shape=(n_adj, n_t))
    smooth = sp.kron(inc, sp.identity(3, format="csr"), format="csr") @ a
    m0 = (options.smoothness_weight * (smooth.T @ smooth)
          + options.identity_weight * (a.T @ a)).tocsr()
    identity_rhs = options.identity_weight * (a.T @ np.tile(np.eye(3), (n_t, 1)))

    fixed = markers[:, 0]
    fixed_values = tp[markers[:, 1]]
    free = np.ones(n, dtype=bool)
    free[fixed] = False
    free_idx = np.flatnonzero(free)
    free_vertex = free_idx[free_idx < n_v]           # free unknowns that are vertices
    pos_of_vertex = np.searchsorted(free_idx, free_vertex)
    m_ff = m0[free_idx][:, free_idx].tocsc()
    rhs_f = identity_rhs[free_idx] - m0[free_idx][:, fixed] @ fixed_values

    cand_points = np.concatenate([tp, tp[tt].mean(axis=1)])
    cand_normals = np.concatenate([vertex_normals(tp, tt), triangle_normals(tp, tt)])
    tree = cKDTree(cand_points)

    x = np.concatenate([sp_, fourth_vertices(sp_, st)])
    x[fixed] = fixed_values
    stats = {"iterations": len(options.closest_weights), "closest_valid_fraction": [],
             "closest_rms_distance": [], "markers": int(len(markers))}
    bar = _Progress(progress, "correspondence", len(options.closest_weights) + 1)
    for weight in options.closest_weights:
        weight = float(weight)
        matrix, rhs = m_ff, rhs_f
        if weight > 0:
            deformed = x[:n_v]
            targets, valid, dist = _closest_valid(tree, cand_normals, cand_points,
                                                  deformed[free_vertex],
                                                  vertex_normals(deformed, st)[free_vertex],
                                                  options.closest_k, cos_limit)
            w = np.where(valid, weight / length ** 2, 0.0)
            diag = np.zeros(len(free_idx))
            diag[pos_of_vertex] = w
            matrix = (m_ff + sp.diags(diag, format="csc")).tocsc()
            rhs = rhs_f.copy()
            rhs[pos_of_vertex] += w[:, None] * targets
            stats["closest_valid_fraction"].append(float(valid.mean()))
            stats["closest_rms_distance"].append(float(np.sqrt(np.mean(dist[valid] ** 2)))
                                                 if valid.any() else float("nan"))
        x[free_idx] = _factor_spd(matrix).solve(rhs)
        bar.update()

    deformed = x[:n_v].copy()
    sc, sn = deformed[st].mean(axis=1), triangle_normals(deformed, st)
    tc, tn = tp[tt].mean(axis=1), triangle_normals(tp, tt)
    radius = options.match_radius * length
    s_from, s_to, _ = _match_triangles(sc, sn, cKDTree(tc), tn, options.match_k, cos_limit,
                                       radius, force=False)
    cover = None
    if options.match_cover:
        cover = np.linalg.norm(tp[tt] - tc[:, None, :], axis=2).max(axis=1)
    t_from, t_to, fallbacks = _match_triangles(tc, tn, cKDTree(sc), sn, options.match_k,
                                               cos_limit, radius, force=True, cover=cover)
    pairs = np.unique(np.concatenate([np.stack([s_from, s_to], axis=1),
                                      np.stack([t_to, t_from], axis=1)]), axis=0)
    bar.update()
    bar.close()
    stats.update({
        "source_triangles_matched": int(len(s_from)),
        "source_triangles_unmatched": int(n_t - len(np.unique(pairs[:, 0]))),
        "target_triangles_fallback": fallbacks,
        "match_radius": float(radius),
    })
    return pairs.astype(np.int64), deformed, stats


CORRESPONDENCE_METHODS: dict[str, Callable] = {
    "sumner2004": _sumner_correspondence,
    "identity": _identity_correspondence,
}
"""Registry of correspondence methods: name -> function(sp, st, tp, tt, markers, options, progress)."""


def same_topology(source_points, source_triangles, target_points, target_triangles) -> bool:
    """True when both meshes have the same vertex count and the same triangles."""
    return (len(source_points) == len(target_points)
            and np.array_equal(np.asarray(source_triangles), np.asarray(target_triangles)))


def compute_correspondence(source_points, source_triangles, target_points, target_triangles,
                           markers=None, *, method: str = "auto",
                           options: CorrespondenceOptions | dict | None = None,
                           progress=None, markers_path=None, **extra) -> Correspondence:
    """Triangle correspondence between two rest meshes.

    source_points: (Vs, 3) float64, source_triangles: (Ts, 3) int64 (likewise target)
    markers: (m, 2) int [source vertex, target vertex], required (>= 4 non-coplanar) unless
        the topologies are the same
    method: "auto" (identity when same topology, else "sumner2004") or a CORRESPONDENCE_METHODS key
    options: CorrespondenceOptions or dict; keyword arguments override single fields
        (unknown names are warned about)
    progress: True for a tqdm bar, a callable(stage, done, total), or None/False
    markers_path: file name used in marker error messages
    """
    opts = _options(options, extra)
    st = np.asarray(source_triangles, dtype=np.int64)
    tt = np.asarray(target_triangles, dtype=np.int64)
    sp_ = np.asarray(source_points, dtype=np.float64)
    tp = np.asarray(target_points, dtype=np.float64)
    if method == "auto":
        method = "identity" if same_topology(sp_, st, tp, tt) else "sumner2004"
    if method not in CORRESPONDENCE_METHODS:
        raise ValueError(f"unknown correspondence method {method!r}; "
                         f"choose from {sorted(CORRESPONDENCE_METHODS)}")
    if markers is None:
        markers = np.zeros((0, 2), dtype=np.int64)
    markers = validate_markers(markers, len(sp_), len(tp), path=markers_path)
    if method == "identity":
        markers = np.zeros((0, 2), dtype=np.int64)     # not used, not part of the key
    else:
        check_marker_spread(markers, sp_, tp, path=markers_path)
    opt_dict = {"method": method, **opts.to_dict()}
    key = correspondence_key(sp_, st, tp, tt, markers, opt_dict)
    t0 = time.perf_counter()
    pairs, deformed, stats = CORRESPONDENCE_METHODS[method](sp_, st, tp, tt, markers, opts, progress)
    stats = {**stats, "seconds": time.perf_counter() - t0}
    return Correspondence(pairs=pairs, options=opt_dict, key=key, deformed_source=deformed,
                          stats=stats)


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


def _key_matches(corr: Correspondence, sp_, st, tp, tt, markers) -> bool:
    m = np.zeros((0, 2), np.int64) if corr.method == "identity" or markers is None else markers
    try:
        m = validate_markers(m, len(sp_), len(tp))
    except MarkerError:
        return False
    return correspondence_key(sp_, st, tp, tt, m, corr.options) == corr.key


def _try_cache(cache, sp_, st, tp, tt, markers, method, opts, markers_path):
    """The cached correspondence if its key matches these inputs, else None (with a warning)."""
    try:
        corr = Correspondence.load(cache)
    except Exception as exc:  # unreadable cache: recompute
        warnings.warn(f"{cache}: correspondence cache unreadable ({exc}); recomputing", stacklevel=3)
        return None
    if method == "auto":
        method = "identity" if same_topology(sp_, st, tp, tt) else "sumner2004"
    m = np.zeros((0, 2), np.int64) if method == "identity" or markers is None else \
        validate_markers(markers, len(sp_), len(tp), path=markers_path)
    expected = correspondence_key(sp_, st, tp, tt, m, {"method": method, **opts.to_dict()})
    if corr.key != expected:
        warnings.warn(f"{cache}: correspondence cache is for other inputs (key mismatch); "
                      "recomputing", stacklevel=3)
        return None
    return corr


__all__ = ["CorrespondenceOptions", "Correspondence", "TransferMetrics", "TransferTimings",
           "TransferResult", "TransferSystem", "CORRESPONDENCE_METHODS", "compute_correspondence",
           "correspondence_key", "transfer_animation", "deformation_gradients", "deformation_matrix",
           "fourth_vertices", "vertex_normals", "mesh_irregularities", "same_topology"]

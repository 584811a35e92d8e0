"""The Sumner-Popović correspondence (paper §5): CorrespondenceOptions, Correspondence, compute_correspondence, its methods (CORRESPONDENCE_METHODS), its cache key and cache.

**Correspondence** (paper §5, :func:`compute_correspondence`).  The source rest mesh is
deformed toward the target rest mesh.  Marker vertices are hard constraints (eliminated
from the unknowns, set to their target vertex positions); the free vertices and one
"fourth vertex" per triangle minimise

    w_S Σ_adjacent |T_i - T_j|²  +  w_I Σ_i |T_i - I|²  +  w_C Σ_v |v - c_v|² / L²

where T_i is triangle i's deformation gradient (fourth-vertex construction, gradients.py), c_v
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
import sys
import time
import warnings
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from ..errors import MarkerError, TopologyError
from ..usd.files import atomic_path
from .markers import check_marker_spread, validate_markers
from .gradients import _factor_spd, _inverse_frames, deformation_matrix, fourth_vertices
from ..geometry.mesh import triangle_adjacency, triangle_normals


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


# --------------------------------------------------------------------------- geometry


def vertex_normals(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (V, 3) for points (V, 3)."""
    n = triangle_normals(points, triangles, normalize=False)
    rows = np.asarray(triangles, dtype=np.int64).T.ravel()
    cols = np.tile(np.arange(len(triangles)), 3)
    acc = sp.csr_matrix((np.ones(rows.size), (rows, cols)), shape=(len(points), len(triangles))) @ n
    return acc / np.maximum(np.linalg.norm(acc, axis=1, keepdims=True), 1e-300)


def _bbox_diagonal(points: np.ndarray) -> float:
    return float(np.linalg.norm(np.ptp(points, axis=0)))


# --------------------------------------------------------------------------- progress


class _Progress:
    """Progress over `total` steps: a callback(stage, done, total), a tqdm bar, or nothing."""

    def __init__(self, progress, stage: str, total: int):
        self.stage, self.total, self.done = stage, int(total), 0
        self.callback = progress if callable(progress) else None
        self.bar = None
        if progress is True and sys.stderr.isatty():         # no bar (nor its escape codes) in a log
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


# --------------------------------------------------------------------------- reuse: a given or cached correspondence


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


__all__ = ["CorrespondenceOptions", "Correspondence", "CORRESPONDENCE_METHODS", "compute_correspondence",
           "correspondence_key", "vertex_normals", "same_topology"]

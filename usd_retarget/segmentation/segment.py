"""Segmenting a deforming mesh: segment() and the frames it looks at, the METHODS registry and the Lee-Wang-Chen method.

The default method follows Lee, Wang and Chen 2006 ("Segmenting a Deforming Mesh into Near-Rigid
Components"): a deformation measure on every pair of adjacent faces, regions grown from
low-deformation seeds so that their boundaries run through high-deformation zones, merging of
regions (here by the rigid-fit cost of the union), then a refinement that alternates per-segment
rigid fits with reassigning faces to the segment whose motion explains them best, while keeping every
segment connected and its boundary smooth.

Number of segments: explicit, or automatic — the smallest K at which the rigid-fit residual is
within a tolerance (0.01 % of the bounding-box diagonal: the motion is explained) or, failing that,
where extra segments stop paying (each of the next three lowers the residual by less than 5 %).

Everything works on arrays: ``points: (frames, vertices, 3) float64`` plus a ``mesh.Topology``.
Labels are per authored face (the triangulation is only used for geometry).
"""

from __future__ import annotations

import heapq
import warnings
from dataclasses import dataclass, replace
from typing import Callable

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components, dijkstra

from ..geometry import mesh as _mesh
from ..errors import SegmentationError
from .deformation import _pair_corners, _pair_deformation_frames, deformation_measure
from .graph import _components_within_labels, _face_pairs, _graph, _label_adjacency, _make_connected
from .moments import _Stats
from .partition import DEFAULT_METHOD, Segmentation, _diagonal, _finish, _residuals

__all__ = ["METHODS", "segment", "motion_frames", "SEGMENT_FRAMES"]


# --------------------------------------------------------------------------------------------------
# registry and entry point


METHODS: dict[str, Callable] = {}


SEGMENT_FRAMES = 32
"""The most frames a segmentation method looks at (segment(frames=...)). A longer clip is segmented
on the frames motion_frames chooses, and its residuals are then measured on every frame. On the
shared gallop (48 frames, one 24-frame cycle played twice) 32 frames hold every distinct pose, and
K = 14 comes out at a residual of 0.600 % of the diagonal against 0.607 % from all 48.
The method's time and memory are then bounded in the clip's length."""


def register_method(name: str):
    """Decorator adding a segmentation method to METHODS (the CLI's --method choices)."""

    def deco(fn):
        METHODS[name] = fn
        return fn

    return deco


def segment(points: np.ndarray, topology: _mesh.Topology, k: int | None = None,
            method: str = DEFAULT_METHOD, *, frames: int | None = SEGMENT_FRAMES, **options) -> Segmentation:
    """Split a deforming mesh into K connected near-rigid segments.

    points: (frames, vertices, 3) float64 or float32, frames >= 2, the first frame is the reference
    topology: the mesh's authored faces and triangulation
    k: number of segments, 1..faces; None chooses it automatically (lee2006: the smallest K whose
        refined residual is within `tolerance`, else the knee of the residual-versus-K curve)
    method: a key of METHODS; options are passed to it, unknown ones are warned about
    frames: the most frames the method sees (default SEGMENT_FRAMES; None: all). A longer clip is
        segmented on motion_frames' choice, and the residuals are measured on every frame.
    Raises SegmentationError when the mesh does not deform or K segments cannot be made.
    """
    if method not in METHODS:
        raise SegmentationError(f"unknown segmentation method {method!r}; choose one of {sorted(METHODS)}")
    points = np.asarray(points)
    if points.ndim != 3 or points.shape[2] != 3 or points.shape[1] != topology.vertex_count:
        raise SegmentationError(f"points must be (frames, {topology.vertex_count}, 3), got {points.shape}")
    if not all(np.isfinite(points[lo:lo + 64]).all() for lo in range(0, points.shape[0], 64)):
        raise SegmentationError("points contain NaN or infinite values")
    diag = _diagonal(points)
    if points.shape[0] < 2 or diag == 0 or _largest_motion(points) <= 1e-12 * diag:
        raise SegmentationError("mesh does not deform; nothing to segment "
                                f"({points.shape[0]} frame(s), all identical)")
    if topology.triangle_count == 0:
        raise SegmentationError("mesh has no faces with at least 3 vertices; nothing to segment")
    if k is not None:
        if int(k) != k or int(k) < 1:
            raise SegmentationError(f"segment count must be a positive integer, got {k!r}")
        k = int(k)
        if k > topology.face_count:
            raise SegmentationError(f"asked for {k} segments but the mesh has only {topology.face_count} faces")
    if frames is not None and int(frames) < 2:
        raise SegmentationError(f"frames must be at least 2 (or None for all), got {frames!r}")
    if frames is None or points.shape[0] <= int(frames):
        return METHODS[method](np.asarray(points, dtype=np.float64), topology, k, **options)
    chosen = motion_frames(points, topology, int(frames))
    seg = METHODS[method](np.asarray(points[chosen], dtype=np.float64), topology, k, **options)
    total, per_segment = _residuals(points, topology, seg.triangle_labels, seg.count)
    return replace(seg, rigid_residual=total, segment_residuals=per_segment, frames_used=chosen)


def _largest_motion(points: np.ndarray, block: int = 64) -> float:
    """max |points[f] - points[0]| over every frame, a block of frames at a time."""
    first = np.asarray(points[0], dtype=np.float64)
    return max(float(np.abs(points[lo:lo + block] - first).max()) for lo in range(0, points.shape[0], block))


def motion_frames(points: np.ndarray, topology: _mesh.Topology, count: int, pairs: int = 4096) -> np.ndarray:
    """`count` frames of a clip chosen by motion: (count,) int64 ascending, frame 0 (the reference) first.

    Each frame's feature is the deformation, against frame 0, of up to `pairs` adjacent-triangle
    pairs spread evenly over the mesh: the dihedral-angle change and the shared edge's length
    change of deformation_measure, with their signs (a bend one way is not the bend the other
    way). After frame 0 comes the frame where the deformation peaks
    (the farthest from frame 0), then repeatedly the frame farthest from every frame chosen so far
    (farthest-point sampling). The extreme poses come first, and a pose the clip repeats (a tiled
    cycle) is taken once before any repeat. Ties go to the earliest frame, so the choice is
    deterministic.
    """
    n_frames = points.shape[0]
    if count >= n_frames:
        return np.arange(n_frames, dtype=np.int64)
    tri = np.asarray(topology.triangles, dtype=np.int64)
    tri_pairs = _mesh.triangle_adjacency(tri)
    if len(tri_pairs) == 0:
        return np.unique(np.linspace(0, n_frames - 1, count).round().astype(np.int64))
    tri_pairs = tri_pairs[np.unique(np.linspace(0, len(tri_pairs) - 1, min(pairs, len(tri_pairs))).astype(np.int64))]
    ta, tb, vi, vj = _pair_corners(tri, tri_pairs)
    used, inverse = np.unique(np.concatenate([ta.ravel(), tb.ravel(), vi, vj]), return_inverse=True)
    n = len(tri_pairs)
    ta, tb = inverse[:3 * n].reshape(n, 3), inverse[3 * n:6 * n].reshape(n, 3)
    vi, vj = inverse[6 * n:7 * n], inverse[7 * n:]
    x, y, z = np.ascontiguousarray(np.asarray(points[:, used], dtype=np.float64).transpose(2, 1, 0))
    feature = np.ascontiguousarray(_pair_deformation_frames(x, y, z, ta, tb, vi, vj, 1.0, signed=True).T)  # (F, 2n)
    chosen = [0]
    distance = np.einsum("fn,fn->f", feature, feature)          # squared, from frame 0 (whose feature is 0)
    for _ in range(count - 1):
        pick = int(np.argmax(distance))
        chosen.append(pick)
        d = feature - feature[pick]
        distance = np.minimum(distance, np.einsum("fn,fn->f", d, d))
    return np.sort(np.asarray(chosen, dtype=np.int64))


def _warn_unknown(method: str, options: dict) -> None:
    if options:
        warnings.warn(f"segmentation method {method!r} ignores unknown options: {sorted(options)}",
                      UserWarning, stacklevel=4)


# --------------------------------------------------------------------------------------------------
# the Lee-Wang-Chen method


@dataclass(frozen=True)
class _Prepared:
    points: np.ndarray
    topology: _mesh.Topology
    pairs: np.ndarray            # (P, 2) authored face pairs
    deformation: np.ndarray      # (P,) deformation of each face pair
    incidence: sp.csr_matrix     # (faces, V) 1 where a face uses a vertex
    shares: sp.csr_matrix        # (faces, V) 1/valence where a face uses a vertex
    centroids: np.ndarray        # (faces, 3) first-frame centroids
    stats: _Stats
    n_components: int
    component: np.ndarray        # (faces,) mesh component (edge-connected) of each face
    diagonal: float


def _prepare(points: np.ndarray, topology: _mesh.Topology, edge_weight: float) -> _Prepared:
    nf, nv = topology.face_count, topology.vertex_count
    tri_pairs = _mesh.triangle_adjacency(topology.triangles)
    pairs, _ = _face_pairs(topology, tri_pairs)
    if len(pairs):
        d_tri = deformation_measure(points, topology.triangles, tri_pairs, edge_weight)
        f = np.sort(topology.triangle_face[tri_pairs], axis=1)
        keep = f[:, 0] != f[:, 1]
        key = f[keep, 0] * nf + f[keep, 1]
        deformation = np.zeros(len(pairs))
        idx = np.searchsorted(pairs[:, 0] * nf + pairs[:, 1], key)
        np.maximum.at(deformation, idx, d_tri[keep])
    else:
        deformation = np.zeros(0)
    face_of_corner = np.repeat(np.arange(nf), topology.face_vertex_counts)
    inc = sp.csr_matrix((np.ones(face_of_corner.size), (face_of_corner, topology.face_vertex_indices)),
                        shape=(nf, nv))
    inc.data[:] = 1.0                                                      # duplicates count once
    valence = np.asarray(inc.sum(axis=0)).reshape(-1)
    shares = inc @ sp.diags(1.0 / np.maximum(valence, 1.0))
    centroids = (inc @ points[0]) / np.maximum(np.asarray(inc.sum(axis=1)), 1.0)
    ncomp, comp = connected_components(_graph(pairs, nf), directed=False)
    return _Prepared(points, topology, pairs, deformation, inc.tocsr(), shares.tocsr(), centroids,
                     _Stats(points), int(ncomp), comp.astype(np.int64), _diagonal(points))


def _seeds(prep: _Prepared, cells: int) -> np.ndarray:
    """About ``cells`` low-deformation seed faces spread over the surface (one per occupied voxel,
    the least deforming face of the voxel), plus one per mesh component that has none."""
    nf = prep.topology.face_count
    face_def = np.zeros(nf)
    if len(prep.pairs):
        np.maximum.at(face_def, prep.pairs[:, 0], prep.deformation)
        np.maximum.at(face_def, prep.pairs[:, 1], prep.deformation)
    c = prep.centroids
    lo = c.min(axis=0)
    span = max(float(np.ptp(c, axis=0).max()), 1e-300)
    cells = max(1, min(int(cells), nf))
    h = span / max(cells ** 0.5, 1.0)
    for _ in range(12):                                                    # a few secant-like steps
        vox = np.floor((c - lo) / h).astype(np.int64)
        n_occ = len(np.unique(vox, axis=0))
        if abs(n_occ - cells) <= 0.1 * cells:
            break
        h *= (n_occ / cells) ** 0.5
    vox = np.floor((c - lo) / h).astype(np.int64)
    _, vid = np.unique(vox, axis=0, return_inverse=True)
    vid = vid.reshape(-1)
    order = np.lexsort((np.arange(nf), face_def, vid))                     # by voxel, then deformation
    first = order[np.r_[True, vid[order][1:] != vid[order][:-1]]]
    seeds = set(first.tolist())
    have = np.zeros(prep.n_components, bool)
    have[prep.component[first]] = True
    if not have.all():
        order = np.lexsort((np.arange(nf), face_def, prep.component))
        firsts = order[np.r_[True, prep.component[order][1:] != prep.component[order][:-1]]]
        seeds.update(firsts[~have[prep.component[firsts]]].tolist())
    return np.array(sorted(seeds), dtype=np.int64)


def _grow_cells(prep: _Prepared, seeds: np.ndarray, contrast: float) -> np.ndarray:
    """Grow regions from the seeds (multi-source Dijkstra on the face graph, edge cost = centroid
    distance × (1 + contrast × deformation / mean deformation)): boundaries settle in deforming zones."""
    nf = prep.topology.face_count
    if len(prep.pairs) == 0:
        return np.arange(nf, dtype=np.int64)
    c = prep.centroids
    length = np.linalg.norm(c[prep.pairs[:, 0]] - c[prep.pairs[:, 1]], axis=1)
    mean_def = prep.deformation.mean()
    scale = 1.0 + contrast * prep.deformation / mean_def if mean_def > 0 else np.ones(len(length))
    w = length * scale + 1e-9 * prep.diagonal
    _, _, sources = dijkstra(_graph(prep.pairs, nf, w), directed=False, indices=seeds,
                             min_only=True, return_predecessors=True)
    cell = np.searchsorted(seeds, sources)
    return cell.astype(np.int64)


def _region_stats(prep: _Prepared, labels: np.ndarray, n: int) -> np.ndarray:
    """Moments of face regions (vertices shared between faces by 1/valence): (n, C)."""
    member = sp.csr_matrix((np.ones(len(labels)), (labels, np.arange(len(labels)))),
                           shape=(n, len(labels))) @ prep.shares
    return prep.stats.region(member)


def _agglomerate(prep: _Prepared, cell: np.ndarray, k_min: int, group: np.ndarray | None = None):
    """Greedily merge adjacent regions with the smallest increase of the rigid-fit error until
    k_min remain. Returns the merge list (a absorbs b) and the total error after each merge.
    With group (n,), only regions of the same group merge, and each group keeps two regions."""
    n = int(cell.max()) + 1
    stats = _region_stats(prep, cell, n)
    _, _, err = prep.stats.fit(stats, want_motion=False)
    adj = _label_adjacency(cell, prep.pairs)
    if group is not None:
        adj = adj[group[adj[:, 0]] == group[adj[:, 1]]]
        left = np.bincount(group).astype(np.int64)
    neighbours = [set() for _ in range(n)]
    for a, b in adj.tolist():
        neighbours[a].add(b)
        neighbours[b].add(a)
    version = np.zeros(n, np.int64)
    heap: list = []

    def push(a: int, others: list) -> None:
        if not others:
            return
        _, _, e = prep.stats.fit(stats[a][None] + stats[others], want_motion=False)
        for b, eu in zip(others, e.tolist()):
            lo_, hi_ = (a, b) if a < b else (b, a)
            heapq.heappush(heap, (eu - err[a] - err[b], lo_, hi_, version[lo_], version[hi_], eu))

    if len(adj):
        _, _, e = prep.stats.fit(stats[adj[:, 0]] + stats[adj[:, 1]], want_motion=False)
        heap = [(eu - err[a] - err[b], a, b, 0, 0, eu) for (a, b), eu in zip(adj.tolist(), e.tolist())]
        heapq.heapify(heap)
    total = float(err.sum())
    merges, totals = [], []
    alive = n
    while alive > k_min and heap:
        cost, a, b, va, vb, eu = heapq.heappop(heap)
        if version[a] != va or version[b] != vb:
            continue
        if group is not None:
            if left[group[a]] <= 2:
                continue
            left[group[a]] -= 1
        stats[a] += stats[b]
        total += eu - err[a] - err[b]
        err[a] = eu
        err[b] = 0.0
        version[a] += 1
        version[b] = -1 << 40                                               # dead
        for m in neighbours[b]:
            if m != a:
                neighbours[m].discard(b)
                neighbours[m].add(a)
        neighbours[a] |= neighbours[b]
        neighbours[a] -= {a, b}
        neighbours[b] = set()
        merges.append((a, b))
        totals.append(total)
        alive -= 1
        push(a, sorted(neighbours[a]))
    return n, merges, totals


def _labels_after(cell: np.ndarray, n: int, merges: list, steps: int) -> np.ndarray:
    parent = np.arange(n)
    for a, b in merges[:steps]:
        parent[b] = a
    for _ in range(64):                                                    # path compression
        nxt = parent[parent]
        if np.array_equal(nxt, parent):
            break
        parent = nxt
    _, labels = np.unique(parent[cell], return_inverse=True)
    return labels.reshape(-1).astype(np.int64)


def _refine(prep: _Prepared, labels: np.ndarray, k: int, iterations: int, smoothness: float) -> np.ndarray:
    """Alternate rigid fits per segment with moving boundary faces to the neighbouring segment whose
    motion explains them best (data term + smoothness per differing neighbour), keeping segments connected."""
    nf = prep.topology.face_count
    adj = _graph(prep.pairs, nf)
    degree = np.asarray(adj.sum(axis=1)).reshape(-1)
    # smoothness: a differing neighbour costs as much as a misfit of `smoothness` × diagonal at one
    # vertex in every frame
    lam = prep.stats.frames * (smoothness * prep.diagonal) ** 2
    rows = np.arange(nf)
    nv = prep.topology.vertex_count
    vlab = _vertex_labels(prep, labels, k)
    seg_stats = prep.stats.region(sp.csr_matrix((np.ones(nv), (vlab, np.arange(nv))), shape=(k, nv)))
    for _ in range(int(iterations)):
        onehot = sp.csr_matrix((np.ones(nf), (rows, labels)), shape=(nf, k))
        rot, trans, _ = prep.stats.fit(seg_stats)
        near = (adj @ onehot).toarray()                                    # neighbours per label
        # only faces on a boundary can move: their costs, from the costs of their vertices
        band = np.flatnonzero((near > 0).sum(axis=1) - (near[rows, labels] > 0) > 0)
        if band.size == 0:
            break
        sub = prep.shares[band]
        bv = np.flatnonzero(np.asarray(abs(sub).sum(axis=0)).reshape(-1) > 0)
        vcost = np.zeros((nv, k))
        vcost[bv] = prep.stats.vertex_costs(rot, trans, bv)
        nb, own = near[band], labels[band]
        brow = np.arange(band.size)
        total = sub @ vcost + lam * (degree[band, None] - nb)
        allowed = nb > 0
        allowed[brow, own] = True
        total[~allowed] = np.inf
        pick = np.argmin(total, axis=1)
        better = total[brow, pick] < total[brow, own] - 1e-12 * (1.0 + np.abs(total[brow, own]))
        new = labels.copy()
        new[band] = np.where(better, pick, own)
        gone = np.bincount(new, minlength=k) == 0
        if gone.any():
            new = np.where(gone[labels], labels, new)
        new = _make_connected(new, prep.pairs, k)
        if np.array_equal(new, labels):
            break
        labels = new
        new_vlab = _vertex_labels(prep, labels, k)
        moved = np.flatnonzero(new_vlab != vlab)                           # update the moments
        if moved.size:
            sign = sp.csr_matrix((np.r_[np.ones(moved.size), -np.ones(moved.size)],
                                  (np.r_[new_vlab[moved], vlab[moved]],
                                   np.r_[np.arange(moved.size), np.arange(moved.size)])),
                                 shape=(k, moved.size))
            seg_stats = seg_stats + np.asarray(sign @ prep.stats.rows(moved))
        vlab = new_vlab
    return labels


def _vertex_labels(prep: _Prepared, labels: np.ndarray, k: int) -> np.ndarray:
    """Each vertex takes the label of most of its faces (ties: lowest label): (V,) int64."""
    nf = len(labels)
    onehot = sp.csr_matrix((np.ones(nf), (np.arange(nf), labels)), shape=(nf, k))
    return (prep.incidence.T @ onehot).toarray().argmax(axis=1)


def _hard_error(prep: _Prepared, labels: np.ndarray, k: int) -> float:
    """The project's residual numerator: summed squared rigid misfit with vertices labelled by
    majority of their faces."""
    nv = prep.topology.vertex_count
    vlab = _vertex_labels(prep, labels, k)
    member = sp.csr_matrix((np.ones(nv), (vlab, np.arange(nv))), shape=(k, nv))
    return float(prep.stats.fit(prep.stats.region(member), want_motion=False)[2].sum())


def _split_merge(prep: _Prepared, labels: np.ndarray, k: int, cell: np.ndarray, rounds: int,
                 iterations: int, smoothness: float, attempts: int = 1) -> np.ndarray:
    """Fix the allocation of segments: when splitting the segment that gains most from a split
    (its cells regrouped into two by the same rigid merging) saves more than merging the cheapest
    adjacent pair costs, do both, refine, and keep the result if the residual dropped."""
    best = _hard_error(prep, labels, k)
    for _ in range(int(rounds)):
        if k < 2:
            break
        _, atom = _components_within_labels(cell * k + labels, prep.pairs)
        n_atoms = int(atom.max()) + 1
        atom_seg = np.zeros(n_atoms, np.int64)
        atom_seg[atom] = labels
        n, merges, _ = _agglomerate(prep, atom, 1, group=atom_seg)
        part = _labels_after(atom, n, merges, len(merges))                 # ≤ 2 parts per segment
        n_part = int(part.max()) + 1
        part_seg = np.zeros(n_part, np.int64)
        part_seg[part] = labels
        _, _, part_err = prep.stats.fit(_region_stats(prep, part, n_part), want_motion=False)
        seg_stats = _region_stats(prep, labels, k)
        _, _, seg_err = prep.stats.fit(seg_stats, want_motion=False)
        gain = seg_err - np.bincount(part_seg, weights=part_err, minlength=k)
        gain[np.bincount(part_seg, minlength=k) < 2] = -np.inf
        adj = _label_adjacency(labels, prep.pairs)
        if len(adj) == 0:
            break
        _, _, union = prep.stats.fit(seg_stats[adj[:, 0]] + seg_stats[adj[:, 1]], want_motion=False)
        cost = union - seg_err[adj[:, 0]] - seg_err[adj[:, 1]]
        # candidate moves (split s, merge a+b with s not in {a, b}) by predicted saving, best first
        moves = []
        for s_split in np.argsort(-gain)[:attempts]:
            ok = (adj[:, 0] != s_split) & (adj[:, 1] != s_split)
            if ok.any() and np.isfinite(gain[s_split]):
                m = int(np.flatnonzero(ok)[np.argmin(cost[ok])])
                if gain[s_split] > cost[m]:
                    moves.append((int(s_split), m))
        improved = False
        for s_split, m in moves[:attempts]:
            a, b = adj[m]
            trial = labels.copy()
            trial[labels == b] = a
            parts = np.unique(part[labels == s_split])
            trial[(labels == s_split) & (part == parts[1])] = b
            trial = _refine(prep, _make_connected(trial, prep.pairs, k), k, iterations, smoothness)
            err = _hard_error(prep, trial, k)
            if err < best:
                best, labels, improved = err, trial, True
                break
        if not improved:
            break
    return labels


def _canonical(labels: np.ndarray) -> np.ndarray:
    """Relabel 0..K-1 by decreasing face count, ties by lowest face index."""
    k = int(labels.max()) + 1
    counts = np.bincount(labels, minlength=k)
    first = np.full(k, len(labels))
    np.minimum.at(first, labels, np.arange(len(labels)))
    present = np.flatnonzero(counts > 0)
    order = present[np.lexsort((first[present], -counts[present]))]
    remap = np.full(k, -1, np.int64)
    remap[order] = np.arange(len(order))
    return remap[labels]


def _knee(curve: np.ndarray, lo: int, kmax: int, knee: float, lookahead: int) -> int:
    """Smallest K in lo..kmax after which each of the next `lookahead` extra segments lowers the
    residual curve (curve[K-1] = residual with K segments) by less than the fraction `knee`."""
    for kk in range(lo, kmax + 1):
        here = curve[kk - 1]
        if not np.isfinite(here):
            continue
        if here <= 0:
            return kk
        nxt = curve[kk:min(kk + lookahead, len(curve))]
        prev = curve[kk - 1:kk - 1 + len(nxt)]
        if np.all(nxt >= (1.0 - knee) * prev):
            return kk
    return kmax


@register_method("lee2006")
def _lee2006(points: np.ndarray, topology: _mesh.Topology, k: int | None, *,
             tolerance: float = 1e-4, knee: float = 0.05, lookahead: int = 3,
             max_segments: int = 40, cells: int = 400,
             contrast: float = 4.0, edge_weight: float = 1.0, iterations: int = 12,
             smoothness: float = 0.002, swaps: int = 8, **unknown) -> Segmentation:
    """Lee-Wang-Chen segmentation with rigid-fit merging and refinement.

    Automatic K (k=None): the smallest K, from the number of mesh pieces up to max_segments, where
    either the motion is explained, i.e. the refined rigid-fit residual (rigid.rigid_fit_residual)
    is at most `tolerance` (fraction of the bounding-box diagonal), or more segments stop paying:
    on the rigid-merge hierarchy's residual-versus-K curve, each of the next `lookahead` extra
    segments lowers the residual by less than the fraction `knee` (the knee of the curve).
    tolerance: default 1e-4 (0.01 % of the diagonal)
    knee, lookahead: default 0.05 (5 %) and 3
    cells: about how many regions are grown from low-deformation seeds before merging
    contrast: how strongly deformation repels region growth (edge cost factor 1 + contrast·d/mean d)
    edge_weight: weight of the edge-length-ratio change against the dihedral-angle change (radians)
    iterations: refinement rounds (fit, reassign, reconnect)
    smoothness: boundary smoothness, as a misfit distance (fraction of the diagonal) per differing
        neighbour; 0 disables it
    swaps: at most this many split-one/merge-two moves that fix how segments are allocated
    """
    _warn_unknown("lee2006", unknown)
    prep = _prepare(points, topology, edge_weight)
    nf = topology.face_count
    if k is not None and k < prep.n_components:
        raise SegmentationError(f"asked for {k} segments but the mesh has {prep.n_components} separate "
                                "pieces and every segment must be connected")
    want = k if k is not None else max(int(max_segments), prep.n_components)
    cells = min(nf, max(int(cells), 4 * want))
    seeds = _seeds(prep, cells)
    cell = _grow_cells(prep, seeds, contrast)
    if k is not None and k > int(cell.max()) + 1:                          # every face its own cell
        cell = _grow_cells(prep, np.arange(nf), contrast)
    n, merges, totals = _agglomerate(prep, cell, prep.n_components)
    # residual of the hierarchy at K = n - steps
    fv = points.shape[0] * points.shape[1]
    curve = np.full(n, np.nan)
    _, _, err0 = prep.stats.fit(prep.stats.region(
        sp.csr_matrix((np.ones(nf), (cell, np.arange(nf))), shape=(n, nf)) @ prep.shares), want_motion=False)
    curve[n - 1] = err0.sum()
    for s, t in enumerate(totals, start=1):
        curve[n - 1 - s] = t
    curve = np.sqrt(np.maximum(curve, 0.0) / fv) / prep.diagonal

    def solve(kk: int) -> tuple[np.ndarray, float]:
        lab = _labels_after(cell, n, merges, n - kk)
        lab = _refine(prep, lab, kk, iterations, smoothness)
        return lab, np.sqrt(_hard_error(prep, lab, kk) / fv) / prep.diagonal

    if k is None:
        selection = "automatic"
        lo = prep.n_components
        hi = _knee(curve, lo, min(max(int(max_segments), lo), n), knee, lookahead)
        tried = {hi: solve(hi)}
        if tried[hi][1] > tolerance:                                      # floor not reached: the knee
            lo = hi
        while lo < hi:                                                    # smallest K within tolerance
            mid = (lo + hi) // 2
            tried[mid] = solve(mid)
            if tried[mid][1] <= tolerance:
                hi = mid
            else:
                lo = mid + 1
        k = hi
        labels = tried[k][0]
    else:
        selection = "explicit"
        labels = solve(k)[0]
    labels = _split_merge(prep, labels, k, cell, swaps, iterations, smoothness)
    return _finish(points, topology, _canonical(labels), "lee2006", selection, curve, prep.pairs, prep.stats)

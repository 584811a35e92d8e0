"""Carry segment COM displacements onto the mesh vertices, blended smoothly across segment boundaries.

Two methods (the registry METHODS, dispatched by :func:`deform`):

"smooth" (default): the smoothest displacement field that moves every segment's weighted vertex
mean by exactly its COM displacement. Per frame, u minimises Σ_edges w_e |u_i − u_j|² subject to
Σ_{v in s} ω_v u_v = Δx_s for every segment s (a sparse KKT system, factored once for all frames:
the constraint rows make it non-singular). ω defaults to the plain vertex mean; `run` passes each
vertex's weight in the segment's volume COM (com.vertex_weights), and :func:`deform_to_coms`
adds corrective passes until the COMs measured on the mesh are the goal ones. w_e = ℓ̄ / min_t ℓ_e(t), ℓ̄ the median edge length:
an edge that the animation squashes in some frame is stiff in all, so the field varies per unit
length rather than per edge hop and short edges are not over-strained. The field spreads
the differences between neighbouring segments over the whole body, which keeps edge strain
near its least for the given COM changes (on horse → camel a few per cent where a narrow blend
band reaches hundreds), at the price of segments that are no longer exactly rigid.

"blend": each vertex moves by a weighted mix of the segments' COM displacements, d_v(t) = Σ_i W[v, i] Δx_i(t).
W is one-hot (the vertex's own segment) away from boundaries; within `rings` edge rings of a
segment boundary it is harmonic: the solution of the mesh Laplace equation in that band with the
one-hot rows outside it as boundary values. So the weights rise continuously (for uniform
weights, about linearly in rings) from one segment to the next across a band 2·rings rings
wide, every row is non-negative and sums to 1, and a displacement field that is the same for all
segments moves every vertex by exactly that amount (no crack, no fold from the blending itself).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.csgraph as csgraph
import scipy.sparse.linalg as spla

from .mesh import unique_edges, vertex_adjacency

__all__ = ["blend_weights", "top_weights", "apply_com_displacements", "smooth_displacements", "SmoothSolver", "deform",
           "deform_to_coms", "CarriedDeformation", "METHODS", "DEFAULT_METHOD", "edge_length_changes",
           "edge_change_figures", "max_edge_change", "skin"]


def blend_weights(triangles: np.ndarray, vertex_labels: np.ndarray, segments: int, rings: int = 3,
                  points: np.ndarray | None = None, width: float | None = None) -> sp.csr_matrix:
    """Per-vertex segment weights: sparse (V, S) float64, rows non-negative summing to 1.

    triangles: (T, 3) int64; vertex_labels: (V,) int64 in [0, segments)
    rings: half-width of the blending band, in edge rings from the segment boundary (0: one-hot)
    points: optional (V, 3) rest positions; when given, edges are weighted by 1 / length (so the
        blend is spread by distance rather than by edge count on uneven meshes)
    width: optional band half-width in the points' units (needs points): the band is then every
        vertex within that distance along mesh edges (Dijkstra) of a boundary vertex, so the
        blend covers the same stretch of surface on coarse and fine meshes. On a fine mesh
        3 rings are only a few millimetres; the largest edge change is roughly the COM
        displacement difference of adjacent segments divided by the band width (2·width).
    The band is every vertex within `rings` rings (or `width`) of a vertex that has a neighbour
    of another segment. Band rows solve (L + α I) W_band = −L_band,out W_out + α W0_band (L the graph
    Laplacian; α = 1e-9 · mean degree only keeps isolated band pieces well posed).
    """
    labels = np.asarray(vertex_labels, dtype=np.int64).reshape(-1)
    v = labels.size
    if labels.size and (labels.min() < 0 or labels.max() >= segments):
        raise ValueError(f"blend_weights: vertex labels must lie in [0, {segments}), got [{labels.min()}, {labels.max()}]")
    w0 = sp.csr_matrix((np.ones(v), (np.arange(v), labels)), shape=(v, segments))
    if width is not None and points is None:
        raise ValueError("blend_weights: width needs points")
    if (rings <= 0 and width is None) or v == 0 or (width is not None and width <= 0):
        return w0
    adj = vertex_adjacency(triangles, v).tocoo()
    if points is not None:
        p = np.asarray(points, dtype=np.float64)
        length = np.linalg.norm(p[adj.row] - p[adj.col], axis=1)
        data = 1.0 / np.maximum(length, 1e-12 * max(float(length.max(initial=0.0)), 1e-300))
        adj = sp.csr_matrix((data, (adj.row, adj.col)), shape=(v, v))
    else:
        adj = adj.tocsr()
    pattern = (adj != 0).astype(np.float64)
    cross = adj.tocoo()
    boundary = np.zeros(v, bool)
    other = labels[cross.row] != labels[cross.col]
    boundary[cross.row[other]] = True
    band = boundary.copy()
    if width is not None:
        lengths = sp.csr_matrix((1.0 / adj.data, adj.indices, adj.indptr), shape=(v, v))
        if boundary.any():
            dist = csgraph.dijkstra(lengths, indices=np.flatnonzero(boundary), min_only=True, limit=float(width))
            band |= np.isfinite(dist)
    else:
        front = boundary.astype(np.float64)
        for _ in range(int(rings) - 1):                 # grow the band ring by ring
            front = pattern @ front
            band |= front > 0
    if not band.any():
        return w0
    inside = np.flatnonzero(band)
    outside = np.flatnonzero(~band)
    degree = np.asarray(adj.sum(axis=1)).ravel()
    lap = sp.diags(degree) - adj
    alpha = 1e-9 * float(degree.mean())
    a_bb = (lap[inside][:, inside] + alpha * sp.identity(inside.size)).tocsc()
    rhs = -(lap[inside][:, outside] @ w0[outside]) + alpha * w0[inside]
    solved = spla.splu(a_bb).solve(np.asarray(rhs.todense()))
    solved = np.clip(solved, 0.0, None)
    solved /= solved.sum(axis=1, keepdims=True)
    solved[solved < 1e-12] = 0.0
    solved /= solved.sum(axis=1, keepdims=True)
    keep = sp.diags((~band).astype(np.float64)) @ w0
    place = sp.csr_matrix((np.ones(inside.size), (inside, np.arange(inside.size))), shape=(v, inside.size))
    return (keep + place @ sp.csr_matrix(solved)).tocsr()



def top_weights(weights, count: int) -> tuple[np.ndarray, np.ndarray]:
    """(indices (n, count) int64, weights (n, count) float64): each row's `count` largest entries
    of a (n, S) weight matrix (sparse or dense), renormalised to sum 1 per row. Rows with fewer
    than `count` nonzero entries, or fewer than `count` columns, pad with weight 0 at index 0.
    Skinning keeps these: UsdSkel's joint influences, a contact point's blend segments."""
    dense = weights.toarray() if sp.issparse(weights) else np.asarray(weights, dtype=np.float64)
    k = min(int(count), dense.shape[1])
    order = np.argsort(-dense, axis=1, kind="stable")[:, :k]
    kept = np.take_along_axis(dense, order, axis=1)
    order = np.where(kept > 0, order, 0)
    kept = kept / kept.sum(axis=1, keepdims=True)
    if k < count:
        order = np.pad(order, ((0, 0), (0, count - k)))
        kept = np.pad(kept, ((0, 0), (0, count - k)))
    return order.astype(np.int64), kept

def blended_displacements(weights, displacement: np.ndarray) -> np.ndarray:
    """The "blend" field W @ displacement for every frame in one product: (F, V, 3) float64.
    weights: (V, S) sparse or dense; displacement: (F, S, 3)."""
    d = np.asarray(displacement, dtype=np.float64)
    f, s = d.shape[0], d.shape[1]
    moved = np.asarray(weights @ d.transpose(1, 0, 2).reshape(s, f * 3)).reshape(-1, f, 3).transpose(1, 0, 2)
    return np.ascontiguousarray(moved)


def apply_com_displacements(points: np.ndarray, weights, displacement: np.ndarray) -> np.ndarray:
    """Move the vertices: points + W @ displacement, every frame in one product.

    points: (F, V, 3) float64; weights: (V, S) sparse or dense; displacement: (F, S, 3) float64
    (x_optimised − x_initial, in the points' units). Returns (F, V, 3) float64.
    """
    return np.asarray(points, dtype=np.float64) + blended_displacements(weights, displacement)


def edge_length_changes(points_a: np.ndarray, points_b: np.ndarray, triangles: np.ndarray,
                        reference: np.ndarray | None = None) -> np.ndarray:
    """Relative edge-length changes |ℓ_b − ℓ_a| / ℓ_ref of every edge in every frame (flat array).

    points_a, points_b: (F, V, 3) (or (V, 3)) float64; triangles: (T, 3) int64.
    reference: None -> ℓ_ref = ℓ_a, the edge in the same frame of points_a; or (V, 3) points
        (e.g. the rest pose) whose edge lengths are the denominators. A transferred animation
        can squash a few edges to a fraction of their rest length in some frame, and then a
        millimetre of change reads as a huge per-frame ratio; the rest-length form does not.
    Edges of zero reference length are skipped.
    """
    edges, _ = unique_edges(triangles)
    a = np.asarray(points_a, dtype=np.float64)
    b = np.asarray(points_b, dtype=np.float64)
    la = np.linalg.norm(a[..., edges[:, 0], :] - a[..., edges[:, 1], :], axis=-1)
    lb = np.linalg.norm(b[..., edges[:, 0], :] - b[..., edges[:, 1], :], axis=-1)
    if reference is None:
        lr = la
    else:
        r = np.asarray(reference, dtype=np.float64)
        lr = np.broadcast_to(np.linalg.norm(r[edges[:, 0]] - r[edges[:, 1]], axis=-1), la.shape)
    ok = lr > 0
    return np.abs(lb[ok] - la[ok]) / lr[ok]


def _block_lengths(points: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Edge lengths (f, E) of a block of frames (f, V, 3), in float64; the same values as
    np.linalg.norm of the differences (the same operations in the same order)."""
    return _edge_major_lengths(points, edges).T


def _edge_major_lengths(points: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """_block_lengths as a contiguous (E, f). Each coordinate is taken as a contiguous (V, f)
    column block, so an edge's gather reads f values in a row rather than one 3-vector per frame
    (3.5x faster on 134 782 vertices, 8 frames a block)."""
    e0, e1 = edges[:, 0], edges[:, 1]
    total = None
    for k in range(points.shape[-1]):
        x = np.ascontiguousarray(np.asarray(points[..., k], dtype=np.float64).T)      # (V, f)
        d = x[e0]
        d -= x[e1]
        d *= d
        total = d if total is None else np.add(total, d, out=total)
    return np.sqrt(total, out=total)


def edge_change_figures(points_a: np.ndarray, points_b: np.ndarray, triangles: np.ndarray,
                        percentile: float = 99.0, block: int = 1 << 22) -> tuple[float, float]:
    """(largest, `percentile`) of edge_length_changes(points_a, points_b, triangles), the frames
    a block of about `block` frame × edge values at a time (each block's temporaries are
    about 40 bytes a value). The percentile is exactly np.percentile's (linear interpolation) of all
    the values: only the values that can hold it are kept from block to block, the largest
    (1 − percentile/100) · frames · edges + 2 of them."""
    edges, _ = unique_edges(triangles)
    a_all, b_all = np.asarray(points_a), np.asarray(points_b)
    if a_all.ndim == 2:
        a_all, b_all = a_all[None], b_all[None]
    limit = int(np.ceil((1.0 - percentile / 100.0) * a_all.shape[0] * len(edges))) + 2
    step = max(1, block // max(len(edges), 1))
    kept, total = np.zeros(0), 0
    for lo in range(0, a_all.shape[0], step):
        la = _edge_major_lengths(a_all[lo:lo + step], edges)     # (E, f): the order of the values
        lb = _edge_major_lengths(b_all[lo:lo + step], edges)     # does not matter here
        change = np.subtract(lb, la, out=lb)
        if (la > 0).all():                                 # the usual case: no copies by a mask
            change = np.abs(change, out=change).ravel()
            change /= la.ravel()
        else:
            ok = la > 0
            change = np.abs(change[ok]) / la[ok]
        total += change.size
        kept = np.concatenate([kept, change])
        if kept.size > 2 * limit:
            kept = np.partition(kept, kept.size - limit)[kept.size - limit:]
    if total == 0:
        return 0.0, 0.0
    top = np.sort(kept)                                    # the largest values; top[0] has rank `first`
    first = total - top.size
    rank = percentile / 100.0 * (total - 1)                # np.percentile's "linear" position
    below = int(np.floor(rank))
    lo_val = top[below - first]
    hi_val = top[min(below + 1 - first, top.size - 1)]
    return float(top[-1]), float(lo_val + (hi_val - lo_val) * (rank - below))


def max_edge_change(points_a: np.ndarray, points_b: np.ndarray, triangles: np.ndarray,
                    reference: np.ndarray | None = None) -> float:
    """Largest relative edge-length change over all edges and frames (see edge_length_changes)."""
    change = edge_length_changes(points_a, points_b, triangles, reference)
    return float(change.max()) if change.size else 0.0


class SmoothSolver:
    """The "smooth" method's linear map from segment COM displacements to vertex displacements,
    factored once (module docstring).

    points: (F, V, 3) the animation being edited (its shortest edge lengths set the stiffness)
    vertex_labels: (V,) segment of each vertex
    weights: optional sparse (S, V) rows, each vertex's weight in its segment's COM (rows
        summing to 1, e.g. com.vertex_weights); default the vertex mean of each segment
    """

    def __init__(self, points: np.ndarray, triangles: np.ndarray, vertex_labels: np.ndarray,
                 segments: int, weights=None):
        p = np.asarray(points)
        if p.ndim == 2:
            p = p[None]
        labels = np.asarray(vertex_labels, dtype=np.int64).reshape(-1)
        n_v = labels.size
        edges, _ = unique_edges(triangles)
        length = shortest_lengths(p, edges)
        typical = float(np.median(length)) if length.size else 1.0
        w = typical / np.maximum(length, 1e-3 * typical)
        adj = sp.coo_matrix((np.r_[w, w], (np.r_[edges[:, 0], edges[:, 1]], np.r_[edges[:, 1], edges[:, 0]])),
                            shape=(n_v, n_v)).tocsr()
        lap = sp.diags(np.asarray(adj.sum(axis=1)).ravel()) - adj
        if weights is None:
            counts = np.bincount(labels, minlength=segments).astype(np.float64)
            rows_all = sp.csr_matrix((1.0 / np.maximum(counts[labels], 1.0), (labels, np.arange(n_v))),
                                     shape=(segments, n_v))
        else:
            rows_all = sp.csr_matrix(weights)
        used = np.flatnonzero(np.asarray(abs(rows_all).sum(axis=1)).ravel() > 0)
        rows = rows_all[used]
        # vertices in no edge would make the system singular: tie them to their segment's COM
        lonely = np.asarray(adj.sum(axis=1)).ravel() == 0
        if lonely.any():
            lap = lap + sp.diags(lonely.astype(np.float64))
        self.labels, self.used, self.lonely, self.n_v = labels, used, lonely, n_v
        # The field is linear in the displacements and the same map for x, y and z, so one solve
        # per segment gives it whole: basis[:, s] is the field when segment s moves by 1 (its
        # constraint row, and its lonely vertices) and every other segment stays.
        rhs = np.zeros((n_v + used.size, segments))
        rhs[n_v + np.arange(used.size), used] = 1.0
        rhs[np.flatnonzero(lonely), labels[lonely]] = 1.0
        self.basis = np.ascontiguousarray(spla.splu(sp.bmat([[lap, rows.T], [rows, None]]).tocsc())
                                          .solve(rhs)[:n_v])                       # (V, S)

    def rows(self, vertices) -> np.ndarray:
        """(k, S): each given vertex's displacement when one segment moves by 1 (the field's rows)."""
        return self.basis[np.asarray(vertices, dtype=np.int64)]

    def solve(self, displacement: np.ndarray) -> np.ndarray:
        """Vertex displacements (F, V, 3) float64 for segment displacements (F, S, 3): basis @
        displacement, a frame at a time."""
        disp = np.asarray(displacement, dtype=np.float64)
        out = np.empty((disp.shape[0], self.n_v, 3))
        for f in range(disp.shape[0]):                   # a loop over frames: (V, S) @ (S, 3)
            np.matmul(self.basis, disp[f], out=out[f])
        return out


class BlendField:
    """The "blend" method as a field: each vertex moves by its (V, S) blend weights times the
    segments' displacements (blended_displacements)."""

    def __init__(self, weights):
        self.weights = weights

    def rows(self, vertices) -> np.ndarray:
        w = self.weights[np.asarray(vertices, dtype=np.int64)]
        return w.toarray() if sp.issparse(w) else np.asarray(w)

    def solve(self, displacement: np.ndarray) -> np.ndarray:
        return blended_displacements(self.weights, displacement)


def carry_field(points: np.ndarray, triangles: np.ndarray, vertex_labels: np.ndarray, segments: int,
                method: str = "smooth", **options):
    """The linear map from segment COM displacements to vertex displacements that deform_to_coms
    applies (before its per-frame translation and corrective passes): a SmoothSolver ("smooth";
    options: weights) or a BlendField ("blend"; options: rings). Both have rows(vertices) (k, S)
    and solve(displacement) (F, S, 3) -> (F, V, 3)."""
    options = _known_options(method, options)
    if method == "smooth":
        return SmoothSolver(points, triangles, vertex_labels, segments, options.get("weights"))
    return BlendField(blend_weights(triangles, vertex_labels, segments, rings=options.get("rings", 3),
                                    points=np.asarray(np.asarray(points)[0], dtype=np.float64)))


def shortest_lengths(points: np.ndarray, edges: np.ndarray, block: int = 1 << 22) -> np.ndarray:
    """Each edge's shortest length over the frames: (E,), the frames a block at a time."""
    shortest = np.full(len(edges), np.inf)
    step = max(1, block // max(len(edges), 1))
    for lo in range(0, points.shape[0], step):
        np.minimum(shortest, _block_lengths(points[lo:lo + step], edges).min(axis=0), out=shortest)
    return shortest


def smooth_displacements(points: np.ndarray, triangles: np.ndarray, vertex_labels: np.ndarray,
                         segments: int, displacement: np.ndarray, weights=None) -> np.ndarray:
    """The "smooth" method (module docstring): vertex displacements (F, V, 3).

    points: (F, V, 3) the animation being edited (its edge lengths set the stiffness);
    vertex_labels: (V,) segment of each vertex; displacement: (F, S, 3) COM displacements.
    Every segment's weighted vertex mean (weights: SmoothSolver; default the plain mean) moves
    by exactly its displacement; a segment with no vertex is ignored.
    """
    return SmoothSolver(points, triangles, vertex_labels, segments, weights).solve(displacement)


def _deform_smooth(points, triangles, vertex_labels, segments, displacement, weights=None):
    return np.asarray(points, dtype=np.float64) + smooth_displacements(points, triangles, vertex_labels,
                                                                       segments, displacement, weights)


def _deform_blend(points, triangles, vertex_labels, segments, displacement, rings: int = 3):
    p = np.asarray(points, dtype=np.float64)
    weights = blend_weights(triangles, vertex_labels, segments, rings=rings, points=p[0] if p.ndim == 3 else p)
    return apply_com_displacements(p, weights, displacement)


METHODS = {"smooth": _deform_smooth, "blend": _deform_blend}
DEFAULT_METHOD = "smooth"
_OPTIONS = {"blend": {"rings"}, "smooth": {"weights"}}


def _known_options(method: str, options: dict) -> dict:
    import warnings

    if method not in METHODS:
        raise ValueError(f"deform: unknown method {method!r}; choose one of {sorted(METHODS)}")
    unknown = sorted(set(options) - _OPTIONS[method])
    if unknown:
        warnings.warn(f"deform(method={method!r}) ignores unknown options {unknown}", stacklevel=3)
    return {k: v for k, v in options.items() if k in _OPTIONS[method]}


def deform(points: np.ndarray, triangles: np.ndarray, vertex_labels: np.ndarray, segments: int,
           displacement: np.ndarray, method: str = DEFAULT_METHOD, **options) -> np.ndarray:
    """Move the vertices (F, V, 3) by the segments' COM displacements (F, S, 3) with a METHODS entry.

    Options: "blend" takes rings (default 3); "smooth" takes weights (SmoothSolver). Unknown
    options are warned about.
    """
    options = _known_options(method, options)
    return METHODS[method](points, triangles, vertex_labels, segments, displacement, **options)


@dataclass(frozen=True)
class CarriedDeformation:
    """The outcome of :func:`deform_to_coms`.

    points: (F, V, 3) float64 the deformed animation
    measured: what `measure` returned for those points (the last measurement)
    passes: how many corrective passes ran after the first solve
    body_error: (F,) |measured body COM − goal body COM|, in the points' units
    segment_error: (F, S) |measured segment COM − goal|
    """

    points: np.ndarray
    measured: object
    passes: int
    body_error: np.ndarray
    segment_error: np.ndarray


def deform_to_coms(points: np.ndarray, triangles: np.ndarray, vertex_labels: np.ndarray, segments: int,
                   goal_com: np.ndarray, masses: np.ndarray, measure, body_com, *,
                   method: str = DEFAULT_METHOD, tolerance: float = 0.0, max_passes: int = 2,
                   start_com: np.ndarray | None = None, block_elements: int = 1 << 22,
                   field=None, **options) -> CarriedDeformation:
    """Deform an animation until the COMs measured on the mesh are the goal COMs.

    points: (F, V, 3) float32 or float64 (the result has the same dtype: a float32 clip stays
    float32, each value rounded once from float64); goal_com: (F, S, 3) the segment COMs wanted;
    masses: (S,) kg (the body goal is their weighted mean of goal_com)
    measure(points) -> object with .com (F, S, 3) and .body_com (F, 3): the COM rule
        (e.g. kinematics.com_curves); body_com(points) -> (F, 3): the solid's COM alone (cheap)
    tolerance: stop when every segment COM is within this distance of its goal
    start_com: (F, S, 3) measure(points).com when the caller has it already
    field: carry_field(...) of these points when the caller has made it already (the COM model's
        ground rows use the same field)
    measure may change the points it is given in place (round them as the stage stores them):
    they are this function's own, and each pass solves them anew.
    The first solve moves each segment's weighted vertex mean by goal − measured. The whole
    frame is then translated so that the solid's COM is the goal's exactly (a translation moves
    a solid's COM by itself). Each corrective pass adds the remaining segment error to the
    displacements, solves again (same factorisation) and re-translates; at most max_passes.
    Every step is per frame, so it runs over blocks of frames of at most block_elements values.
    """
    p = np.asarray(points)                                  # float32 or float64, never copied whole
    goal = np.asarray(goal_com, dtype=np.float64)
    m = np.asarray(masses, dtype=np.float64)
    goal_body = np.einsum("s,fsi->fi", m / m.sum(), goal)
    field = (carry_field(p, triangles, vertex_labels, segments, method, **options) if field is None else field).solve
    step = max(1, int(block_elements) // max(3 * p.shape[1], 1))

    def place(d, out):
        """out = points + field(d), translated per frame onto the goal's body COM: float64 blocks
        of frames, each rounded once into out's dtype."""
        for lo in range(0, p.shape[0], step):
            x = field(d[lo:lo + step])
            x += p[lo:lo + step]
            x += (goal_body[lo:lo + step] - body_com(x))[:, None, :]
            out[lo:lo + step] = x
        return out

    disp = goal - (measure(p).com if start_com is None else np.asarray(start_com, dtype=np.float64))
    passes = 0
    moved = np.empty(p.shape, dtype=p.dtype if p.dtype in (np.float32, np.float64) else np.float64)
    while True:
        place(disp, moved)                                   # one array for every pass
        measured = measure(moved)
        error = goal - measured.com
        seg_err = np.linalg.norm(error, axis=-1)
        if passes >= max_passes or seg_err.max(initial=0.0) <= tolerance:
            break
        disp = disp + error
        passes += 1
    return CarriedDeformation(moved, measured, passes,
                              np.linalg.norm(goal_body - measured.body_com, axis=-1), seg_err)


def skin(points: np.ndarray, weights, before: tuple, after: tuple, offset_in: np.ndarray,
         offset_out: np.ndarray, block_elements: int = 1 << 22) -> np.ndarray:
    """The mesh moved by each segment's change of transform, blended by the weights.

    points: (F, V, 3) the initial mesh (float32 or float64, metres, world); weights: (V, S) sparse,
    rows summing to 1 (blend_weights: 1 inside a segment); before: (rotations (F, S, 3, 3),
    translations (F, S, 3)) of the initial articulated motion (rigid), after: the optimised one's
    maps (linear parts (F, S, 3, 3), offsets (F, S, 3); rigid, or with its legs' strains:
    models.skeleton.affine), both about a travel path: offset_in (F, 3) is the mesh's path,
    offset_out (F, 3) the result's. Each vertex goes to Σ_s w_vs (A_s (x − offset_in) + b_s) +
    offset_out with A_s = R_s' R_sᵀ and b_s = t_s' − A_s t_s: a vertex inside a segment moves with
    it (rigidly, unless its leg stretches). Returns (F, V, 3) in the
    points' dtype, each value rounded once.
    """
    p = np.asarray(points)
    w = sp.csr_matrix(weights)
    rot0, t0 = before
    rot1, t1 = after
    a = rot1 @ np.swapaxes(rot0, -1, -2)                                        # (F, S, 3, 3)
    b = t1 - np.einsum("fsij,fsj->fsi", a, t0)
    b = b - np.einsum("fsij,fj->fsi", a, np.asarray(offset_in, np.float64)) + np.asarray(offset_out, np.float64)[:, None]
    affine = np.concatenate([a, b[..., None]], axis=-1)                       # (F, S, 3, 4): [A_s | b_s]
    out = np.empty(p.shape, dtype=p.dtype if p.dtype in (np.float32, np.float64) else np.float64)
    step = max(1, int(block_elements) // max(12 * p.shape[1], 1))
    for lo in range(0, p.shape[0], step):
        hi = min(lo + step, p.shape[0])
        n = hi - lo
        # each vertex's blended affine map Σ_s w_vs [A_s | b_s], one sparse product a block of frames,
        # laid out (V, 3, 4, n) so that every coordinate below is a contiguous (V, n) column
        # (2.3x faster than a loop over segments gathering each one's vertices, 134 782 vertices)
        m = (w @ affine[lo:hi].transpose(1, 2, 3, 0).reshape(w.shape[1], -1)).reshape(-1, 3, 4, n)
        x = [np.ascontiguousarray(np.asarray(p[lo:hi, :, k], dtype=np.float64).T) for k in range(3)]   # (V, n)
        for i in range(3):
            y = m[:, i, 3] + m[:, i, 0] * x[0]
            y += m[:, i, 1] * x[1]
            y += m[:, i, 2] * x[2]
            out[lo:hi, :, i] = y.T
    return out

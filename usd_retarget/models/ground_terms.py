"""The COM model's ground terms: stance contacts held still (skate) and on the ground (stance
height), no penetration, balance over the support polygon, and free fall in flight, as
constraints and a least-squares term of its program (solvers.convex items of "general" form)."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from ..ground.analysis import Ground, contact_pairs

SKATE_TOLERANCE = 0.005       # m per frame a stance contact may slide


BALLISTIC_WEIGHT = 0.01       # of the free-fall term against the momentum terms (docs/method.md: the trade-off)
FLOOR_POINTS = 64             # per frame: the lowest vertices "floor" holds
FLOOR_REACH = 0.005           # of the body height: how far above a frame's lowest point they may be
ROW_SCALE = 0.001             # of the body height: what a violation of the body's rows is measured in
SINK_WEIGHT = 1e-3            # of the "sink" term against the momentum terms (docs/method.md)
GRAVITY = 9.80665             # m/s²


def start_heights(problem, path_before: np.ndarray, path_after: np.ndarray, up: int) -> np.ndarray:
    """(F, S) each segment COM's coordinate along up at δ = 0 in the problem's variables (about the
    travel path): x0 less the change of travel (the optimised world COM is x + path_after)."""
    change = np.asarray(path_after, np.float64) - np.asarray(path_before, np.float64)
    return problem.x0[:, :, up] - change[:, None, up]


def up_coordinates(points_m: np.ndarray, up: int) -> np.ndarray:
    """(F, V) every vertex's coordinate along up, metres: a view of the points, no copy (the rows
    take the ground's height off the few values they keep, in float64)."""
    return np.asarray(points_m)[:, :, up]


def segment_slides(points: np.ndarray, ground: Ground, vertex_labels: np.ndarray, segments: int):
    """Per step t -> t+1 and segment, the mean slide of its contact points that are in contact
    at both frames: (F−1, S, 3) (zero where there is none) and the count (F−1, S)."""
    t, v = contact_pairs(ground)
    n = np.asarray(points).shape[0]
    lab = np.asarray(vertex_labels, dtype=np.int64)[v]
    slide = np.asarray(np.asarray(points)[t + 1, v], dtype=np.float64) - np.asarray(points)[t, v]
    key = t * segments + lab
    count = np.bincount(key, minlength=(n - 1) * segments).astype(np.float64)
    mean = np.stack([np.bincount(key, weights=slide[:, k], minlength=(n - 1) * segments) for k in range(3)], 1)
    mean = mean / np.maximum(count, 1.0)[:, None]
    return mean.reshape(n - 1, segments, 3), count.reshape(n - 1, segments)


def segment_lowest(points: np.ndarray, vertex_labels: np.ndarray, segments: int, up: int,
                   block_elements: int = 1 << 22) -> np.ndarray:
    """Each segment's lowest coordinate along `up` in every frame: (F, S) float64, inf for a
    segment without vertices. points: (F, V, 3) float32 or float64, read a block of frames at a time."""
    p = np.asarray(points)
    lab = np.asarray(vertex_labels, dtype=np.int64)
    order = np.argsort(lab, kind="stable")
    bounds = np.searchsorted(lab[order], np.arange(segments + 1))
    filled = bounds[1:] > bounds[:-1]
    low = np.full((p.shape[0], segments), np.inf)
    step = max(1, int(block_elements) // max(p.shape[1], 1))
    for lo in range(0, p.shape[0] if filled.any() else 0, step):
        heights = p[lo:lo + step, :, up][:, order]
        low[lo:lo + step, filled] = np.minimum.reduceat(heights, bounds[:-1][filled], axis=1)
    return low


def lowest_vertices(points: np.ndarray, vertex_labels: np.ndarray, segments: int, up: int) -> np.ndarray:
    """Each segment's lowest vertex along `up` in every frame: (F, S) int64 vertex indices (0 for
    a segment without vertices; segment_lowest gives it inf); a loop over segments, each
    vectorised over frames and vertices."""
    p = np.asarray(points)
    lab = np.asarray(vertex_labels, dtype=np.int64)
    out = np.zeros((p.shape[0], segments), dtype=np.int64)
    for i in range(segments):
        idx = np.flatnonzero(lab == i)
        if idx.size:
            out[:, i] = idx[np.argmin(p[:, idx, up], axis=1)]
    return out


FIELD_PRUNE = 1e-3            # field weights below this are left out of the rows (and their start)


def _field_weights(field, vertices) -> np.ndarray:
    """(k, S) the field's rows for the vertices, weights below FIELD_PRUNE set to 0."""
    g = np.asarray(field.rows(vertices), np.float64)
    return np.where(np.abs(g) >= FIELD_PRUNE, g, 0.0)


def field_rows(basis, field, frames: np.ndarray, vertices: np.ndarray, up: int) -> sp.csr_matrix:
    """(k, F·S·3) rows, one per pair (frames[r], vertices[r]): that vertex's coordinate change
    along up at that frame, Σ_j G[v, j] x_j,up(t) with x = B c, as the carried mesh moves it
    (G = field.rows: the vertex's displacement when segment j's COM moves by 1, before
    deform_to_coms' per-frame translation and corrective passes; on horse -> camel those add
    0.3 mm RMS to a change of 2.4 mm). Weights below FIELD_PRUNE are left out (_field_weights)."""
    t = np.asarray(frames, np.int64)
    g = _field_weights(field, vertices)                                         # (k, S)
    s = g.shape[1]
    B = basis.B.tocsr()
    start, stop = B.indptr[t], B.indptr[t + 1]
    width = int((stop - start).max(initial=0))
    slot = start[:, None] + np.arange(width)[None, :]                          # (k, w): B's nonzeros in row t
    live = slot < stop[:, None]
    slot = np.where(live, slot, 0)
    tau, bval = B.indices[slot], np.where(live, B.data[slot], 0.0)
    r = np.broadcast_to(np.arange(t.size)[:, None, None], (t.size, width, s))
    c = tau[:, :, None] * (3 * s) + 3 * np.arange(s)[None, None, :] + up
    d = bval[:, :, None] * g[:, None, :]
    keep = d != 0
    return sp.csr_matrix((d[keep], (r[keep], c[keep])), shape=(t.size, B.shape[0] * s * 3))


def _field_start(field, frames, vertices, start_up: np.ndarray) -> np.ndarray:
    """Σ_j G[v, j] start_j,up(t) per pair: the rows' value at δ = 0 (start_up (F, S))."""
    return np.einsum("kj,kj->k", _field_weights(field, vertices), start_up[np.asarray(frames)])


def body_rows(basis, field, h: np.ndarray, ground: Ground, start_up: np.ndarray, unit: float, *,
              penetration: bool, stance: bool, points: int = FLOOR_POINTS) -> list:
    """The ground as the whole body meets it in each frame, vertex by vertex through the carried
    field (field_rows), which is what the outside figures measure (ground.outside): h(t, v) a
    vertex's height above the ground, m(t) = min_v h(t, v).

    - "floor" (AtLeast, --no-penetration): no vertex ends below min(0, m(t)): above the ground it
      stays above it, and nothing sinks deeper than the frame's deepest point already was. Held
      on the `points` lowest vertices of each frame within FLOOR_REACH of the body height of m(t).
    - "stance_low" (AtLeast, with skate): in a frame not in flight, the frame's lowest vertex ends
      at most max(0, m(t)) high: a floating stance frame floats no higher, a sunk one may come up
      to the ground.

    Both hold at the start (δ = 0), so the start stays feasible. h: up_coordinates (F, V), so
    h − the ground's height is each vertex's height above it; start_up: (F, S) start_heights.
    The floor's other vertices are checked after a solve (missed_floor, missed_rows)."""
    from ..solvers.convex import AtLeast

    f = h.shape[0]
    scale = ROW_SCALE * ground.body_height * unit
    height = ground.height * unit
    m = h.min(axis=1).astype(np.float64) - height
    out = []
    if penetration:
        k = min(int(points), h.shape[1])
        order = np.argpartition(h, k - 1, axis=1)[:, :k] if k < h.shape[1] else np.broadcast_to(np.arange(k), (f, k))
        hv = np.take_along_axis(h, order, axis=1).astype(np.float64) - height              # (F, k)
        live = hv <= m[:, None] + FLOOR_REACH * ground.body_height * unit
        t_idx, v_idx = np.repeat(np.arange(f), k), order.ravel()
        bound = np.minimum(0.0, m)[:, None] - hv + _field_start(field, t_idx, v_idx, start_up).reshape(f, k)
        out.append(AtLeast("floor", "--no-penetration", tuple(f"lowest vertex {r + 1}" for r in range(k)), (f, k),
                           field_rows(basis, field, t_idx, v_idx, ground.up),
                           np.where(live, bound, -np.inf).ravel(), np.full(f * k, scale)))
    if stance:
        standing = ~np.asarray(ground.flight, bool)
        t_idx, lowest = np.arange(f), h.argmin(axis=1)
        bound = -(np.maximum(0.0, m) - m + _field_start(field, t_idx, lowest, start_up))
        out.append(AtLeast("stance_low", "--skate-tolerance", ("lowest vertex",), (f, 1),
                           -field_rows(basis, field, t_idx, lowest, ground.up), np.where(standing, bound, -np.inf),
                           np.full(f, scale)))
    return out


MISSED_SLACK = 0.1            # of ROW_SCALE: how far under the floor a vertex may end before missed_floor adds it


def missed_floor(field, h: np.ndarray, ground: Ground, start_up: np.ndarray, x: np.ndarray, unit: float,
                 block_elements: int = 1 << 22) -> tuple[np.ndarray, np.ndarray]:
    """(frames, vertices) of every vertex that the solution x (F, S, 3, about the travel path) puts
    under the floor (body_rows: min(0, m(t))) by more than MISSED_SLACK · ROW_SCALE of the body
    height, through the field (as field_rows see it, weights below FIELD_PRUNE left out): the floor's
    rows hold each frame's lowest vertices at the start, not every vertex. start_up: start_heights."""
    f, v = h.shape
    g = _field_weights(field, np.arange(v))                                     # (V, S)
    height = ground.height * unit
    floor = np.minimum(0.0, h.min(axis=1).astype(np.float64) - height) - MISSED_SLACK * ROW_SCALE * ground.body_height * unit
    rise = np.asarray(x, np.float64)[:, :, ground.up] - start_up                 # (F, S)
    frames, vertices = [], []
    step = max(1, int(block_elements) // max(v, 1))
    for lo in range(0, f, step):
        new = np.asarray(h[lo:lo + step], np.float64) - height + rise[lo:lo + step] @ g.T
        t, k = np.nonzero(new < floor[lo:lo + step, None])
        frames.append(t + lo)
        vertices.append(k)
    return np.concatenate(frames), np.concatenate(vertices)


def missed_rows(basis, field, h: np.ndarray, ground: Ground, start_up: np.ndarray, unit: float,
                missed: tuple):
    """The floor (body_rows' rule: no vertex below min(0, m(t))) on the (frames, vertices) pairs
    `missed` (missed_floor's), as an AtLeast block "floor_missed" of (F, most pairs in a frame)
    items; the unused items are unbounded."""
    from ..solvers.convex import AtLeast

    f = h.shape[0]
    height = ground.height * unit
    m = h.min(axis=1).astype(np.float64) - height
    t_add, v_add = (np.asarray(a, np.int64) for a in missed)
    order = np.argsort(t_add, kind="stable")
    t_add, v_add = t_add[order], v_add[order]
    slot = np.arange(t_add.size) - np.searchsorted(t_add, t_add)               # rank within its frame
    width = int(slot.max(initial=0)) + 1
    grid_v = np.zeros((f, width), np.int64)
    grid_v[t_add, slot] = v_add
    grid_b = np.full((f, width), -np.inf)
    hv = h[t_add, v_add].astype(np.float64) - height
    grid_b[t_add, slot] = np.minimum(0.0, m[t_add]) - hv + _field_start(field, t_add, v_add, start_up)
    t_idx = np.repeat(np.arange(f), width)
    return AtLeast("floor_missed", "--no-penetration", tuple(f"vertex {r + 1}" for r in range(width)),
                   (f, width), field_rows(basis, field, t_idx, grid_v.ravel(), ground.up),
                   grid_b.ravel(), np.full(f * width, ROW_SCALE * ground.body_height * unit))


SLIDE_WEIGHT = 1e-3           # of the "slide" term against the momentum terms (docs/method.md)
SLIDE_REACH = 0.02            # of the body height: the vertices near the ground it takes (as ground.outside)


def slide_term(problem, field, points_m: np.ndarray, ground: Ground, start: np.ndarray, unit: float, *,
               weight: float = SLIDE_WEIGHT, reach: float = SLIDE_REACH):
    """The slides of every vertex near the ground, as the carried field moves them, as a
    least-squares term (convex.LeastSquares "slide"): weight · Σ_t (M / Δt)² mean_v |s_v(t) +
    Σ_j G[v, j] (δ_j(t+1) − δ_j(t))|² over the clip's steps t -> t+1 (none across a loop's seam, where
    a travelling clip jumps back) and the vertices v within reach of
    the body height of the ground in both frames at the start (the outside figures' selection,
    ground.outside), s_v its ground-plane step less the belt's at the start, δ = x − start.

    Per step the vertices' sum is a quadratic in the segments' displacements alone: Q = G_Nᵀ G_N
    (S × S) and q = G_Nᵀ s_N, so the term has at most S rows per step and ground axis whatever
    the vertex count (Q = U Λ Uᵀ: rows Λ^½ Uᵀ Δδ + Λ^-½ Uᵀ q, the same sum less a constant).
    start: (F, S, 3) the COMs at δ = 0 in the problem's variables; unit: metres per stage unit.
    None when no vertex is near the ground in two consecutive frames, or weight is 0."""
    from ..solvers.convex import LeastSquares

    op = problem.operator
    p = np.asarray(points_m)
    f, s = problem.frames, problem.segments
    up, along = ground.up, list(ground.along)
    limit = ground.height * unit + reach * ground.body_height * unit
    step_s = np.diff(op.seconds)                  # the clip's own steps, none across a loop's seam (as outside)
    belt = np.asarray(ground.belt, np.float64)[along] * unit
    rate = np.sqrt(weight) * float(problem.masses.sum()) / float(np.median(step_s[step_s > 0]))
    g_all = field.rows(np.arange(p.shape[1]))
    B = op.B.tocsr()
    rows, cols, vals, rhs = [], [], [], []
    count = 0
    for t in range(f - 1) if weight > 0 else ():      # a loop over steps, vectorised over vertices
        u = t + 1
        near = np.flatnonzero((p[t, :, up] <= limit) & (p[u, :, up] <= limit))
        if not near.size:
            continue
        g = np.asarray(g_all[near], np.float64)                                   # (n, S)
        slide = (np.asarray(p[u, near][:, along], np.float64) - p[t, near][:, along]
                 - belt[None, :] * step_s[t])                                      # (n, 2)
        lam, vec = np.linalg.eigh(g.T @ g)
        keep = lam > 1e-9 * max(float(lam.max()), 1e-300)
        w = np.sqrt(lam[keep])[:, None] * vec[:, keep].T                          # (r, S)
        d = (vec[:, keep].T @ (g.T @ slide)) / np.sqrt(lam[keep])[:, None]          # (r, 2)
        moved = start[u][:, along] - start[t][:, along]                            # (S, 2) the start's step
        scale = rate / np.sqrt(near.size)
        diff = (B[u] - B[t]).tocoo()                                               # the step on control points
        r = w.shape[0]
        for k, axis in enumerate(along):
            base = count + k * r
            # rows i: Σ_τ diff[τ] Σ_j w[i, j] c[τ, j, axis]
            ii = np.broadcast_to(base + np.arange(r)[:, None, None], (r, diff.nnz, s))
            cc = np.broadcast_to(3 * (diff.col[None, :, None] * s + np.arange(s)[None, None, :]) + axis,
                                 (r, diff.nnz, s))
            vv = scale * w[:, None, :] * diff.data[None, :, None]
            rows.append(ii.ravel())
            cols.append(cc.ravel())
            vals.append(vv.ravel())
            rhs.append(scale * (w @ moved[:, k] - d[:, k]))
        count += 2 * r
    if not count:
        return None
    A = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                      shape=(count, B.shape[1] * s * 3))
    return LeastSquares("slide", A, np.concatenate(rhs))


def sink_term(problem, field, h: np.ndarray, ground: Ground, start_up: np.ndarray, unit: float, *,
              weight: float = SINK_WEIGHT):
    """Sunk frames lifted onto the ground, as a least-squares term (convex.LeastSquares "sink"):
    weight · Σ_t |M (Δh(t) + m(t)) / Δt|² over the frames whose lowest vertex is under the ground
    (m(t) < 0, its height), Δh that vertex's change (field_rows), M the body mass, Δt the frame
    step. In momentum units: a depth d left in one frame counts like moving the whole body by d in
    a frame step, times √weight. None when no frame is sunk, or weight is 0.

    Only sunk frames: pulling a floating stance frame's lowest vertex down too (the same term on
    m > 0) lowered the stance float on horse -> camel but brought swinging feet into the band near
    the ground, and the outside slide's p90 rose above the input's (docs/method.md). h:
    up_coordinates (F, V); start_up: (F, S) start_heights; unit: metres per stage unit (the
    ground's)."""
    from ..solvers.convex import LeastSquares

    m, lowest = h.min(axis=1).astype(np.float64) - ground.height * unit, h.argmin(axis=1)
    frames = np.flatnonzero(m < 0)
    if not frames.size or weight <= 0:
        return None
    step = problem.operator.step_seconds()
    rate = np.sqrt(weight) * float(problem.masses.sum()) / float(np.median(step[step > 0]))
    A = field_rows(problem.operator, field, frames, lowest[frames], ground.up) * rate
    b = (_field_start(field, frames, lowest[frames], start_up) - m[frames]) * rate
    return LeastSquares("sink", A.tocsr(), b)


def constraints(problem, ground: Ground, points_m: np.ndarray, vertex_labels: np.ndarray, *,
                path_before: np.ndarray, path_after: np.ndarray, skate: bool = True, penetration: bool = True,
                balance: bool = False, skate_tolerance: float = SKATE_TOLERANCE,
                meters_per_unit: float = 1.0, field=None, heights: np.ndarray | None = None) -> list:
    """The ground as convex constraints on a MomentumProblem's control points z (x = B c, metres).

    Flight is a term, not a constraint (ballistic_term): on the shared gallop a hard bound of
    0.1 g on free fall is infeasible together with planted stances on both sides of a 4-frame
    flight, so its figure is reported instead of enforced.

    The problem's positions are about a travel path: x0 = the initial COMs − path_before, and the
    optimised world COM of segment i is x_i(t) + path_after(t) (both (F, 3), metres). So the
    segment moves by δ_i(t) = x_i(t) − x0_i(t) + path_after(t) − path_before(t), and its mesh
    moves with it:

    - "skate" (NormAtMost, --skate-tolerance): for each step in which segment i has contact
      points in contact at both frames, their mean slide along the ground after the change,
      s_i(t) + δ_i(t+1) − δ_i(t), is at most max(tolerance, its slide before) long. It is never
      asked to be worse than it was, so the start stays feasible.
    - "stance_height" (AtLeast, with skate): a segment in contact keeps its lowest point down:
      δ_i along up is at most the skate tolerance (plus what it takes to leave the ground, when
      it was under it), so contacts neither lift off nor float.
    - "penetration" (AtLeast, --no-penetration): for each frame and segment whose lowest point
      comes within two contact bands of the ground, that point plus δ_i along up stays at or
      above the ground, or goes no deeper where it starts under it. Lifting a sunken foot
      alone would move one segment against its neighbours beyond the offset bound, so the
      start must stay feasible: the grounded transfer is what puts the feet on the ground.
    - "balance" (AtLeast, --balance): in each frame whose support polygon has three or more
      corners, the body COM's projection on the ground is on the inner side of every edge.

    field (geometry.deformation.carry_field, the carry's linear part): the rows then see vertices
    as the carry moves them, not segment COMs: stance_height each segment's lowest vertex, and
    "floor" and "stance_low" (body_rows) take the place of "penetration", the whole body in each
    frame, as the outside figures measure it. Without it (a caller that has no mesh field), the
    segment COMs' rows above. heights: up_coordinates(points_m, up) when the caller has it already.

    points_m: (F, V, 3) the target's world points in metres; ground: the target's, in its
    stage units (meters_per_unit turns its height and tolerances into metres).
    """
    from ..solvers.convex import AtLeast, NormAtMost

    op = problem.operator
    f, s = problem.frames, problem.segments
    n = f * s * 3
    up, along = ground.up, list(ground.along)
    p = np.asarray(points_m)                             # float32 or float64, never copied whole
    unit = float(meters_per_unit)
    height = ground.height * unit
    x0 = problem.x0
    path_after = np.asarray(path_after, dtype=np.float64)
    travel_change = path_after - np.asarray(path_before, dtype=np.float64)
    names = tuple(problem.labels)
    out = []
    eye_s = sp.identity(s, format="csr")

    def pick(axes):                            # (k, 3) selection of coordinates
        return sp.csr_matrix((np.ones(len(axes)), (np.arange(len(axes)), axes)), shape=(len(axes), 3))

    if skate and f >= 2 and ground.points.nnz:
        slide, count = segment_slides(p, ground, vertex_labels, s)             # (F−1, S, 3), (F−1, S)
        step = (op.B[1:] - op.B[:-1]).tocsr()                                   # (F−1, F)
        plane = sp.csr_matrix((np.ones(2), (along, along)), shape=(3, 3))      # keep the ground axes
        A = sp.kron(step, sp.kron(eye_s, plane), format="csr")                  # 3 rows per (t, i)
        moved = (x0[1:] - x0[:-1]) - (travel_change[1:] - travel_change[:-1])[:, None, :]
        centre = moved - slide
        centre[:, :, up] = 0.0
        before = np.linalg.norm(slide[:, :, along], axis=-1)
        bound = np.where(count > 0, np.maximum(skate_tolerance, before), np.inf)
        grid = np.full((f, s), np.inf)
        grid[:-1] = bound
        rows = np.zeros((f, s, 3))
        rows[:-1] = centre
        A_full = sp.vstack([A, sp.csr_matrix((3 * s, n))], format="csr")        # no step after the last frame
        out.append(NormAtMost("skate", "--skate-tolerance", names, (f, s), A_full, grid.ravel(),
                              np.full(f * s, skate_tolerance), centre=rows.reshape(-1, 3)))
    low = segment_lowest(p, vertex_labels, s, up)                              # (F, S) metres
    start_up = start_heights(problem, path_before, path_after, up)              # x_i,up at δ = 0
    if field is None:
        lift = sp.kron(op.B, sp.kron(eye_s, pick([up])), format="csr")         # x_i,up(t)
        low_start = start_up
    else:                                   # each segment's lowest vertex, as the carried mesh moves it
        lowest = lowest_vertices(p, vertex_labels, s, up).ravel()
        grid_t = np.repeat(np.arange(f), s)
        lift = field_rows(op, field, grid_t, lowest, up)
        low_start = _field_start(field, grid_t, lowest, start_up).reshape(f, s)
        h = up_coordinates(p, up) if heights is None else heights
        out.extend(body_rows(op, field, h, ground, start_up, unit, penetration=penetration, stance=skate))
    if skate:
        # a segment in contact stays down: its lowest point rises by at most the tolerance
        # (more only to come out of the ground)
        stance = ground.contact & np.isfinite(low)
        bound = np.where(stance, -(low_start + skate_tolerance + np.maximum(height - low, 0.0)), -np.inf)
        out.append(AtLeast("stance_height", "--skate-tolerance", names, (f, s), -lift, bound.ravel(),
                           np.full(f * s, skate_tolerance)))
    if penetration and field is None:       # with the field, "floor" holds every vertex (body_rows)
        near = low <= height + 2.0 * ground.tolerances["height"] * unit
        # above the ground: stay above it; under it already (the transfer's): go no deeper
        bound = np.where(near, np.minimum(height, low) - low + start_up, -np.inf)
        out.append(AtLeast("penetration", "--no-penetration", names, (f, s), lift, bound.ravel(),
                           np.full(f * s, ground.tolerances["height"] * unit)))
    if balance:
        corners = max((len(c) for c in ground.support), default=0)
        if corners >= 3:
            from ..ground.analysis import support_half_planes

            share = sp.csr_matrix(problem.masses[None, :] / problem.masses.sum())
            normals, offsets = support_half_planes(ground, unit)
            # n · (Σ w_i x_i(t) + path_after(t)) ≥ n · corner
            bound = np.where(np.isfinite(offsets), offsets - np.einsum("fki,fi->fk", normals, path_after), -np.inf)
            rows = [sp.csr_matrix(normals[t]) for t in range(f)]
            # per corner k: Σ_i w_i n_k · x_i(t), i.e. kron(w, n_k) on the segment-major (i, axis) layout
            A = sp.vstack([sp.kron(op.B[t], sp.kron(share, rows[t]), format="csr") for t in range(f)],
                          format="csr")
            out.append(AtLeast("balance", "--balance", tuple(f"edge {k}" for k in range(corners)), (f, corners),
                               A, bound.ravel(), np.full(f * corners, 0.01 * ground.body_height * unit)))
    return out


def ballistic_term(problem, ground: Ground, *, weight: float = BALLISTIC_WEIGHT, gravity: float = GRAVITY):
    """Free fall in flight as a least-squares term (convex.LeastSquares "ballistic"):
    weight · Σ_flight |M (a_body(t) − g) Δt|², with a_body(t) = (V(t⁺) − V(t⁻)) / (t⁺ − t⁻) the
    change of the body COM velocity V = Σ m_i v_i / M (v = B1 c, the velocities the momentum terms
    match) from the frame before to the frame after (one-sided at the ends of a clip that does not
    loop), and Δt the frame step. The residual is the momentum a flight frame gains from forces
    other than gravity, so it is in the momentum terms' units (kg·m/s): weight 1 trades one against
    the other evenly.

    The frames' velocities, not the spline's second derivative at the frames (B2, until session 12):
    B2 amplifies an alternation from frame to frame (its symbol is −12/h² at the Nyquist frequency)
    that the frames' velocities do not see, and the optimiser used it to fake free fall at no
    momentum cost (the between term of models.momentum.MomentumProblem now charges such motion too).
    None without flight frames."""
    from ..solvers.convex import LeastSquares

    flight = np.flatnonzero(ground.flight)
    op = problem.operator
    if not flight.size or weight <= 0 or problem.frames < 2:
        return None
    f = problem.frames
    step = op.step_seconds()
    nxt = op.next_frames()
    prv = np.arange(f) - 1
    if op.periodic:
        prv %= f
    else:
        prv = np.maximum(prv, 0)
    span = step + np.where(prv == np.arange(f), 0.0, step[prv])            # t⁺ − t⁻ (> 0 for F ≥ 2)
    total = float(problem.masses.sum())
    dt = float(np.median(step[step > 0]))
    scale = np.sqrt(weight) * total * dt
    share = sp.csr_matrix(problem.masses[None, :] / total)
    T = (sp.diags(scale / span[flight]) @ (op.B1[nxt[flight]] - op.B1[prv[flight]])).tocsr()
    A = sp.kron(T, sp.kron(share, sp.identity(3)), format="csr")
    g = np.zeros((flight.size, 3))
    g[:, ground.up] = -gravity
    return LeastSquares("ballistic", A.tocsr(), (g * scale).ravel(), kron=(T, problem.masses / total))


def flight_rows(problem, ground: Ground) -> list:
    """"flight" (NormAtMost, --no-ballistic): in every flight frame the body COM's acceleration
    is no farther from free fall than at the start, |a_body(t) − g| ≤ its start value, with
    a_body the spline's second derivative at the frame (B2): the measure the report's
    ballistic_residual and the outside figures take. A bound, not a term: a term on B2 rewarded
    a frame-to-frame alternation (ballistic_term), a bound that only holds the start's value
    does not. None without flight frames."""
    from ..solvers.convex import NormAtMost

    flight = np.asarray(ground.flight, bool)
    if not flight.any():
        return []
    op = problem.operator
    f = problem.frames
    share = sp.csr_matrix(problem.masses[None, :] / problem.masses.sum())
    keep = sp.diags(flight.astype(np.float64))
    A = sp.kron(keep @ op.B2, sp.kron(share, sp.identity(3)), format="csr")          # (3F, F·S·3)
    g = np.zeros((f, 3))
    g[flight, ground.up] = -GRAVITY
    z0 = op.coefficients(problem.x0).ravel()
    before = np.linalg.norm((A @ z0).reshape(f, 3) - g, axis=1)
    bound = np.where(flight, before, np.inf)
    return [NormAtMost("flight", "--no-ballistic", ("body",), (f, 1), A, bound, np.full(f, 0.1 * GRAVITY),
                       centre=g)]


def momentum_rows(problem) -> list:
    """"momentum" (NormAtMost, --no-ground): in every frame the total momentum error
    |P_goal(t) − Σ_i m_i v_i(t)| is no larger than at the start. The ground's terms (sink,
    ballistic) then trade only momentum the optimum has to spare: on a target that already
    matches the goal (the Froude-scaled source itself) they cannot make it worse. Only for a run
    that keeps the target's travel (models.com_model.with_ground_terms): with a changed travel the
    start's feet slide with the change, and planting them (skate) may take momentum."""
    from ..solvers.convex import NormAtMost

    op = problem.operator
    f = problem.frames
    A = sp.kron(op.B1, sp.kron(sp.csr_matrix(problem.masses[None, :]), sp.identity(3)), format="csr")
    z0 = op.coefficients(problem.x0).ravel()
    before = np.linalg.norm((A @ z0).reshape(f, 3) - problem.P_goal, axis=1)
    scale = np.full(f, max(float(np.sqrt((problem.P_goal ** 2).sum(axis=1).mean())), 1e-9) * 1e-2)
    return [NormAtMost("momentum", "--no-ground", ("body",), (f, 1), A, before, scale, centre=problem.P_goal)]

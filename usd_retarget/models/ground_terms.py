"""The COM model's ground terms: stance contacts held still (skate) and on the ground (stance
height), no penetration, balance over the support polygon, and free fall in flight, as
constraints and a least-squares term of its program (solvers.convex items of "general" form)."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from ..ground.analysis import Ground, contact_pairs

SKATE_TOLERANCE = 0.005       # m per frame a stance contact may slide


BALLISTIC_WEIGHT = 0.01       # of the free-fall term against the momentum terms (docs/method.md: the trade-off)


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


def constraints(problem, ground: Ground, points_m: np.ndarray, vertex_labels: np.ndarray, *,
                path_before: np.ndarray, path_after: np.ndarray, skate: bool = True, penetration: bool = True,
                balance: bool = False, skate_tolerance: float = SKATE_TOLERANCE,
                meters_per_unit: float = 1.0) -> list:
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
    lift = sp.kron(op.B, sp.kron(eye_s, pick([up])), format="csr")             # x_i,up(t)
    start_up = x0[:, :, up] - travel_change[:, None, up]                        # x_i,up at δ = 0
    if skate:
        # a segment in contact stays down: its lowest point rises by at most the tolerance
        # (more only to come out of the ground)
        stance = ground.contact & np.isfinite(low)
        bound = np.where(stance, -(start_up + skate_tolerance + np.maximum(height - low, 0.0)), -np.inf)
        out.append(AtLeast("stance_height", "--skate-tolerance", names, (f, s), -lift, bound.ravel(),
                           np.full(f * s, skate_tolerance)))
    if penetration:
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


def ballistic_term(problem, ground: Ground, *, weight: float = BALLISTIC_WEIGHT, gravity: float = 9.80665):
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

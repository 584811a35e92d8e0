"""The ground: contacts, flight, support area, and planting an in-place clip on its feet.

Everything here works on world-space points (frames, V, 3) in stage units, with the stage's up
axis; the ground is a plane whose normal is that axis. The rules, in order:

1. **Body height** H: the mean over frames of the extent along the up axis.
2. **Ground height:** the median of the per-frame lowest point over the lower half of the frames
   (its 25th percentile). Those frames are stance frames whenever fewer than half of the
   frames are in flight. Keyframed stance soles both float and sink: the shared gallop's go from
   −2.0 to +1.1 cm. So the plane is a robust statistic of the lowest points, not a fit to the
   deepest ones. A fit to the soles that do not slide was tried first; on the gallop it
   followed the sinking mid-stance frames down to −1.6 cm.
3. **Near the ground:** a point whose height is at most ``height_tolerance`` · H above the ground.
4. **Belt velocity** b: the component-wise median of the ground-plane velocities of the points
   near the ground. Stance feet outnumber swinging ones near the ground, so b is the speed of a
   treadmill's belt for an in-place clip. It is about zero for a clip that travels on planted feet.
5. **Segment contact:** a segment is in contact in a frame when at least
   ``MIN_CONTACT_POINTS`` of its points are near the ground, sliding or not: a sliding hoof
   still pushes on the ground. **Flight** frames are those in which no segment is in contact.
6. **Contact point:** a point near the ground, in a segment in contact, whose ground-plane
   velocity differs from b by at most ``speed_tolerance`` · H per second over both the step
   before and the step after the frame: it stands still on the ground (or on the belt). The
   steps wrap around for a looping clip (after removing its drift, for a travelling loop).
7. **Support area:** per frame, the convex hull of the contact points projected on the ground
   (scipy.spatial.ConvexHull). With fewer than three points not on a line, it is those points.

:func:`plant` turns an in-place clip into a travelling one on planted feet. It adds one
translation per frame along the ground: the least-squares one that holds every contact point,
which is in contact in two consecutive frames, still between them. A small penalty on changes
of the step keeps it smooth between stances, and in flight the step is interpolated. The height
is then corrected per frame. In a stance frame, the lowest point is put on the ground (nothing
under it, and no contact floats above the band). In flight, the correction is interpolated
between the stances around it, and raised where needed so that nothing goes under the ground.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ..geometry.mesh import highest, lowest

HEIGHT_TOLERANCE = 0.03     # of the body height: how close to the ground a contact is
SPEED_TOLERANCE = 0.5       # body heights per second: how fast a contact may slide against the ground
MIN_CONTACT_POINTS = 3      # contact points a segment needs to be in contact
SMOOTHNESS = 1e-3           # weight of step changes in plant(), relative to one contact pair


@dataclass(frozen=True)
class Ground:
    """Contacts of one animation with the ground.

    up: index of the up axis; along: the two ground-plane axes; height: ground height (stage
    units along up); belt: (3,) belt velocity in stage units per second (0 along up)
    contact: (F, S) bool, segment in contact; points: (F, V) sparse bool, the contact points
    flight: (F,) bool; support: per frame, a (k, 3) array, the support polygon's corners in
    order on the ground plane (k < 3: the contact points themselves, k = 0 in flight)
    body_height: H in stage units; tolerances: {"height": stage units, "speed": units/s}
    """

    up: int
    along: tuple
    height: float
    belt: np.ndarray
    contact: np.ndarray
    points: sp.csr_matrix
    flight: np.ndarray
    support: tuple
    body_height: float
    tolerances: dict

    @property
    def frames(self) -> int:
        return int(self.contact.shape[0])

    @property
    def contact_frames(self) -> int:
        return int((~self.flight).sum())

    @property
    def flight_frames(self) -> int:
        return int(self.flight.sum())


def _along(up: int) -> tuple:
    return tuple(i for i in range(3) if i != up)


def step_velocities(points: np.ndarray, seconds: np.ndarray, loops: bool, frames: np.ndarray,
                    vertices: np.ndarray, drift=None):
    """Velocities over the step after and the step before each (frame, point) pair: two (n, 3)
    arrays in units per second, for the pairs frames (n,), vertices (n,) of points (F, V, 3)
    (float32 or float64; only those points are read). They wrap around when the clip loops
    (drift: (3,) units/s of a travelling loop, removed across the seam); at the ends of a clip that
    does not loop, the one step there serves as both."""
    p = np.asarray(points)
    t_all = np.asarray(seconds, dtype=np.float64)
    n_frames = p.shape[0]
    t = np.asarray(frames, dtype=np.int64)
    v = np.asarray(vertices, dtype=np.int64)
    if n_frames < 2:
        return np.zeros((t.size, 3)), np.zeros((t.size, 3))
    dt = np.diff(t_all)
    step = float(np.median(dt))
    shift = np.zeros(3) if drift is None else np.asarray(drift, dtype=np.float64) * step * n_frames

    def velocity(start):
        """The step from frame `start` to the next, for each pair (start (n,) in 0..F-1)."""
        last = start >= n_frames - 1
        if loops:
            nxt, cur, span = np.where(last, 0, start + 1), start, np.where(last, step, dt[np.minimum(start, n_frames - 2)])
        else:
            cur = np.minimum(start, n_frames - 2)
            nxt, span = cur + 1, dt[cur]
        ahead = np.asarray(p[nxt, v], dtype=np.float64) + np.where(last & loops, 1.0, 0.0)[:, None] * shift
        return (ahead - p[cur, v]) / span[:, None]

    return velocity(t), velocity(np.where(t > 0, t - 1, n_frames - 1 if loops else 0))


def analyse_ground(points: np.ndarray, seconds: np.ndarray, up: int, vertex_labels: np.ndarray,
                   segments: int, *, loops: bool = False, drift=None, height=None,
                   height_tolerance: float = HEIGHT_TOLERANCE, speed_tolerance: float = SPEED_TOLERANCE,
                   min_points: int = MIN_CONTACT_POINTS) -> Ground:
    """Ground height, belt velocity, contacts, flight frames and support polygons (module rules).

    points: (F, V, 3) world, stage units; vertex_labels: (V,) segment of each vertex;
    height: a known ground height (skips the fit).
    """
    p = np.asarray(points)
    n_frames = p.shape[0]
    along = _along(up)
    y = p[:, :, up]
    low = lowest(p, up)
    body_height = float(np.mean(highest(p, up) - low))
    tol_h = height_tolerance * body_height
    tol_v = speed_tolerance * body_height
    h = float(np.percentile(low, 25)) if height is None else float(height)   # rule 2
    # only points that come near the ground at all can be contacts: work on those
    reach = 4.0 * tol_h + (float(np.ptp(low)) if height is None else 0.0)
    cand = np.flatnonzero(y.min(axis=0) <= h + reach)
    yc = np.asarray(y[:, cand], dtype=np.float64)                             # (F, n) heights only
    labels = np.asarray(vertex_labels, dtype=np.int64)[cand]
    near = yc <= h + tol_h
    t_near, c_near = np.nonzero(near)                                          # velocities of near points only
    after, before = step_velocities(p, seconds, loops, t_near, cand[c_near], drift)
    after, before = after[:, list(along)], before[:, list(along)]

    def sliding(b):      # how fast a point slides against a belt b: the worse of its two steps
        return np.maximum(np.linalg.norm(after - b, axis=-1), np.linalg.norm(before - b, axis=-1))

    belt2 = np.median(0.5 * (after + before), axis=0) if t_near.size else np.zeros(2)
    contact = _per_segment(t_near, labels[c_near], n_frames, segments) >= min_points   # the segment touches
    # contact points: near, not sliding, and in a segment that touches
    keep = (sliding(belt2) <= tol_v) & contact[t_near, labels[c_near]]
    rows, cols = t_near[keep], cand[c_near[keep]]
    points_mask = sp.csr_matrix((np.ones(rows.size, dtype=bool), (rows, cols)), shape=(n_frames, p.shape[1]))
    belt = np.zeros(3)
    belt[list(along)] = belt2
    support = tuple(support_polygon(np.asarray(p[t, points_mask.indices[points_mask.indptr[t]:points_mask.indptr[t + 1]]],
                                               dtype=np.float64), up, h) for t in range(n_frames))
    return Ground(up, along, h, belt, contact, points_mask, ~contact.any(axis=1), support, body_height,
                  {"height": tol_h, "speed": tol_v, "min_points": int(min_points)})


def _per_segment(frames: np.ndarray, labels: np.ndarray, n_frames: int, segments: int) -> np.ndarray:
    """(F, S) count per frame and segment of the points at (frames (n,), labels (n,))."""
    key = np.asarray(frames, dtype=np.int64) * segments + np.asarray(labels, dtype=np.int64)
    return np.bincount(key, minlength=n_frames * segments).reshape(n_frames, segments)


def support_polygon(contact_points: np.ndarray, up: int, height: float) -> np.ndarray:
    """The convex hull of points projected on the ground, as (k, 3) corners in order."""
    from scipy.spatial import ConvexHull, QhullError

    q = np.asarray(contact_points, dtype=np.float64).reshape(-1, 3).copy()
    if q.shape[0] == 0:
        return np.zeros((0, 3))
    q[:, up] = height
    along = list(_along(up))
    flat = q[:, along]
    if q.shape[0] >= 3:
        try:
            hull = ConvexHull(flat)
            return q[hull.vertices]
        except QhullError:               # all on a line: its two ends
            pass
    direction = flat - flat.mean(axis=0)
    if not np.any(direction):
        return q[:1]
    axis = np.linalg.svd(direction, full_matrices=False)[2][0]
    s = direction @ axis
    return q[[int(s.argmin()), int(s.argmax())]]


def support_half_planes(ground: Ground, meters_per_unit: float = 1.0):
    """The support polygons as half-planes: inward unit normals (F, K, 3) (0 along up) and offsets
    (F, K) m, n · corner, so that a point x is over the polygon when n · x ≥ offset for every edge;
    K is the most corners of any frame, and frames with fewer than three corners (or padding
    edges) have normal 0 and offset −inf (always met)."""
    along = list(ground.along)
    corners = max((len(c) for c in ground.support), default=0)
    normals = np.zeros((ground.frames, corners, 3))
    offsets = np.full((ground.frames, corners), -np.inf)
    for t in range(ground.frames):                        # a loop over frames, a few corners each
        poly = ground.support[t][:, along] * float(meters_per_unit)
        if len(poly) < 3:
            continue
        edge = np.roll(poly, -1, axis=0) - poly
        inward = np.stack([-edge[:, 1], edge[:, 0]], axis=1)
        turn = poly[2] - poly[0]
        if edge[0, 0] * turn[1] - edge[0, 1] * turn[0] < 0:                   # clockwise corners (2-D cross)
            inward = -inward
        inward /= np.maximum(np.linalg.norm(inward, axis=1, keepdims=True), 1e-300)
        normals[t, :len(poly)][:, along] = inward
        offsets[t, :len(poly)] = (inward * poly).sum(axis=1)
    return normals, offsets


# ---------------------------------------------------------------- figures

def contact_pairs(ground: Ground) -> tuple[np.ndarray, np.ndarray]:
    """(frame t, vertex v) of every point in contact at both t and t + 1."""
    both = ground.points[:-1].multiply(ground.points[1:]).tocoo()
    return both.row.astype(np.int64), both.col.astype(np.int64)


def skate(points: np.ndarray, ground: Ground, frames=None) -> np.ndarray:
    """Per contact pair, the ground-plane distance the point slides from t to t + 1 (stage units).

    frames: (t, v) pairs to measure (default: contact_pairs(ground)). The motion is measured in
    the world, so an in-place clip's stance feet slide at the belt speed."""
    t, v = contact_pairs(ground) if frames is None else frames
    if t.size == 0:
        return np.zeros(0)
    p = np.asarray(points)
    step = (np.asarray(p[t + 1, v][:, list(ground.along)], dtype=np.float64)
            - p[t, v][:, list(ground.along)])
    return np.linalg.norm(step, axis=1)


def penetration(points: np.ndarray, ground: Ground) -> float:
    """The deepest any point goes below the ground, in stage units (0 when nothing does)."""
    return float(max(0.0, ground.height - lowest(points, ground.up).min()))


def stance_float(points: np.ndarray, ground: Ground) -> float:
    """The highest the lowest point floats above the ground in a stance frame (stage units)."""
    low = lowest(points, ground.up)
    stance = ~ground.flight
    return float(max(0.0, (low[stance] - ground.height).max())) if stance.any() else 0.0


def ballistic_residual(body_com: np.ndarray, seconds: np.ndarray, ground: Ground, *, periodic: bool,
                       meters_per_unit: float, gravity: float = 9.80665, drifting: bool = False) -> dict:
    """How far the body COM is from free fall in flight frames, in units of g.

    The acceleration is the cubic B-spline's (kinematics.derivatives) in m/s²; free fall is
    −g along up and nothing along the ground. periodic and drifting: a loop that closes only in
    its co-moving frame (motion.loops.co_moving_loop: a travelling cycle), measured there, as
    its velocities and the COM model's flight bound are: its first and last frames are then
    neighbours, not the ends of a clip. Returns {"max", "mean", "frames", "per_frame"} (None
    without flight frames; per_frame in the order of the flight frames)."""
    from ..motion.curves import derivatives
    from ..motion.loops import travel_of

    if not ground.flight.any():
        return {"max": None, "mean": None, "frames": 0, "per_frame": []}
    x = np.asarray(body_com, dtype=np.float64) * meters_per_unit
    travel = travel_of(x, seconds, True, True) if periodic and drifting else None
    _, acc = derivatives(x[:, None, :], seconds, periodic, travel)
    acc = acc[:, 0]
    g = np.zeros(3)
    g[ground.up] = -gravity
    r = np.linalg.norm(acc[ground.flight] - g, axis=1) / gravity
    return {"max": float(r.max()), "mean": float(r.mean()), "frames": int(ground.flight.sum()),
            "per_frame": r.tolist()}


def support_inside(body_com: np.ndarray, ground: Ground, frames=None) -> float | None:
    """The share of frames (default: those with three or more contact corners) in which the body
    COM's ground projection lies inside the support polygon; None when there are none."""
    along = list(ground.along)
    use = [t for t in range(ground.frames) if len(ground.support[t]) >= 3] if frames is None else list(frames)
    if not use:
        return None
    inside = [point_in_polygon(np.asarray(body_com)[t, along], ground.support[t][:, along]) for t in use]
    return float(np.mean(inside))


def point_in_polygon(point: np.ndarray, corners: np.ndarray) -> bool:
    """Whether a 2D point is inside (or on) a convex polygon given by its corners in order."""
    c = np.asarray(corners, dtype=np.float64)
    edges = np.roll(c, -1, axis=0) - c
    rel = np.asarray(point, dtype=np.float64)[None, :] - c
    cross = edges[:, 0] * rel[:, 1] - edges[:, 1] * rel[:, 0]
    return bool((cross >= -1e-12).all() or (cross <= 1e-12).all())


def figures(points: np.ndarray, ground: Ground, meters_per_unit: float, pairs=None) -> dict:
    """Skate (m per frame: p95, max, over skate_pairs contact pairs; None without any), penetration
    (m) and stance float (m) of points against ground."""
    s = skate(points, ground, pairs) * meters_per_unit
    return {
        "skate_p95": float(np.percentile(s, 95)) if s.size else None,     # None: no contact pairs
        "skate_max": float(s.max()) if s.size else None,
        "skate_pairs": int(s.size),
        "penetration": penetration(points, ground) * meters_per_unit,
        "stance_float": stance_float(points, ground) * meters_per_unit,
    }


# ---------------------------------------------------------------- planting

@dataclass(frozen=True)
class Planting:
    """What plant() added: offsets (F, 3) stage units, and the travel velocity (3,) units/s."""

    offsets: np.ndarray
    velocity: np.ndarray


def plant(points: np.ndarray, seconds: np.ndarray, ground: Ground, *, belt=None, steps=None,
          smoothness: float = SMOOTHNESS) -> Planting:
    """The per-frame translation that keeps stance contacts still on the ground (module rules).

    belt: the ground-plane velocity (3,) the contact points should keep (default 0: planted);
    steps: (F−1, 3) the displacement wanted of the contact points over each step instead (NaN
    rows: belt · dt).
    """
    p = np.asarray(points)
    n = p.shape[0]
    along = list(ground.along)
    t_sec = np.asarray(seconds, dtype=np.float64)
    dt = np.diff(t_sec)
    offsets = np.zeros((n, 3))
    if n >= 2:
        t, v = contact_pairs(ground)
        want = np.zeros(3) if belt is None else np.asarray(belt, dtype=np.float64)
        goal = want[None, :] * dt[:, None]                                   # (F−1, 3) per step
        if steps is not None:
            given = np.asarray(steps, dtype=np.float64)
            goal = np.where(np.isnan(given), goal, given)
        # each pair asks the step s(t) = d(t+1) − d(t) to turn its slide into the goal: s(t) = −Δx + goal(t)
        slide = np.asarray(p[t + 1, v][:, along], dtype=np.float64) - p[t, v][:, along]
        target = -slide + goal[t][:, along]
        count = np.bincount(t, minlength=n - 1).astype(np.float64)
        sums = np.stack([np.bincount(t, weights=target[:, k], minlength=n - 1) for k in range(2)], axis=1)
        steps = _smooth_steps(count, sums, smoothness * max(float(count.max(initial=0.0)), 1.0))
        offsets[1:, along] = np.cumsum(steps, axis=0)
    # height: the lowest point on the ground in stance, interpolated in flight, never under it
    need = ground.height - lowest(p, ground.up)
    stance = ~ground.flight
    if stance.any():
        lift = np.interp(np.arange(n), np.flatnonzero(stance), need[stance])
        offsets[:, ground.up] = np.maximum(lift, need)
    span = t_sec[-1] - t_sec[0] if n >= 2 else 0.0
    velocity = (offsets[-1] - offsets[0]) / span if span > 0 else np.zeros(3)
    velocity[ground.up] = 0.0
    return Planting(offsets, velocity)


def _smooth_steps(count: np.ndarray, sums: np.ndarray, lam: float) -> np.ndarray:
    """Steps s (F−1, 2) minimising Σ_pairs |s_t − target|² + lam Σ |s_{t+1} − s_t|², i.e.
    (diag(count) + lam DᵀD) s = sums with D the first difference (tridiagonal, sparse)."""
    m = count.size
    if m == 1:
        return sums / max(count[0], 1.0)
    D = sp.diags([-np.ones(m - 1), np.ones(m - 1)], [0, 1], shape=(m - 1, m))
    A = (sp.diags(count) + lam * (D.T @ D)).tocsc()
    if not count.any():
        return np.zeros((m, 2))
    return np.column_stack([spla.spsolve(A, sums[:, k]) for k in range(2)])


# ---------------------------------------------------------------- grounded transfer


def grounded_offset(source_points: np.ndarray, source_ground: Ground, target_points: np.ndarray,
                    scale: float) -> np.ndarray:
    """One constant translation (3,) for the whole clip that puts a transferred target on the
    source's ground: it never moves the body per frame (that would give it a motion, and a
    momentum, the source does not have; contacts are the model's job).

    Up only: in the frames where the source touches the ground (not in flight), the target's
    lowest point keeps, on median, the source's clearance above the ground (signed) times `scale`
    (the placement's size ratio). Along the ground nothing: the transfer's own travel is the
    source's, scaled, so a treadmill gives a treadmill and a travelling source a target
    travelling at the scaled speed. A mesh transferred onto itself stays as it is."""
    src = np.asarray(source_points)
    up, h = source_ground.up, source_ground.height
    stance = ~np.asarray(source_ground.flight, dtype=bool)
    if not stance.any():
        stance = np.ones_like(stance)
    clearance = lowest(src, up)[stance] - h
    offset = np.zeros(3)
    offset[up] = h + scale * float(np.median(clearance)) - float(np.median(lowest(target_points, up)[stance]))
    return offset


# ---------------------------------------------------------------- the ground in the optimisation

"""The articulated model's ground (--contacts): stance feet that do not lift and no penetration,
as inequality rows of its program (solvers.nonlinear Inequality), and stance slides against the
belt as a term, met through the joint rotations and the root together.

Contact points are mesh vertices, chosen from the target itself: per segment that is ever in
contact (ground.Ground.contact), the vertices that come within two height bands of the ground in
some frame, at most CONTACTS_PER_SEGMENT of them spread over the segment's sole (farthest-point
sampling in the first frame). Each is carried exactly as the written mesh carries it
(articulated.skin): with blend weights w_b over its segments b (at most four),
x(q) = Σ_b w_b (R_b(q) y_b + t_b(q)) with y_b = R_b(q₀)ᵀ (x_mesh − t_b(q₀)) its coordinates in
segment b's frame in the initial motion, which bend with the mesh (y_b changes over the clip).
A slide is measured as the outside figures measure it, from a frame to the next:
x(t + 1) − x(t) − b Δt along the ground, so its rows depend on q(t) and q(t + 1) (the problem's
third input, articulated.ArticulatedProblem._matrices). The spline's derivative at the frames
was tried first: on the gallop's hooves it differs from the frame-to-frame step by up to
75 mm per frame, so it held a slide the mesh does not have.

A point is in stance in a frame where its segment stands (the source's stances carried, or the
target's own contacts: source_stances) and it is within one height band of the ground. The rows:

- "skate" (--contacts stance), a ResidualTerm: over a step whose two frames are both in stance,
  the point's slide against the belt along the ground beyond SKATE_TOLERANCE, times its segment's
  mass per contact point over Δt (a momentum). The belt b is the target's (ground.Ground.belt)
  about its own travel, so a changed --travel keeps its meaning: the feet move with the ground,
  wherever the body goes. Per-point hard bounds on the slide were tried first and cost momentum
  (docs/method.md).
- "stance_height" (--contacts stance), g ≤ 0: in stance, the point's height above the ground is
  at most max(one band, its height before) plus the clip's lift (below): a stance foot stays down.
- "penetration" (--contacts penetration or stance), g ≤ 0: in every frame the point is at or
  above the ground, or no deeper than it was.
- "lowest" (--contacts penetration or stance), g ≤ 0: in every frame, that frame's lowest vertex
  of the whole mesh (chosen at the start, carried as the contact points are) is at or above the
  ground. The outside penetration figure is that vertex, which is rarely a contact point: with
  the point rows alone the written mesh still went 3.7 mm deep (p95, horse -> camel). The lift:
  the initial motion's deepest lowest vertex below the ground, max(0, −min_t h_t). Lifting the
  whole body by it is a constant offset, which costs no momentum; articulated.build lifts the
  start by it, so this row holds from the first iteration. Without the stance rows' allowance
  the lift came per frame, through momentum (P 0.96 against 0.35, horse -> camel), and left to
  the solve it still came partly so (a grounded non-cyclic clip: P 0.54 against 0.33).
- "float" (--contacts stance with --float-weight w > 0), a ResidualTerm: in a frame not in
  flight, the "lowest" vertex's height above the ground, times √w M/Δt (the body's momentum
  were it to drop that height in a frame): stance feet on the ground, not floating. Lowering a
  foot frame by frame moves the body COM, and on horse -> camel the joint bounds hold the legs
  back too (docs/method.md), so it is bought in momentum: off by default.

The other inequalities are never asked to be worse than the initial target.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ..geometry.deformation import top_weights
from .ground_terms import SKATE_TOLERANCE          # m per frame: the skate term's dead zone, the COM model's

__all__ = ["CONTACTS_PER_SEGMENT", "HELD_TOLERANCE", "Contacts", "select_contacts", "source_stances", "bind", "rows", "positions",
           "lowest_positions",
           "KINDS", "MODES"]

CONTACTS_PER_SEGMENT = 16     # contact points per segment in contact, at most
HELD_TOLERANCE = 1e-3         # m (m per frame for skate): how far past its bound a row may end, held
MAX_BLEND = 4                 # segments a contact point's blend weights keep
KINDS = ("skate", "stance_height", "penetration", "lowest", "float")
#: --contacts: the rows each mode keeps
MODES = ("none", "penetration", "stance")
SKATE_WEIGHT = 1.0            # of the skate term against the momentum terms


@dataclass(frozen=True)
class Contacts:
    """Contact points of an articulated problem (module docstring), about the travel path.

    vertices (K,) mesh indices; segments, weights (K, B) blend segments and weights; local
    (F, K, B, 3) m: coordinates in each blend segment's initial frame; stance (F, K) bool; sliding
    (F, K) bool: in stance in a frame and its next (the skate term); floor (F,) m: the ground's
    height in the problem's frame after the change (the ground minus the new travel path's height);
    up, along: axes; belt (3,) m/s about the travel; dt s; tolerance m per frame (the skate term's
    dead zone); band m; kinds: the rows kept (KINDS order); skate_scale (K,) kg/s: each point's
    skate weight; lift_bound, depth_bound (F, K) m: the inequalities' bounds from the start (bind).
    low: (segments (F, B), weights (F, B), local (F, B, 3)) each frame's lowest
    vertex (the "lowest" row's) carried as the points are; lift m: the clip's lift (bind);
    float_scale kg/s: √w M/Δt of the "float" term; standing (F,) bool: the frames not in flight."""

    vertices: np.ndarray
    segments: np.ndarray
    weights: np.ndarray
    local: np.ndarray
    stance: np.ndarray
    sliding: np.ndarray
    floor: np.ndarray
    up: int
    along: tuple
    belt: np.ndarray
    dt: float
    tolerance: float
    band: float
    kinds: tuple
    skate_scale: np.ndarray | None = None
    lift_bound: np.ndarray | None = None
    depth_bound: np.ndarray | None = None
    low: tuple | None = None
    lift: float = 0.0
    float_scale: float = 0.0
    standing: np.ndarray | None = None

    @property
    def count(self) -> int:
        return int(self.vertices.size)

    @functools.cached_property
    def folded(self) -> tuple:
        """(used (u,) the segments the points blend, folded (F, K, 3u), reach (K, u)): each point's
        blend folded per used segment, folded[t, k, 3a:3a+3] = Σ_b [segments[k, b] = used[a]]
        weights[k, b] local[t, k, b] and reach[k, a] the same sum of weights, so that a point is
        Σ_a R_a folded_a + reach_a t_a: one batched product (positions), no gather of 3 × 3s."""
        used, slot = np.unique(self.segments, return_inverse=True)
        slot = slot.reshape(self.segments.shape)
        f, k, b = self.local.shape[:3]
        folded = np.zeros((f, k, used.size, 3))
        reach = np.zeros((k, used.size))
        points = np.arange(k)
        for j in range(b):                                   # the blend slots (at most four)
            np.add.at(folded, (slice(None), points, slot[:, j]), self.weights[None, :, j, None] * self.local[:, :, j])
            np.add.at(reach, (points, slot[:, j]), self.weights[:, j])
        return used, folded.reshape(f, k, -1), reach

    def _widths(self) -> list:
        return [2 * self.count if kind == "skate" else 1 if kind in ("lowest", "float") else self.count for kind in self.kinds]

    @property
    def row_count(self) -> int:
        return int(sum(self._widths()))

    def items(self, first_row: int, weight: float) -> tuple:
        """(terms, inequalities) of the program for these rows, from row `first_row` of each frame:
        skate and float ResidualTerms, the others Inequality blocks (first penalty `weight`)."""
        from ..solvers.nonlinear import Inequality, ResidualTerm

        terms, inequalities = [], []
        start = first_row
        for kind, width in zip(self.kinds, self._widths()):
            if kind in ("skate", "float"):
                terms.append(ResidualTerm(kind, start, start + width))
            else:
                inequalities.append(Inequality(kind, "--contacts", start, start + width, HELD_TOLERANCE, weight))
            start += width
        return tuple(terms), tuple(inequalities)


def source_stances(source_ground, source_labels: np.ndarray, source_segments: int, target_to_source: np.ndarray,
                   own: np.ndarray, min_points: int = 3) -> np.ndarray:
    """Stance frames (F, S_target) carried from the source: a source segment stands in a frame when
    at least `min_points` of its vertices are contact points there (near the ground and still
    against the belt: ground.analyse_ground's rule 6, its documented tolerances); each target
    segment takes its partner's (target_to_source), or its own contacts (`own` (F, S_target))
    where it has none."""
    pts = source_ground.points.tocoo()
    lab = np.asarray(source_labels, dtype=np.int64)[pts.col]
    count = np.zeros((source_ground.frames, source_segments), dtype=np.int64)
    np.add.at(count, (pts.row, lab), 1)
    standing = count >= min_points
    t2s = np.asarray(target_to_source, dtype=np.int64)
    out = np.asarray(own, dtype=bool).copy()
    has = t2s >= 0
    out[:, has] = standing[:, t2s[has]]
    return out


def _farthest(points: np.ndarray, k: int) -> np.ndarray:
    """Indices of at most k of points (n, 3) spread by farthest-point sampling from the lowest-index
    point (a loop over the k picks, each vectorised)."""
    n = points.shape[0]
    if n <= k:
        return np.arange(n)
    chosen = [0]
    dist = np.linalg.norm(points - points[0], axis=1)
    for _ in range(k - 1):
        nxt = int(np.argmax(dist))
        chosen.append(nxt)
        dist = np.minimum(dist, np.linalg.norm(points - points[nxt], axis=1))
    return np.sort(np.asarray(chosen))


def _lowest_per_vertex(points: np.ndarray, up: int, block_elements: int = 1 << 22) -> np.ndarray:
    p = np.asarray(points)
    low = np.full(p.shape[1], np.inf)
    step = max(1, int(block_elements) // max(p.shape[1], 1))
    for lo in range(0, p.shape[0], step):
        low = np.minimum(low, p[lo:lo + step, :, up].min(axis=0))
    return low


def select_contacts(ground, points_m: np.ndarray, blend, before: tuple, path_before: np.ndarray,
                    path_after: np.ndarray, travel_velocity: np.ndarray, basis, *, meters_per_unit: float,
                    skate: bool = True, penetration: bool = True, skate_tolerance: float = SKATE_TOLERANCE,
                    masses=None, skate_weight: float = SKATE_WEIGHT, stance_segments: np.ndarray | None = None,
                    per_segment: int = CONTACTS_PER_SEGMENT, float_weight: float = 0.0) -> Contacts | None:
    """The target's contact points (module docstring), or None when no row is asked for or no
    segment touches the ground.

    ground: the target's ground.Ground (stage units); points_m (F, V, 3) its world points, m;
    blend (V, S) sparse skinning weights; before: (rotations (F, S, 3, 3), translations (F, S, 3))
    the initial articulated motion about path_before (F, 3) m; path_after (F, 3) m the optimised
    target's path; travel_velocity (3,) m/s of path_before; basis: the frames' spline;
    stance_segments: (F, S) bool, the frames each segment stands (source_stances: the source's,
    carried); None: the target's own contacts; float_weight: w of the "float" term (with skate;
    0: none)."""
    kinds = tuple(k for k, on in zip(KINDS, (skate, skate, penetration, penetration, skate and float_weight > 0)) if on)
    contact = np.asarray(ground.contact, dtype=bool)
    if not kinds or not contact.any():
        return None
    unit = float(meters_per_unit)
    up, along = int(ground.up), tuple(ground.along)
    floor_world = float(ground.height) * unit
    band = float(ground.tolerances["height"]) * unit
    w = sp.csr_matrix(blend)
    dominant = np.asarray(w.argmax(axis=1)).ravel()
    touching = contact.any(axis=0)
    near = _lowest_per_vertex(points_m, up) <= floor_world + 2.0 * band
    first = np.asarray(points_m[0], dtype=np.float64)
    chosen = []
    for s in np.flatnonzero(touching):                              # a loop over segments in contact
        cand = np.flatnonzero(near & (dominant == s))
        chosen.append(cand[_farthest(first[cand], per_segment)])
    vertices = np.concatenate(chosen) if chosen else np.zeros(0, np.int64)
    if not vertices.size:
        return None
    segments, weights = top_weights(w[vertices], min(MAX_BLEND, w.shape[1]))   # (K, B)
    rot0, trans0 = before
    path_before = np.asarray(path_before, np.float64)
    x = np.asarray(points_m[:, vertices], dtype=np.float64) - path_before[:, None]
    local = _initial_local(x, np.broadcast_to(segments, (x.shape[0],) + segments.shape), rot0, trans0)
    low = None
    if "lowest" in kinds or "float" in kinds:
        f = points_m.shape[0]
        lowest = _lowest_vertex(points_m, up)                           # (F,)
        low_seg, low_w = top_weights(w[lowest], min(MAX_BLEND, w.shape[1]))      # (F, B)
        x_low = np.asarray(points_m[np.arange(f), lowest], np.float64) - path_before
        low = (low_seg, low_w, _initial_local(x_low[:, None], low_seg[:, None], rot0, trans0)[:, 0])
    nxt = basis.next_frames()
    height_world = np.asarray(points_m[:, vertices, up], dtype=np.float64)
    standing = contact if stance_segments is None else np.asarray(stance_segments, dtype=bool)
    stance = standing[:, dominant[vertices]] & (height_world <= floor_world + band)
    sliding = stance & stance[nxt] & (nxt != np.arange(nxt.size))[:, None]
    path_after = np.asarray(path_after, np.float64)
    belt = np.asarray(ground.belt, np.float64) * unit - np.asarray(travel_velocity, np.float64)
    belt[up] = 0.0
    dt = float(np.median(np.diff(basis.seconds))) if basis.frames > 1 else 1.0
    owner = dominant[vertices]
    share = np.bincount(owner, minlength=w.shape[1])[owner]            # contact points of the segment
    mass = np.ones(w.shape[1]) if masses is None else np.asarray(masses, np.float64)
    scale = np.sqrt(skate_weight) * mass[owner] / (share * dt)
    return Contacts(vertices, segments, weights, local, stance, sliding, floor_world - path_after[:, up],
                    up, along, belt, dt, float(skate_tolerance), band, kinds, skate_scale=scale, low=low,
                    float_scale=float(np.sqrt(float_weight) * mass.sum() / dt),
                    standing=~np.asarray(ground.flight, dtype=bool))


def _initial_local(x: np.ndarray, segments: np.ndarray, rot0: np.ndarray, trans0: np.ndarray) -> np.ndarray:
    """Points x (F, n, 3) in each of their blend segments' initial frames: (F, n, B, 3), R0ᵀ (x − t0)
    for segments (F, n, B) under the initial transforms rot0 (F, S, 3, 3), trans0 (F, S, 3)."""
    fi = np.arange(x.shape[0])[:, None, None]
    return np.einsum("fkbji,fkbj->fkbi", rot0[fi, segments], x[:, :, None, :] - trans0[fi, segments])


def _lowest_vertex(points: np.ndarray, up: int, block_elements: int = 1 << 22) -> np.ndarray:
    """Each frame's lowest vertex (F,), in blocks of frames (points (F, V, 3) is never copied whole)."""
    p = np.asarray(points)
    step = max(1, int(block_elements) // max(p.shape[1], 1))
    return np.concatenate([p[lo:lo + step, :, up].argmin(axis=1) for lo in range(0, p.shape[0], step)])


def positions(contacts: Contacts, rot: np.ndarray, trans: np.ndarray, frames) -> np.ndarray:
    """The contact points (n, K, 3) m about the travel path under segment transforms rot
    (n, S, 3, 3), trans (n, S, 3) (articulated.motion's) at the given frame indices (n,)."""
    used, folded, reach = contacts.folded
    # one batched product over the used segments (Contacts.folded): the Jacobian's differences
    # evaluate this for every moved variable, and gathering a 3 x 3 per point and blend slot took
    # half the optimiser's time
    stacked = np.swapaxes(rot[:, used], 2, 3).reshape(rot.shape[0], -1, 3)     # rows (a, j): R_a[i, j]
    return folded[frames] @ stacked + reach[None] @ trans[:, used]


def lowest_positions(contacts: Contacts, rot: np.ndarray, trans: np.ndarray, frames) -> np.ndarray | None:
    """Each given frame's lowest vertex (n, 3) m about the travel path under segment transforms
    rot (n, S, 3, 3), trans (n, S, 3), as positions carries the points; None without "lowest"."""
    if contacts.low is None:
        return None
    seg, w, local = (a[frames] for a in contacts.low[:3])          # (n, B), (n, B), (n, B, 3)
    n = np.arange(seg.shape[0])[:, None]
    x_b = np.matmul(rot[n, seg], local[..., None])[..., 0] + trans[n, seg]
    return np.einsum("nb,nbi->ni", w, x_b)


def _steps(contacts: Contacts, here: np.ndarray, ahead: np.ndarray) -> np.ndarray:
    """Slides (n, K, 2) m per frame against the belt along the ground from each frame to its next."""
    c = contacts
    return (ahead - here)[..., list(c.along)] - c.belt[list(c.along)] * c.dt


def rows(contacts: Contacts, here: np.ndarray, ahead: np.ndarray | None, frames, low: np.ndarray | None = None) -> np.ndarray:
    """The rows (n, row_count) (module docstring) from the points at each frame (here) and at its
    next (ahead; needed for skate), and each frame's lowest vertex (low (n, 3), lowest_positions;
    needed for "lowest"): the skate term's two per point (0 out of stance), and the
    inequalities' g (−1 where a point is not in stance: never active)."""
    c = contacts
    stance = c.stance[frames]
    above = here[..., c.up] - c.floor[frames][:, None]
    out = []
    for kind in c.kinds:
        if kind == "skate":
            step = _steps(c, here, ahead)                                     # (n, K, 2)
            length = np.linalg.norm(step, axis=-1)
            with np.errstate(divide="ignore", invalid="ignore"):
                keep = np.where(length > c.tolerance, 1.0 - c.tolerance / length, 0.0)
            keep = np.where(c.sliding[frames], keep, 0.0) * c.skate_scale[None, :]
            out.append((step * keep[..., None]).reshape(step.shape[0], -1))
        elif kind == "stance_height":
            out.append(np.where(stance, above - c.lift_bound[frames], -1.0))
        elif kind == "lowest":
            out.append(-(low[:, c.up] - c.floor[frames])[:, None])
        elif kind == "float":
            height = low[:, c.up] - c.floor[frames]
            out.append(np.where(c.standing[frames], c.float_scale * np.maximum(0.0, height), 0.0)[:, None])
        else:
            out.append(-above - c.depth_bound[frames])
    return np.concatenate(out, axis=1)


def bind(contacts: Contacts, rot: np.ndarray, trans: np.ndarray) -> Contacts:
    """The contacts with each inequality's bound from the initial motion's segment transforms
    (every frame): stance heights at most max(band, before) plus the lift, depths at most
    max(0, before); the lift is the initial lowest vertex's deepest depth (module docstring)."""
    frames = np.arange(contacts.local.shape[0])
    here = positions(contacts, rot, trans, frames)
    above = here[..., contacts.up] - contacts.floor[:, None]
    low = lowest_positions(contacts, rot, trans, frames)
    lift = 0.0 if low is None else max(0.0, -float((low[:, contacts.up] - contacts.floor).min()))
    return dataclasses.replace(contacts, lift_bound=np.maximum(contacts.band, above) + lift,
                               depth_bound=np.maximum(0.0, -above), lift=lift)

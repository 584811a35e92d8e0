"""Planting by the legs: stance feet brought onto the ground by deforming the legs alone, with
the body's COM held.

The last step of `run --model articulated --contacts stance --plant CAP` (experimental; the
model's carry, models.articulated_model._articulated_mesh). In every frame each leg's lowest
vertex is to be on or above the ground, and in every stance frame (not in flight) the lowest of
the legs at most `cap` above it. The whole mesh first moves by one constant offset along up
(best_offset: the one that leaves the least to do frame by frame; a constant costs no momentum).
What is left is each leg's correction c (F, K) m (leg_corrections), carried by a vertical
displacement of the leg's vertices: c_k(t) times a ramp that is 0 where the leg meets the body
(or another leg) and 1 on its foot (its lowest FOOT_SHARE of vertices in the first frame), the
share of the shortest path from the top to the foot (_Legs.ramp). A leg's length then changes
over its whole height, where a joint bend or a strain of linear-blend skinning concentrates it,
and no edge changes by more than the correction over the leg's shortest top-to-foot path (to
first order); `budget` bounds each edge's change, frame by frame, counted from a reference mesh
(the run's input) where one is given. The planted legs would move the body's COM,
and with it its momentum, so each frame moves back by what they moved it (plant): the
optimiser's momentum is the written mesh's.

Session 22 spread the correction by a Laplacian over the legs, solved and reweighted in every
frame (docs/benchmarks.md, "Planting by the legs"): a post-pass that added +0.07 to P on horse ->
camel and took 92 s at 134 782 vertices × 32 frames; solved once for the clip it concentrated the
strain where the transfer shortens a foot's edges in other frames (8.3 % where 5 % was asked).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

__all__ = ["FOOT_SHARE", "PASSES", "TOLERANCE", "Planting", "best_offset", "leg_corrections", "plant"]

FOOT_SHARE = 0.05       # of a leg's vertices, the lowest in the first frame: its foot, moved by the whole correction
PASSES = 8              # plant: passes at most (the corrections taken again after the COM is held)
TOLERANCE = 5e-5        # m: plant stops once no pass needs a larger correction


@dataclass(frozen=True)
class Planting:
    """What plant did: offset m (the constant, along up), corrections (F, K) m per leg and frame,
    max_strain: the largest strain bound of the legs' displacement (|Δu| over each edge's length
    in that frame), frames_solved: how many frames have a correction, limited: the frames where
    the edge budget held a leg back."""

    offset: float
    corrections: np.ndarray
    max_strain: float
    frames_solved: int
    limited: tuple = ()


def best_offset(low: np.ndarray, stance: np.ndarray, cap: float) -> float:
    """The constant (m) to add to every frame's lowest height over the ground low (F,) m so that
    the largest further correction for every frame at or above the ground and every stance frame
    (stance (F,) bool) at most cap above it is least: with A the deepest depth and B the highest
    stance frame's excess over the cap, max(A − d, B + d) is least at d = (A − B) / 2; when
    A + B ≤ 0 every frame fits and d = A is the smallest offset that clears the ground."""
    low = np.asarray(low, dtype=np.float64)
    stance = np.asarray(stance, dtype=bool)
    a = -float(low.min())
    b = float(low[stance].max()) - cap if stance.any() else -np.inf
    return a if a + b <= 0 else 0.5 * (a - b)


def leg_corrections(leg_lows: np.ndarray, offset: float, stance: np.ndarray, cap: float,
                    standing: np.ndarray | None = None) -> np.ndarray:
    """Each leg's correction (F, K) m after the offset: a leg below the ground is raised onto it, and
    in a stance frame the lowest leg, if it is more than cap above the ground, is lowered to cap.
    leg_lows (F, K) m: each leg's lowest height over the ground; standing (F, K) bool: where given,
    only a leg that stands in a frame may be lowered there (the lowest of those), so that a
    swinging hoof is not brought down."""
    h = np.asarray(leg_lows, dtype=np.float64) + offset
    c = np.where(h < 0, -h, 0.0)
    f = np.arange(h.shape[0])
    able = np.ones(h.shape, dtype=bool) if standing is None else np.asarray(standing, dtype=bool)
    lowest = np.argmin(np.where(able, h, np.inf), axis=1)
    over = np.asarray(stance, dtype=bool) & able.any(axis=1) & (h[f, lowest] > cap)
    c[f[over], lowest[over]] = cap - h[f[over], lowest[over]]
    return c


@dataclass(frozen=True)
class _Legs:
    """The legs of plant: idx (n,) the legs' vertices; a, b (E,) the edges within each leg, in
    idx's numbering; foot (n,) the leg whose foot a vertex is on (−1: none);
    fixed (n,) bool: a foot vertex or one at a border with the rest of the body or with another
    leg (so that each leg moves by its own correction alone)."""

    idx: np.ndarray
    a: np.ndarray
    b: np.ndarray
    foot: np.ndarray
    fixed: np.ndarray

    @classmethod
    def of(cls, first: np.ndarray, triangles: np.ndarray, legs, up: int) -> "_Legs":
        """From the first frame (V, 3) m, the triangles and the legs' vertex sets."""
        from ..geometry.mesh import unique_edges

        v_count = first.shape[0]
        label = np.full(v_count, -1, dtype=np.int64)
        for k, leg in enumerate(legs):
            label[leg] = k
        union = label >= 0
        idx = np.flatnonzero(union)
        place = np.full(v_count, -1, dtype=np.int64)
        place[idx] = np.arange(idx.size)
        edges, _ = unique_edges(triangles)
        within = union[edges[:, 0]] & union[edges[:, 1]]
        inner = edges[within & (label[edges[:, 0]] == label[edges[:, 1]])]
        at_border = np.zeros(idx.size, dtype=bool)
        ends = edges[union[edges[:, 0]] != union[edges[:, 1]]]              # a leg's edges to the rest of the body
        at_border[place[ends[union[ends[:, 0]] == 0, 1]]] = True
        at_border[place[ends[union[ends[:, 1]] == 0, 0]]] = True
        at_border[place[edges[within & (label[edges[:, 0]] != label[edges[:, 1]])].ravel()]] = True   # and to another leg
        foot = np.full(idx.size, -1, dtype=np.int64)                       # the leg whose foot a vertex is on
        for k, leg in enumerate(legs):
            y0 = first[leg, up]
            foot[place[leg[y0 <= np.quantile(y0, FOOT_SHARE)]]] = k
        foot[at_border] = -1
        return cls(idx, place[inner[:, 0]], place[inner[:, 1]], foot, at_border | (foot >= 0))

    def lengths(self, frames: np.ndarray) -> np.ndarray:
        """Each edge's length (b, E) m in frames (b, V, 3)."""
        e = np.asarray(frames[:, self.idx[self.b]], np.float64) - np.asarray(frames[:, self.idx[self.a]], np.float64)
        return np.sqrt(np.maximum((e ** 2).sum(axis=-1), 1e-18))

    def ramp(self, length: np.ndarray) -> np.ndarray:
        """(n,) 0 at the borders, 1 on the feet: d_top / (d_top + d_foot), each the shortest path
        along the legs' edges (lengths (E,) m) to a border vertex and to a foot vertex (Dijkstra). Its
        change along an edge is at most the edge's length over d_top + d_foot (each distance changes
        by at most that length, the triangle inequality), so a correction c strains no edge by more
        than c over the shortest foot-to-border path through it."""
        from scipy.sparse.csgraph import dijkstra

        n = self.idx.size
        graph = sp.coo_matrix((np.r_[length, length], (np.r_[self.a, self.b], np.r_[self.b, self.a])),
                              shape=(n, n)).tocsr()
        border, feet = np.flatnonzero(self.fixed & (self.foot < 0)), np.flatnonzero(self.foot >= 0)
        top = dijkstra(graph, indices=border, min_only=True) if border.size else np.full(n, np.inf)
        low = dijkstra(graph, indices=feet, min_only=True) if feet.size else np.full(n, np.inf)
        with np.errstate(invalid="ignore"):
            r = np.where(np.isinf(top), 1.0, np.where(np.isinf(low), 0.0, top / (top + low)))
        return np.nan_to_num(r, nan=1.0)


def plant(points: np.ndarray, closed: np.ndarray, triangles: np.ndarray, legs, up: int, floor: float,
          stance: np.ndarray, cap: float, budget: float = np.inf, standing: np.ndarray | None = None,
          passes: int = PASSES, tolerance: float = TOLERANCE, in_place: bool = False,
          reference: np.ndarray | None = None) -> tuple[np.ndarray, Planting]:
    """The mesh with its feet planted by its legs and its COM held (module docstring), and what
    was done.

    points: (F, V, 3) m (not modified unless in_place; then float64 or float32, moved in place);
    closed: the solid's closed triangles (geometry.com.body_moments' measure of the COM);
    triangles (T, 3): the mesh's, whose edges the legs' ramps follow; legs: K vertex index arrays,
    disjoint, each one leg (its foot at its lowest); up: the up axis; floor: the ground's height m;
    stance: (F,) bool, the frames not in flight; cap m: how far above the ground a stance frame's
    lowest leg may end; budget: the largest relative change of any edge, to first order, in any
    frame (a leg is planted only that far, and the offset rises where that would leave one under
    the ground); reference: (F, V, 3) m, the mesh the budget counts from (the run's input: an edge the
    skinning already changed by x may change by budget − x more; None: the points themselves);
    standing: (F, K) bool, the frames each leg stands (leg_corrections; None: any leg).

    The COM is held in every frame by moving the whole frame back by what the legs moved it,
    beyond the constant offset. That moves the feet too (by about the legs' share of the mass
    times their correction), so the corrections are taken again on what the clip has become,
    until none is left above tolerance m (passes at most). The COM of a frame with only its legs
    moved comes from the other triangles' sums, taken once (geometry.com.PartlyMovingCentre).
    Returns (points (F, V, 3), Planting)."""
    p = np.asarray(points) if in_place else np.array(points, dtype=np.float64)
    f = p.shape[0]
    legs = [np.asarray(leg, dtype=np.int64) for leg in legs]
    stance = np.asarray(stance, dtype=bool)
    offset = best_offset(p[:, :, up].min(axis=1) - floor, stance, cap)
    if not legs:
        p[:, :, up] += offset
        return p, Planting(offset, np.zeros((f, 0)), 0.0, 0)
    system = _Legs.of(np.asarray(p[0], dtype=np.float64), triangles, legs, up)
    leg_of = np.full(p.shape[1], -1, dtype=np.int64)
    for k, leg in enumerate(legs):
        leg_of[leg] = k
    leg_of = leg_of[system.idx]
    base = np.asarray(p[:, system.idx, up], dtype=np.float64)               # (F, n)

    def lows(u, shift):
        h = base + u + shift[:, None]
        return np.stack([h[:, leg_of == k].min(axis=1) for k in range(len(legs))], axis=1) - floor

    zero = np.zeros((f, system.idx.size))
    raw = lows(zero, np.zeros(f))
    step = max(1, (1 << 22) // max(system.a.size, 1))
    shortest = np.min([system.lengths(p[lo:lo + step]).min(axis=0) for lo in range(0, f, step)], axis=0)
    shape = system.ramp(shortest)                                            # each edge at its shortest
    change = np.abs(shape[system.b] - shape[system.a])                       # (E,) m per metre of correction
    order = np.argsort(leg_of[system.a], kind="stable")
    starts = np.searchsorted(leg_of[system.a][order], np.arange(len(legs)))
    unit = np.zeros((f, len(legs)))                                          # each leg's largest strain per metre
    reach = np.full((f, len(legs)), np.inf)                                  # (F, K) m: the largest correction
    at = np.minimum(starts, max(system.a.size - 1, 0))
    for lo in range(0, f, step):                                             # a loop over frame blocks
        length = system.lengths(p[lo:lo + step])
        per = change / length
        left = np.full_like(per, budget)                                     # the strain each edge may still take
        if reference is not None:
            left = np.maximum(budget - np.abs(length / system.lengths(reference[lo:lo + step]) - 1.0), 0.0)
        with np.errstate(divide="ignore", invalid="ignore"):
            room = np.where(per > 0, left / per, np.inf)
        unit[lo:lo + step] = np.maximum.reduceat(per[:, order], at, axis=1)
        reach[lo:lo + step] = np.minimum.reduceat(room[:, order], at, axis=1)
    empty = np.bincount(leg_of[system.a], minlength=len(legs)) == 0
    unit[:, empty], reach[:, empty] = 0.0, np.inf
    offset = max(offset, float((-raw - reach).max()))                        # no leg sunk deeper than it reaches
    base += offset
    from ..geometry.com import PartlyMovingCentre

    solid = PartlyMovingCentre(p, closed, system.idx, up)
    goal = solid.com(zero)
    wanted = leg_corrections(raw + offset, 0.0, stance, cap, standing)
    cut = np.abs(wanted) > reach * (1 + 1e-9)
    total = np.clip(wanted, -reach, reach)
    for i in range(passes + 1):
        u = total[:, leg_of] * shape
        shift = goal - solid.com(u)                                           # (F, 3)
        if i == passes:
            break
        wanted = total + leg_corrections(lows(u, shift[:, up]), 0.0, stance, cap, standing)
        cut |= np.abs(wanted) > reach * (1 + 1e-9)
        wanted = np.clip(wanted, -reach, reach)                               # a leg at its reach stays there
        if np.abs(wanted - total).max(initial=0.0) <= tolerance:
            break
        total = wanted
    sunk = lows(u, shift[:, up])
    offset -= min(0.0, float(sunk[np.abs(total).max(axis=1) > 0].min(initial=0.0)))   # what the budget left sunk
    p[:, system.idx, up] += u
    p += shift[:, None, :]
    p[:, :, up] += offset
    worst = float((np.abs(total) * unit).max(initial=0.0))
    solved = np.abs(total).max(axis=1) > 0
    return p, Planting(float(offset), total, worst, int(solved.sum()), tuple(int(t) for t in np.flatnonzero(cut.any(axis=1))))

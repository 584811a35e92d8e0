"""Planting by the legs: stance feet brought onto the ground by deforming the legs alone.

Experimental, not yet a pipeline step (docs/benchmarks.md, "Planting by the legs"): a pass over
a finished mesh. In every frame each leg's lowest vertex is to be on or above the ground, and in
every stance frame (not in flight) the lowest of the legs at most `cap` above it. The whole mesh
first moves by one constant offset along up (best_offset: the one that leaves the least to do
frame by frame; a constant costs no momentum). What is left is each leg's correction c (F, K) m,
carried by a vertical displacement field u over the legs' vertices. In each frame, u is 0 where a
leg meets the rest of the body and c_k on leg k's foot (its lowest FOOT_SHARE of vertices in the
first frame). In between, u minimises Σ_e w_e (u_a − u_b)² with w_e = 1 / ℓ_e(t)² (each edge's
relative change, against its length in that frame), then reweighted a few rounds (w_e times
(strain_e / strain)² where an edge's strain exceeds `strain`), which spreads the change along the
leg instead of onto its shortest edges or the narrow parts of its top boundary. Only frames with a
correction are solved. A leg's length then changes over its whole height (horse -> camel: 17 mm
at most, on legs of about 0.45 m, at an edge change of 3.8 %), where a joint bend or a strain of
linear-blend skinning concentrates it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

__all__ = ["FOOT_SHARE", "PLANT_STRAIN", "ROUNDS", "Planting", "best_offset", "leg_corrections", "plant"]

FOOT_SHARE = 0.05       # of a leg's vertices, the lowest in the first frame: its foot, moved by the whole correction
PLANT_STRAIN = 0.03     # the edge strain above which an edge is stiffened (the reweighting)
ROUNDS = 6              # reweighting rounds per frame


@dataclass(frozen=True)
class Planting:
    """What plant did: offset m (the constant, along up), corrections (F, K) m per leg and frame,
    max_strain: the largest relative edge change the displacement field made (in the mesh's own
    frames), frames_solved: how many frames needed a correction."""

    offset: float
    corrections: np.ndarray
    max_strain: float
    frames_solved: int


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


def plant(points: np.ndarray, triangles: np.ndarray, legs, up: int, floor: float, stance: np.ndarray,
          cap: float, strain: float = PLANT_STRAIN, rounds: int = ROUNDS,
          standing: np.ndarray | None = None) -> tuple[np.ndarray, Planting]:
    """The mesh with its feet planted by its legs (module docstring), and what was done.

    points: (F, V, 3) m (not modified); triangles (T, 3); legs: K vertex index arrays, disjoint, each
    one leg (its foot at its lowest); up: the up axis; floor: the ground's height m; stance: (F,)
    bool, the frames not in flight; cap m: how far above the ground a stance frame's lowest leg
    may end; standing: (F, K) bool, the frames each leg stands (leg_corrections; None: any leg).
    Returns (points (F, V, 3) float64, Planting)."""
    from ..geometry.mesh import unique_edges

    p = np.asarray(points, dtype=np.float64)
    f, v_count = p.shape[:2]
    legs = [np.asarray(leg, dtype=np.int64) for leg in legs]
    stance = np.asarray(stance, dtype=bool)
    out = p.copy()
    whole = p[:, :, up].min(axis=1) - floor
    offset = best_offset(whole, stance, cap)
    out[:, :, up] += offset
    if not legs:
        return out, Planting(offset, np.zeros((f, 0)), 0.0, 0)
    leg_lows = np.stack([p[:, leg, up].min(axis=1) - floor for leg in legs], axis=1)
    c = leg_corrections(leg_lows, offset, stance, cap, standing)
    union = np.zeros(v_count, dtype=bool)
    for leg in legs:
        union[leg] = True
    idx = np.flatnonzero(union)
    place = np.full(v_count, -1, dtype=np.int64)
    place[idx] = np.arange(idx.size)
    edges, _ = unique_edges(triangles)
    inner = edges[union[edges[:, 0]] & union[edges[:, 1]]]
    border = edges[union[edges[:, 0]] != union[edges[:, 1]]]
    at_border = np.zeros(idx.size, dtype=bool)
    at_border[place[border[union[border[:, 0]] == 0, 1]]] = True          # the leg end of each border edge
    at_border[place[border[union[border[:, 1]] == 0, 0]]] = True
    foot = np.full(idx.size, -1, dtype=np.int64)                           # the leg whose foot a vertex is on
    for k, leg in enumerate(legs):
        y0 = p[0, leg, up]
        foot[place[leg[y0 <= np.quantile(y0, FOOT_SHARE)]]] = k
    fixed = at_border | (foot >= 0)
    free = ~fixed
    a, b = place[inner[:, 0]], place[inner[:, 1]]
    n = idx.size
    worst = 0.0
    solved = np.flatnonzero(np.abs(c).max(axis=1) > 0)
    for t in solved:                                                       # a loop over frames
        value = np.where((foot >= 0) & ~at_border, c[t, np.maximum(foot, 0)], 0.0)
        e = p[t, inner[:, 1]] - p[t, inner[:, 0]]
        length = np.sqrt(np.maximum((e ** 2).sum(axis=1), 1e-18))
        w = 1.0 / length ** 2
        for _ in range(rounds + 1):
            adj = sp.coo_matrix((np.r_[w, w], (np.r_[a, b], np.r_[b, a])), shape=(n, n)).tocsr()
            lap = (sp.diags(np.asarray(adj.sum(axis=1)).ravel()) - adj).tocsc()
            u = value.copy()
            u[free] = spla.spsolve(lap[free][:, free].tocsc(), -(lap[free][:, fixed] @ value[fixed]))
            s = np.abs(u[b] - u[a]) / length
            w = w * np.maximum(1.0, (s / strain) ** 2)
        worst = max(worst, float(s.max(initial=0.0)))
        out[t, idx, up] += u
    return out, Planting(float(offset), c, worst, int(solved.size))

"""Outside figures: the ground figures of a mesh measured without pre-selecting its points.

The figures of :mod:`.analysis` (``skate`` and the rest) are measured over the *contact
points*, which are chosen because they do not slide against the belt: a skate figure over them
cannot see a slide (issue 25, item 8: "measure without pre-selecting"). The figures here take
every vertex near a **given** ground instead, so the ground does not move with the mesh
measured: a run measures its initial and its written mesh against the initial target's ground.

Inputs, all in metres and seconds: points (F, V, 3), the up axis, the ground height g (along
up), the belt velocity b (3,) (its component along up is ignored), the body height H, and the
tolerance τ (default 2 %), a share of H. Let h(t, v) = points[t, v, up] − g and write x(t, v)
for the two ground-plane coordinates of a vertex.

- **Near the ground:** vertex v is near in frame t when h(t, v) ≤ τ H: within τ H above the
  ground, or anywhere under it (a sunk vertex is on the ground as much as a touching one).
- **Stance frames:** the frames not in the given flight mask (the given ground's), or, without
  one, the frames with a vertex near the ground.
- **Slide** (mm per frame): for every vertex near in both frames t and t + 1,
  ‖x(t + 1, v) − x(t, v) − b_along · (s(t + 1) − s(t))‖, s the frame's seconds: its ground-plane
  step less the belt's. Reported as p50, p90 and max over all such (t, v) pairs, and their
  count (p50/p90/max None without any).
- **Penetration** (mm): per frame max(0, −min_v h(t, v)), the depth of the lowest vertex under
  the ground; p95 and max over all frames.
- **Stance float** (mm): per stance frame max(0, min_v h(t, v)), the height of the lowest vertex
  above the ground; p95 and max over the stance frames (None without any).
- **Flight residual** (g): :func:`.analysis.ballistic_residual` of the body COM in the given
  flight frames (max and mean; None without a flight mask or flight frames). The body COM is
  the solid's (divergence theorem, ``geometry.com.body_moments``) when closed triangles are
  given, else the vertex mean (a point set), unless a body COM is passed in.
- **Support inside** (share of frames): over the stance frames whose near vertices have three or
  more points not on a line in the ground plane, the share in which the body COM's ground
  projection lies inside (or on) the convex hull of those vertices' ground-plane coordinates
  (scipy.spatial.ConvexHull); None when no frame counts.

Percentiles are NumPy's (linear interpolation).
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

TOLERANCE = 0.02             # of the body height: how close to the ground a vertex is near it
BLOCK_ELEMENTS = 1 << 21     # frame × vertex values per block of the slide (bounded temporaries)


def _percentile(a: np.ndarray, q: float):
    return float(np.percentile(a, q)) if a.size else None


def _max(a: np.ndarray):
    return float(a.max()) if a.size else None


def slides(points_m: np.ndarray, seconds: np.ndarray, up: int, ground_height_m: float,
           belt_velocity_m_s, limit_m: float, block_elements: int = BLOCK_ELEMENTS) -> np.ndarray:
    """The slide (m) of every (t, v) pair near the ground (h ≤ limit_m) in frames t and t + 1
    (module docstring), in no particular order."""
    p = np.asarray(points_m)
    f, n_v = p.shape[0], p.shape[1]
    along = [i for i in range(3) if i != up]
    belt = np.asarray(belt_velocity_m_s, dtype=np.float64)[along]
    dt = np.diff(np.asarray(seconds, dtype=np.float64))
    step = max(2, int(block_elements) // max(n_v, 1))
    out = []
    for lo in range(0, f - 1, step - 1):                      # blocks of frames lo..hi overlap by one
        hi = min(f, lo + step)
        blk = np.asarray(p[lo:hi], dtype=np.float64)
        near = blk[:, :, up] - ground_height_m <= limit_m
        t, v = np.nonzero(near[:-1] & near[1:])
        d = blk[t + 1, v][:, along] - blk[t, v][:, along] - belt[None, :] * dt[lo + t][:, None]
        out.append(np.linalg.norm(d, axis=1))
    return np.concatenate(out) if out else np.zeros(0)


def support_inside_share(points_m: np.ndarray, up: int, near: np.ndarray, body_com: np.ndarray,
                         frames: np.ndarray) -> tuple[float | None, int]:
    """(share, frames counted) of the frames whose body COM's ground projection lies inside the
    hull of that frame's near vertices (module docstring)."""
    from scipy.spatial import ConvexHull, QhullError

    along = [i for i in range(3) if i != up]
    inside = []
    for t in np.flatnonzero(frames):
        q = np.asarray(points_m[t][near[t]][:, along], dtype=np.float64)
        if q.shape[0] < 3:
            continue
        try:
            hull = ConvexHull(q)
        except QhullError:                                     # all on a line (or one point)
            continue
        c = np.asarray(body_com[t], dtype=np.float64)[along]
        scale = max(float(np.ptp(q, axis=0).max()), 1e-300)
        inside.append(bool((hull.equations[:, :2] @ c + hull.equations[:, 2] <= 1e-9 * scale).all()))
    return (float(np.mean(inside)) if inside else None), len(inside)


def outside_figures(points_m: np.ndarray, seconds: np.ndarray, up: int, ground_height_m: float,
                    belt_velocity_m_s, body_height_m: float, *, flight=None, closed_triangles=None,
                    body_com=None, periodic: bool = False, drifting: bool = False,
                    tolerance: float = TOLERANCE) -> dict:
    """The outside figures (module docstring) of points_m (F, V, 3) m against a given ground.

    flight: (F,) bool, the given ground's flight frames; closed_triangles: (T, 3) for the solid's
    body COM; body_com: (F, 3) m, the body COM itself (overrides closed_triangles); periodic:
    whether the clip loops, drifting: only in its co-moving frame (for the flight residual's
    spline, analysis.ballistic_residual)."""
    from .analysis import ballistic_residual

    p = np.asarray(points_m)
    f = p.shape[0]
    limit = float(tolerance) * float(body_height_m)
    h = np.asarray(p[:, :, up], dtype=np.float64) - float(ground_height_m)      # (F, V)
    near = h <= limit
    low = h.min(axis=1)
    stance = ~np.asarray(flight, dtype=bool) if flight is not None else near.any(axis=1)
    s = slides(p, seconds, up, float(ground_height_m), belt_velocity_m_s, limit) * 1e3
    depth = np.maximum(0.0, -low) * 1e3
    floating = np.maximum(0.0, low[stance]) * 1e3
    if body_com is None:
        if closed_triangles is not None:
            from ..geometry.com import body_moments

            body_com = body_moments(p, closed_triangles)[1]
        else:
            body_com = np.asarray(p, dtype=np.float64).mean(axis=1)
    body_com = np.asarray(body_com, dtype=np.float64)
    residual = {"max": None, "mean": None, "frames": 0}
    if flight is not None and f >= 4:
        residual = ballistic_residual(body_com, seconds, SimpleNamespace(flight=~stance, up=up),
                                      periodic=periodic, meters_per_unit=1.0, drifting=drifting)
    share, counted = support_inside_share(p, up, near, body_com, stance)
    return {
        "tolerance_m": limit,
        "slide_p50_mm": _percentile(s, 50), "slide_p90_mm": _percentile(s, 90), "slide_max_mm": _max(s),
        "slide_pairs": int(s.size),
        "penetration_p95_mm": float(np.percentile(depth, 95)), "penetration_max_mm": float(depth.max()),
        "stance_frames": int(stance.sum()),
        "stance_float_p95_mm": _percentile(floating, 95), "stance_float_max_mm": _max(floating),
        "flight_frames": int(residual["frames"]),
        "flight_residual_max_g": residual["max"], "flight_residual_mean_g": residual["mean"],
        "support_inside": share, "support_frames": counted,
    }

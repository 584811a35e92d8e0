"""Centre-of-mass curves: cubic B-spline velocity/acceleration operators, loop detection, COM and momentum per segment."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import make_interp_spline

__all__ = ["velocity_operator", "is_looping", "frame_steps", "derivatives", "ComCurves",
           "curves_from_com", "com_curves", "COM_METHODS", "DEFAULT_COM_METHOD"]

#: how segment COMs are measured in each frame (com_curves' method=; usd_retarget.com): "carried"
#: is the physical-truth rule, "voxel" voxelises every frame, "rigid" carries the first-frame
#: COMs by rigid fits alone
COM_METHODS = ("carried", "voxel", "rigid")
DEFAULT_COM_METHOD = "carried"


def _period_step(seconds: np.ndarray) -> float:
    """The time step used to close a loop (last frame -> first frame): the median frame step."""
    return float(np.median(np.diff(seconds)))


def velocity_operator(seconds: np.ndarray, periodic: bool, order: int = 1) -> np.ndarray:
    """Matrix D (F, F) such that D @ x is the order-th time derivative at the frame times of the
    cubic B-spline interpolating x (F, ...) at `seconds`.

    seconds: (F,) float64, strictly increasing frame times in seconds
    periodic: False -> not-a-knot end conditions; True -> periodic spline whose period also
        covers the step from the last frame back to the first: the knots are `seconds` plus one
        more at seconds[-1] + dt (dt = median frame step) carrying the first sample again, i.e.
        frame F-1 -> frame 0 is taken as an ordinary step of length dt.
    order: 0 (interpolation, the identity), 1 (velocity, 1/s) or 2 (acceleration, 1/s²); 3 allowed.
    The interpolant is linear in x, so D is the spline of the identity: use D @ x.reshape(F, -1).
    With few frames the degree drops: not-a-knot uses min(3, F - 1), periodic uses 3 for F >= 3
    and 1 for F = 2; F = 1 gives zeros for order >= 1.
    """
    t = np.asarray(seconds, dtype=np.float64).reshape(-1)
    n = t.size
    order = int(order)
    if order < 0 or order > 3:
        raise ValueError(f"velocity_operator: order must be 0..3, got {order}")
    if n == 0:
        return np.zeros((0, 0))
    if n > 1 and np.any(np.diff(t) <= 0):
        raise ValueError("velocity_operator: seconds must be strictly increasing")
    if order == 0:
        return np.eye(n)
    if n == 1:
        return np.zeros((1, 1))
    eye = np.eye(n)
    if periodic:
        tk = np.append(t, t[-1] + _period_step(t))
        yk = np.vstack([eye, eye[:1]])
        k = 3 if n >= 3 else 1  # odd degree: periodic interpolation is well posed on any knots
        spl = make_interp_spline(tk, yk, k=k, bc_type="periodic")
    else:
        k = min(3, n - 1)
        spl = make_interp_spline(t, eye, k=k, bc_type="not-a-knot" if k == 3 else None)
    if order > k:
        return np.zeros((n, n))
    return np.ascontiguousarray(spl.derivative(order)(t))


def frame_steps(points: np.ndarray) -> tuple[np.ndarray, float]:
    """RMS vertex displacement of each step frame f -> f+1 (F-1,), and of the closing step last -> first.

    points: (F, V, 3) float64
    """
    p = np.asarray(points, dtype=np.float64)
    steps = np.sqrt(((p[1:] - p[:-1]) ** 2).sum(axis=-1).mean(axis=-1))
    closing = float(np.sqrt(((p[0] - p[-1]) ** 2).sum(axis=-1).mean()))
    return steps, closing


def is_looping(points: np.ndarray, tol: float = 2.0) -> bool:
    """True when the animation loops: the step from the last frame back to the first is a normal step.

    points: (F, V, 3) float64. The closing step (RMS over vertices of |x_0 - x_{F-1}|) is compared
    with the typical (median) frame-to-frame step: looping iff closing <= tol * median step.
    (The shared horse_gallop: 48 frames = two copies of a 24-frame cycle; its closing step is about
    1.7 median steps.) Fewer than 3 frames never loop; a motionless animation loops.
    """
    p = np.asarray(points, dtype=np.float64)
    if p.shape[0] < 3:
        return False
    steps, closing = frame_steps(p)
    typical = float(np.median(steps))
    if typical <= 0.0:
        return bool(closing <= 0.0) or bool(closing <= tol * float(steps.max()))
    return bool(closing <= tol * typical)


@dataclass(frozen=True)
class ComCurves:
    """Centre-of-mass trajectories of the segments and the body, with B-spline derivatives.

    com, velocity, acceleration, momentum: (F, S, 3) in m, m/s, m/s², kg·m/s
    body_com, body_velocity, body_acceleration, body_momentum: (F, 3), same units
    masses: (S,) kg; seconds: (F,) s; periodic: whether the splines were periodic
    method: how the COMs were measured (a COM_METHODS entry, or "given")
    closure: (F, 3) m, the per-frame shift the voxel rule adds to every segment so that the
        mass-weighted mean equals the solid's COM (usd_retarget.com); None for other methods
    """

    com: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    momentum: np.ndarray
    body_com: np.ndarray
    body_velocity: np.ndarray
    body_acceleration: np.ndarray
    body_momentum: np.ndarray
    masses: np.ndarray
    seconds: np.ndarray
    periodic: bool
    method: str = "given"
    closure: np.ndarray | None = None

    @property
    def speed(self) -> np.ndarray:
        """Segment COM speeds (F, S), m/s."""
        return np.linalg.norm(self.velocity, axis=-1)

    @property
    def body_speed(self) -> np.ndarray:
        """Body COM speed (F,), m/s."""
        return np.linalg.norm(self.body_velocity, axis=-1)


def derivatives(x: np.ndarray, seconds: np.ndarray, periodic: bool) -> tuple[np.ndarray, np.ndarray]:
    """Velocity and acceleration at the frames of the cubic B-spline through x (F, ...)."""
    x = np.asarray(x, dtype=np.float64)
    flat = x.reshape(x.shape[0], -1)
    v = velocity_operator(seconds, periodic, 1) @ flat
    a = velocity_operator(seconds, periodic, 2) @ flat
    return v.reshape(x.shape), a.reshape(x.shape)


def curves_from_com(com: np.ndarray, masses: np.ndarray, seconds: np.ndarray, periodic: bool,
                    method: str = "given", closure: np.ndarray | None = None) -> ComCurves:
    """ComCurves from given segment COM positions com (F, S, 3) m and masses (S,) kg."""
    com = np.asarray(com, dtype=np.float64)
    m = np.asarray(masses, dtype=np.float64).reshape(-1)
    t = np.asarray(seconds, dtype=np.float64).reshape(-1)
    if com.ndim != 3 or com.shape[0] != t.size or com.shape[1] != m.size or com.shape[2] != 3:
        raise ValueError(f"com {com.shape} does not match seconds {t.shape} and masses {m.shape}")
    vel, acc = derivatives(com, t, bool(periodic))
    total = float(m.sum())
    w = m / total if total > 0 else np.full(m.size, 1.0 / max(m.size, 1))
    body = np.einsum("s,fsi->fi", w, com)
    body_v = np.einsum("s,fsi->fi", w, vel)          # the spline is linear: same as D @ body
    body_a = np.einsum("s,fsi->fi", w, acc)
    momentum = m[None, :, None] * vel
    return ComCurves(com=com, velocity=vel, acceleration=acc, momentum=momentum, body_com=body,
                     body_velocity=body_v, body_acceleration=body_a,
                     body_momentum=momentum.sum(axis=1), masses=m, seconds=t,
                     periodic=bool(periodic), method=method, closure=closure)


def com_curves(points: np.ndarray, triangles: np.ndarray, triangle_labels: np.ndarray, mass_model,
               seconds: np.ndarray, periodic: bool | None = None, loop_tol: float = 2.0,
               reference: np.ndarray | None = None, method: str = DEFAULT_COM_METHOD,
               cubes=None) -> ComCurves:
    """Segment and body COM curves, velocities, accelerations and linear momenta.

    points: (F, V, 3) float64 metres; triangles: (T, 3) int (or a Topology);
    triangle_labels: (T,) int; mass_model: a mass.MassModel from the first frame (its masses,
    voxel size, closed surface and coms); seconds: (F,) float64 frame times
    method (usd_retarget.com has the rules):
      "carried" (default): the physical-truth rule. The body COM is the solid's, by the
          divergence theorem in every frame. Each segment's is the mean of the mass step's
          cubes, carried with the segment's rigid fit and its vertices' non-rigid residuals.
          A per-frame shift common to all segments makes their mass-weighted mean the body COM.
      "voxel": like "carried", but each frame is voxelised anew and its cubes are given to the
          nearest segment (the cut moves with the pose; a reference, not a material partition).
      "rigid": each segment's first-frame voxel COM is carried through every frame by the
          segment's rigid fit alone (rigid.fit_groups of its vertices, reference -> frame);
          exact for rigid segments only, and the body COM is the segments' weighted mean.
    reference: (V, 3) the pose the mass model was computed in, when it is not points[0] (e.g.
    an edited animation measured against its original first frame).
    cubes: for "carried", a com.CarriedCubes already made from mass_model and reference (it is
    made here when None; pass it when measuring many edits of one animation).
    Velocities and accelerations come from the cubic B-spline through the frames
    (velocity_operator). periodic None -> is_looping(points, loop_tol).
    """
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 3 or p.shape[2] != 3:
        raise ValueError(f"points must have shape (F, V, 3), got {p.shape}")
    if method not in COM_METHODS:
        raise ValueError(f"com_curves: unknown method {method!r}; choose one of {COM_METHODS}")
    tri = getattr(triangles, "triangles", triangles)
    tri = np.asarray(tri, dtype=np.int64)
    masses = np.asarray(mass_model.masses, dtype=np.float64)
    if periodic is None:
        periodic = is_looping(p, loop_tol)
    if method in ("carried", "voxel"):
        from .com import body_triangles, carried_cubes, carried_segment_coms, volume_coms, voxel_segment_coms
        from .rigid import vertex_labels_from_triangles

        closed = body_triangles(tri, mass_model.exact, p.shape[1])
        if method == "voxel":
            seg_com, _ = voxel_segment_coms(p, tri, triangle_labels, masses.size, mass_model.voxel_size, closed)
        else:
            if cubes is None:
                ref = p[0] if reference is None else np.asarray(reference, dtype=np.float64)
                cubes = carried_cubes(mass_model, ref, vertex_labels_from_triangles(tri, triangle_labels, p.shape[1]))
            seg_com = carried_segment_coms(p, cubes)
        measured = volume_coms(p, seg_com, masses, closed)
        return curves_from_com(measured.com, masses, seconds, bool(periodic), method, measured.closure)
    from .rigid import fit_groups, vertex_labels_from_triangles

    coms0 = np.asarray(mass_model.coms, dtype=np.float64)
    groups = masses.size
    vlab = vertex_labels_from_triangles(tri, triangle_labels, p.shape[1])
    ref = p[0] if reference is None else np.asarray(reference, dtype=np.float64)
    fits = fit_groups(ref, p, vlab, groups=groups)
    com = fits.transform_points(coms0)                            # (F, S, 3)
    empty = np.bincount(vlab, minlength=groups) == 0
    if np.any(empty):                                             # no vertex: keep it still
        com[:, empty] = coms0[empty]
    return curves_from_com(com, masses, seconds, bool(periodic), method)

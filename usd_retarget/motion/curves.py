"""Centre-of-mass curves: cubic B-spline velocity/acceleration operators, loop detection, COM and momentum per segment."""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import scipy.sparse as sp
from scipy.interpolate import BSpline, make_interp_spline
from scipy.sparse.linalg import splu

__all__ = ["SplineBasis", "velocity_operator", "Travel", "travel_of", "co_moving_loop", "loop_of", "Loop",
           "loop_velocity", "line_velocity", "is_looping", "frame_steps", "derivatives", "ComCurves",
           "curves_from_com", "com_curves", "COM_METHODS", "DEFAULT_COM_METHOD"]

#: how segment COMs are measured in each frame (com_curves' method=; usd_retarget.com): "carried"
#: is the physical-truth rule, "voxel" voxelises every frame, "rigid" carries the first-frame
#: COMs by rigid fits alone
COM_METHODS = ("carried", "voxel", "rigid")
DEFAULT_COM_METHOD = "carried"


def _period_step(seconds: np.ndarray) -> float:
    """The time step used to close a loop (last frame -> first frame): the median frame step."""
    return float(np.median(np.diff(seconds)))


@dataclass(frozen=True)
class SplineBasis:
    """The cubic B-spline through a clip's frames as sparse, banded matrices on its control points.

    With c (F, ...) the spline's control points (coefficients), the positions, velocities and
    accelerations at the frame times are x = B c, v = B1 c, a = B2 c. Every matrix is (F, F) CSR
    with at most k + 1 entries a row (a periodic spline's rows wrap around the corners), and B is
    invertible: c = B⁻¹ x is one banded sparse LU solve. So a derivative costs O(F), where the dense
    operator B1 B⁻¹ of :func:`velocity_operator` costs O(F²) — and the optimiser can take c as its
    variables, which keeps every term and constraint sparse.

    seconds: (F,) frame times; periodic: whether the spline closes the loop (velocity_operator has
    the rules); degree: the spline degree actually used (it drops for very short clips).
    """

    B: sp.csr_matrix
    B1: sp.csr_matrix
    B2: sp.csr_matrix
    seconds: np.ndarray
    periodic: bool
    degree: int

    @classmethod
    def of(cls, seconds: np.ndarray, periodic: bool) -> "SplineBasis":
        t = np.asarray(seconds, dtype=np.float64).reshape(-1)
        n = t.size
        if n > 1 and np.any(np.diff(t) <= 0):
            raise ValueError("velocity_operator: seconds must be strictly increasing")
        if n <= 1:
            eye = sp.identity(n, format="csr")
            zero = sp.csr_matrix((n, n))
            return cls(eye, zero, zero, t, bool(periodic), 0)
        if periodic:
            k = 3 if n >= 3 else 1  # odd degree: periodic interpolation is well posed on any knots
            tk = np.append(t, t[-1] + _period_step(t))
            y = np.append(np.zeros(n), 0.0)
            knots = make_interp_spline(tk, y, k=k, bc_type="periodic").t
        else:
            k = min(3, n - 1)
            knots = make_interp_spline(t, np.zeros(n), k=k, bc_type="not-a-knot" if k == 3 else None).t
        coef = knots.size - k - 1
        fold = None
        if periodic:   # the last k coefficients repeat the first k: fold them onto those
            cols = np.arange(coef) % (coef - k)
            fold = sp.csr_matrix((np.ones(coef), (np.arange(coef), cols)), shape=(coef, coef - k))

        def design(order):
            """(F, coef) matrix of the order-th derivative of each basis function at t."""
            if order > k:
                return sp.csr_matrix((n, coef))
            kk, tt = k, knots
            chain = sp.identity(coef, format="csr")
            for _ in range(order):   # derivative of a B-spline: degree k-1 on t[1:-1], differenced coefficients
                m = tt.size - kk - 1
                scale = kk / (tt[kk + 1:kk + m] - tt[1:m])
                diff = sp.diags([-scale, scale], [0, 1], shape=(m - 1, m), format="csr")
                chain = diff @ chain
                kk, tt = kk - 1, tt[1:-1]
            mat = BSpline.design_matrix(t, tt, kk).tocsr() @ chain
            return mat @ fold if fold is not None else mat

        mats = [design(o) for o in range(3)]
        for m_ in mats:
            m_.eliminate_zeros()
        return cls(mats[0].tocsr(), mats[1].tocsr(), mats[2].tocsr(), t, bool(periodic), k)

    @property
    def frames(self) -> int:
        return int(self.seconds.size)

    def _lu(self):
        lu = self.__dict__.get("_lu_cache")
        if lu is None:
            lu = splu(self.B.tocsc())
            object.__setattr__(self, "_lu_cache", lu)
        return lu

    def coefficients(self, x: np.ndarray) -> np.ndarray:
        """Control points c with B c = x, for x (F, ...): the same shape."""
        x = np.asarray(x, dtype=np.float64)
        if self.frames <= 1:
            return x.copy()
        flat = x.reshape(self.frames, -1)
        return np.asarray(self._lu().solve(np.ascontiguousarray(flat))).reshape(x.shape)

    def derivative(self, x: np.ndarray, order: int = 1) -> np.ndarray:
        """The order-th time derivative (0, 1 or 2) at the frames of the spline through x (F, ...)."""
        mat = (self.B, self.B1, self.B2)[int(order)]
        c = self.coefficients(x)
        return np.asarray(mat @ c.reshape(self.frames, int(np.prod(c.shape[1:])))).reshape(c.shape)

    def dense(self, order: int = 1) -> np.ndarray:
        """The dense (F, F) operator (B, B1 or B2 by order) @ B⁻¹: O(F²) memory, for small clips."""
        if order == 0:
            return np.eye(self.frames)
        return self.derivative(np.eye(self.frames), order)


def velocity_operator(seconds: np.ndarray, periodic: bool, order: int = 1) -> np.ndarray:
    """Dense matrix D (F, F) such that D @ x is the order-th time derivative at the frame times of
    the cubic B-spline interpolating x (F, ...) at `seconds` — SplineBasis.dense(order).

    seconds: (F,) float64, strictly increasing frame times in seconds
    periodic: False -> not-a-knot end conditions; True -> periodic spline whose period also
        covers the step from the last frame back to the first: the knots are `seconds` plus one
        more at seconds[-1] + dt (dt = median frame step) carrying the first sample again, i.e.
        frame F-1 -> frame 0 is taken as an ordinary step of length dt.
    order: 0 (interpolation, the identity), 1 (velocity, 1/s) or 2 (acceleration, 1/s²).
    The interpolant is linear in x, so D is the spline of the identity: use D @ x.reshape(F, -1).
    With few frames the degree drops: not-a-knot uses min(3, F - 1), periodic uses 3 for F >= 3
    and 1 for F = 2; F = 1 gives zeros for order >= 1. O(F²): long clips use SplineBasis.
    """
    order = int(order)
    if order < 0 or order > 2:
        raise ValueError(f"velocity_operator: order must be 0..2, got {order}")
    return SplineBasis.of(seconds, periodic).dense(order)


def _repeat(x: np.ndarray, tol: float = 0.05) -> int:
    """The shortest whole fraction N = F/q (q ≥ 2, N ≥ 6) of the clip after which x (F, ...)
    repeats up to a constant shift (RMS deviation ≤ tol × RMS frame step), else F."""
    f = x.shape[0]
    flat = x.reshape(f, -1)
    step = float(np.sqrt(((flat[1:] - flat[:-1]) ** 2).sum(axis=1).mean())) if f > 1 else 0.0
    best = f
    for q in range(2, f // 6 + 1):
        if f % q:
            continue
        n = f // q
        diff = flat[n:] - flat[:-n]
        dev = float(np.sqrt(((diff - diff.mean(axis=0)) ** 2).sum(axis=1).mean()))
        if dev <= tol * step:
            best = n
    return best


def loop_velocity(path: np.ndarray, seconds: np.ndarray) -> np.ndarray:
    """Mean velocity (3,) of a path (F, 3) that repeats itself up to a steady drift.

    When the clip holds its cycle more than once (the shared gallop: one 24-frame cycle played
    twice), the drift is the mean shift between repeats, x(t + N dt) − x(t) = V N dt over every
    frame of the first copies: exact for a repeated cycle, whatever its seam looks like.
    Otherwise a cycle of F frames played while travelling at V has x(t_F) = x(t_0) + V T, T the
    clip's period (F steps), and the closing step x(t_F) − x(t_{F−1}) is estimated by the mean of
    the last and the first step (the co-moving motion is smooth across the loop), so
    V T = x_{F−1} − x_0 + ((x_{F−1} − x_{F−2}) + (x_1 − x_0)) / 2.
    """
    x = np.asarray(path, dtype=np.float64)
    t = np.asarray(seconds, dtype=np.float64)
    if x.shape[0] < 3:
        return np.zeros(x.shape[1:])
    dt = _period_step(t)
    n = _repeat(x)
    if n < x.shape[0]:
        return (x[n:] - x[:-n]).mean(axis=0) / (n * dt)
    period = float(t[-1] - t[0]) + dt
    return (x[-1] - x[0] + 0.5 * ((x[-1] - x[-2]) + (x[1] - x[0]))) / period


def line_velocity(path: np.ndarray, seconds: np.ndarray) -> np.ndarray:
    """Slope (3,) of the least-squares line through a path (F, 3): the mean velocity of a clip that does not loop."""
    x = np.asarray(path, dtype=np.float64)
    t = np.asarray(seconds, dtype=np.float64)
    if x.shape[0] < 2:
        return np.zeros(x.shape[1:])
    tc = t - t.mean()
    return (tc[:, None] * (x - x.mean(axis=0))).sum(axis=0) / float((tc ** 2).sum())


@dataclass(frozen=True)
class Travel:
    """A clip's travel path: the straight line origin + velocity (t − t₀) that its body COM
    follows on average, and whether the motion about it loops.

    velocity: (3,) m/s (or stage units/s, like the path it came from); origin: (3,) the line at
    seconds[0]; periodic: the motion about the line is a loop (the clip's co-moving frame loops).
    A cycle's travel is its mean velocity (loop_velocity); a clip that does not loop gets the
    least-squares line through its body COM (line_velocity).
    """

    velocity: np.ndarray
    origin: np.ndarray
    seconds: np.ndarray
    periodic: bool

    def path(self) -> np.ndarray:
        """The travel line at every frame: (F, 3)."""
        return self.origin[None, :] + (self.seconds - self.seconds[0])[:, None] * self.velocity[None, :]

    def offset(self) -> np.ndarray:
        """The travel since the first frame, (F, 3): path() − origin."""
        return (self.seconds - self.seconds[0])[:, None] * self.velocity[None, :]

    def with_velocity(self, velocity) -> "Travel":
        return Travel(np.asarray(velocity, np.float64).reshape(3), self.origin, self.seconds, self.periodic)


def travel_of(body_com: np.ndarray, seconds: np.ndarray, periodic: bool, drifting: bool = True) -> Travel:
    """The travel path of a body COM path (F, 3), given whether the clip loops in its co-moving
    frame and whether it needed the drift removed to loop (co_moving_loop): a loop that closes in
    place has no travel, a drifting loop its mean velocity, a clip that does not loop the
    least-squares line through its body COM."""
    x = np.asarray(body_com, dtype=np.float64)
    t = np.asarray(seconds, dtype=np.float64)
    if periodic:
        v = loop_velocity(x, t) if drifting else np.zeros(3)
    else:
        v = line_velocity(x, t)
    if periodic:
        origin = (x - (t - t[0])[:, None] * v[None, :]).mean(axis=0)
    else:
        origin = x.mean(axis=0) - (t.mean() - t[0]) * v
    return Travel(v, origin, t, bool(periodic))


class Loop(NamedTuple):
    """Whether a clip loops (co_moving_loop): loops in its co-moving frame, drifting when only
    once its steady drift is removed, and that drift, velocity (3,) in units/s (zeros unless
    drifting)."""

    loops: bool
    drifting: bool
    velocity: np.ndarray


def loop_of(points: np.ndarray, seconds: np.ndarray, tol: float = 2.0) -> Loop:
    """Whether an animation loops in its co-moving frame, whether it only does so once a steady
    drift (the vertex centroid's loop_velocity) is removed, and the drift.

    points: (F, V, 3), float32 or float64, read once a block of frames at a time (StepMoments;
    the drifting measures follow from the same pass). A travelling gallop does not close (its
    last frame is a stride ahead of the first), but with the steady drift removed it does.
    """
    p = np.asarray(points)
    zero = np.zeros(3)
    if p.shape[0] < 3:
        return Loop(False, False, zero)
    m = step_moments(p)
    if _looping(m.steps(), m.closing(), tol):
        return Loop(True, False, zero)
    v = loop_velocity(m.centroid, seconds)
    shift = (np.asarray(seconds, np.float64) - seconds[0])[:, None] * v[None, :]          # (F, 3)
    if not _looping(m.steps(shift), m.closing(shift), tol):
        return Loop(False, False, zero)
    # the drift makes the centroid's seam smooth by construction, so also ask the seam to be as
    # smooth as the clip: the first and last steps differ like two consecutive steps do (a
    # ballistic arc, whose velocity at the end is not its velocity at the start, fails here)
    first_step = _moved(p, shift, 1, 2) - _moved(p, shift, 0, 1)
    last_step = _moved(p, shift, p.shape[0] - 1, p.shape[0]) - _moved(p, shift, p.shape[0] - 2, p.shape[0] - 1)
    seam = float(np.sqrt(((last_step - first_step) ** 2).sum(axis=-1).mean()))
    loops = seam <= 2.0 * tol * max(float(np.median(m.second(shift))), 1e-300)
    return Loop(loops, loops, v if loops else zero)


def co_moving_loop(points: np.ndarray, seconds: np.ndarray, tol: float = 2.0) -> tuple[bool, bool]:
    """(loops, drifting) of loop_of."""
    loop = loop_of(points, seconds, tol)
    return loop.loops, loop.drifting


#: frames per block of the step measures (bounded temporaries on long, dense clips)
STEP_BLOCK_ELEMENTS = 1 << 20


def _moved(p: np.ndarray, shift, lo: int, hi: int) -> np.ndarray:
    """Frames lo:hi as float64, less the drift shift (F, 3) when given."""
    out = np.asarray(p[lo:hi], dtype=np.float64)
    return out if shift is None else out - shift[lo:hi, None, :]


@dataclass(frozen=True)
class StepMoments:
    """A clip's frame steps summed over its vertices in one pass, enough to give their RMS with
    any per-frame shift s (F, 3) removed from the frames: the step d_f = x_{f+1} − x_f has
    mean |d_f − Δs_f|² = mean |d_f|² − 2 Δs_f · mean d_f + |Δs_f|², and mean d_f is the
    centroids' step (likewise the second difference and the closing step).

    centroid: (F, 3) the mean vertex position of each frame
    step_sq: (F − 1,) mean over vertices of |x_{f+1} − x_f|²
    second_sq: (F − 2,) mean of |x_{f+2} − 2 x_{f+1} + x_f|²
    closing_sq: mean of |x_0 − x_{F−1}|²
    """

    centroid: np.ndarray
    step_sq: np.ndarray
    second_sq: np.ndarray
    closing_sq: float

    @staticmethod
    def _rms(sq, mean, shift):
        if shift is None:
            return np.sqrt(sq)
        return np.sqrt(np.maximum(sq - 2.0 * (shift * mean).sum(axis=-1) + (shift ** 2).sum(axis=-1), 0.0))

    def steps(self, shift=None) -> np.ndarray:
        """RMS vertex displacement of each step f -> f+1 (F − 1,), less the shift's step."""
        c = self.centroid
        return self._rms(self.step_sq, c[1:] - c[:-1], None if shift is None else shift[1:] - shift[:-1])

    def second(self, shift=None) -> np.ndarray:
        """RMS second difference over vertices (F − 2,), less the shift's."""
        c = self.centroid
        return self._rms(self.second_sq, c[2:] - 2 * c[1:-1] + c[:-2],
                         None if shift is None else shift[2:] - 2 * shift[1:-1] + shift[:-2])

    def closing(self, shift=None) -> float:
        """RMS of the closing step last -> first, less the shift's."""
        c = self.centroid
        return float(self._rms(self.closing_sq, c[0] - c[-1], None if shift is None else shift[0] - shift[-1]))


def step_moments(points: np.ndarray) -> StepMoments:
    """StepMoments of points (F, V, 3), float32 or float64: each frame is read once, as float64,
    in blocks of frames into buffers made once, so no temporary is the size of the clip."""
    p = np.asarray(points)
    n, count = p.shape[0], max(p.shape[1], 1)
    centroid = np.empty((n, 3))
    step_sq, second_sq = np.empty(max(n - 1, 0)), np.empty(max(n - 2, 0))
    step = max(1, STEP_BLOCK_ELEMENTS // (3 * count))
    b = np.empty((min(step + 2, n),) + p.shape[1:])                 # a block and the two frames after
    d = np.empty((max(b.shape[0] - 1, 0),) + p.shape[1:])
    s = np.empty((max(b.shape[0] - 2, 0),) + p.shape[1:])
    for lo in range(0, n, step):
        hi = min(lo + step, n)
        m = min(hi + 2, n) - lo
        np.copyto(b[:m], p[lo:lo + m])
        centroid[lo:hi] = b[:hi - lo].sum(axis=1) / count
        np.subtract(b[1:m], b[:m - 1], out=d[:m - 1])
        k = min(hi, n - 1) - lo
        step_sq[lo:lo + k] = np.einsum("fvk,fvk->f", d[:k], d[:k]) / count
        k = min(hi, n - 2) - lo
        if k > 0:
            np.subtract(d[1:k + 1], d[:k], out=s[:k])
            second_sq[lo:lo + k] = np.einsum("fvk,fvk->f", s[:k], s[:k]) / count
    if not n:
        return StepMoments(centroid, step_sq, second_sq, 0.0)
    closing = _moved(p, None, 0, 1) - _moved(p, None, n - 1, n)
    return StepMoments(centroid, step_sq, second_sq, float(np.einsum("fvk,fvk->", closing, closing)) / count)


def frame_steps(points: np.ndarray, shift=None) -> tuple[np.ndarray, float]:
    """RMS vertex displacement of each step frame f -> f+1 (F-1,), and of the closing step last -> first.

    points: (F, V, 3); shift: (F, 3) removed from each frame first (a drift), or None. One pass
    over the frames in blocks (step_moments), so no temporary is the size of the clip.
    """
    m = step_moments(points)
    return m.steps(shift), m.closing(shift)


def _looping(steps: np.ndarray, closing: float, tol: float) -> bool:
    typical = float(np.median(steps))
    if typical <= 0.0:
        return bool(closing <= 0.0) or bool(closing <= tol * float(steps.max()))
    return bool(closing <= tol * typical)


def is_looping(points: np.ndarray, tol: float = 2.0) -> bool:
    """True when the animation loops: the step from the last frame back to the first is a normal step.

    points: (F, V, 3). The closing step (RMS over vertices of |x_0 - x_{F-1}|) is compared
    with the typical (median) frame-to-frame step: looping iff closing <= tol * median step.
    (The shared horse_gallop: 48 frames = two copies of a 24-frame cycle; its closing step is about
    1.7 median steps.) Fewer than 3 frames never loop; a motionless animation loops.
    """
    p = np.asarray(points)
    if p.shape[0] < 3:
        return False
    return _looping(*frame_steps(p), tol)


@dataclass(frozen=True)
class ComCurves:
    """Centre-of-mass trajectories of the segments and the body, with B-spline derivatives.

    com, velocity, acceleration, momentum: (F, S, 3) in m, m/s, m/s², kg·m/s
    body_com, body_velocity, body_acceleration, body_momentum: (F, 3), same units
    masses: (S,) kg; seconds: (F,) s; periodic: whether the splines were periodic
    method: how the COMs were measured (a COM_METHODS entry, or "given")
    closure: (F, 3) m, the per-frame shift the voxel rule adds to every segment so that the
        mass-weighted mean equals the solid's COM (usd_retarget.com); None for other methods
    travel: the body's travel path (Travel, m/s); a loop that drifts is differentiated in its
        co-moving frame (spline of x − travel, plus the travel velocity)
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
    travel: Travel | None = None

    @property
    def speed(self) -> np.ndarray:
        """Segment COM speeds (F, S), m/s."""
        return np.linalg.norm(self.velocity, axis=-1)

    @property
    def body_speed(self) -> np.ndarray:
        """Body COM speed (F,), m/s."""
        return np.linalg.norm(self.body_velocity, axis=-1)


def derivatives(x: np.ndarray, seconds: np.ndarray, periodic: bool,
                travel: Travel | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Velocity and acceleration at the frames of the cubic B-spline through x (F, ...); with a
    travel, of the periodic spline through x − travel (the co-moving frame), plus its velocity."""
    x = np.asarray(x, dtype=np.float64)
    if travel is not None and periodic and np.any(travel.velocity != 0):
        shift = travel.offset().reshape((x.shape[0],) + (1,) * (x.ndim - 2) + (3,))
        v, a = derivatives(x - shift, seconds, True)
        return v + travel.velocity, a
    basis = SplineBasis.of(seconds, periodic)
    c = basis.coefficients(x).reshape(x.shape[0], -1)
    return (np.asarray(basis.B1 @ c).reshape(x.shape), np.asarray(basis.B2 @ c).reshape(x.shape))


def curves_from_com(com: np.ndarray, masses: np.ndarray, seconds: np.ndarray, periodic: bool,
                    method: str = "given", closure: np.ndarray | None = None,
                    drifting: bool = False) -> ComCurves:
    """ComCurves from given segment COM positions com (F, S, 3) m and masses (S,) kg.

    drifting: the clip loops only in its co-moving frame (co_moving_loop): velocities are taken
    there. The travel is travel_of the body COM either way."""
    com = np.asarray(com, dtype=np.float64)
    m = np.asarray(masses, dtype=np.float64).reshape(-1)
    t = np.asarray(seconds, dtype=np.float64).reshape(-1)
    if com.ndim != 3 or com.shape[0] != t.size or com.shape[1] != m.size or com.shape[2] != 3:
        raise ValueError(f"com {com.shape} does not match seconds {t.shape} and masses {m.shape}")
    total = float(m.sum())
    w = m / total if total > 0 else np.full(m.size, 1.0 / max(m.size, 1))
    body = np.einsum("s,fsi->fi", w, com)
    travel = travel_of(body, t, bool(periodic), drifting)
    vel, acc = derivatives(com, t, bool(periodic), travel)
    body_v = np.einsum("s,fsi->fi", w, vel)          # the spline is linear: same as D @ body
    body_a = np.einsum("s,fsi->fi", w, acc)
    momentum = m[None, :, None] * vel
    return ComCurves(com=com, velocity=vel, acceleration=acc, momentum=momentum, body_com=body,
                     body_velocity=body_v, body_acceleration=body_a,
                     body_momentum=momentum.sum(axis=1), masses=m, seconds=t,
                     periodic=bool(periodic), method=method, closure=closure, travel=travel)


def com_curves(points: np.ndarray, triangles: np.ndarray, triangle_labels: np.ndarray, mass_model,
               seconds: np.ndarray, periodic: bool | None = None, loop_tol: float = 2.0,
               reference: np.ndarray | None = None, method: str = DEFAULT_COM_METHOD,
               cubes=None) -> ComCurves:
    """Segment and body COM curves, velocities, accelerations and linear momenta.

    points: (F, V, 3) float32 or float64 metres (read a block of frames at a time in float64);
    triangles: (T, 3) int (or a Topology); triangle_labels: (T,) int; mass_model: a mass.MassModel from the first frame (its masses,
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
    (SplineBasis). periodic None -> co_moving_loop(points, seconds, loop_tol): a travelling cycle
    loops once its drift is removed, and is then differentiated in its co-moving frame.
    """
    p = np.asarray(points)                                   # float32 or float64, never copied whole
    if p.ndim != 3 or p.shape[2] != 3:
        raise ValueError(f"points must have shape (F, V, 3), got {p.shape}")
    if method not in COM_METHODS:
        raise ValueError(f"com_curves: unknown method {method!r}; choose one of {COM_METHODS}")
    tri = getattr(triangles, "triangles", triangles)
    tri = np.asarray(tri, dtype=np.int64)
    masses = np.asarray(mass_model.masses, dtype=np.float64)
    drifting = False
    if periodic is None:
        periodic, drifting = co_moving_loop(p, seconds, loop_tol)
    elif periodic:
        drifting = not is_looping(p, loop_tol)
    if method in ("carried", "voxel"):
        from ..geometry.com import (
            body_triangles,
            carried_cubes,
            carried_segment_coms,
            volume_coms,
            voxel_segment_coms,
        )
        from ..geometry.rigid import vertex_labels_from_triangles

        closed = body_triangles(tri, mass_model.exact, p.shape[1])
        if method == "voxel":
            seg_com, _ = voxel_segment_coms(p, tri, triangle_labels, masses.size, mass_model.voxel_size, closed)
        else:
            if cubes is None:
                ref = np.asarray(p[0] if reference is None else reference, dtype=np.float64)
                cubes = carried_cubes(mass_model, ref, vertex_labels_from_triangles(tri, triangle_labels, p.shape[1]))
            seg_com = carried_segment_coms(p, cubes)
        measured = volume_coms(p, seg_com, masses, closed)
        return curves_from_com(measured.com, masses, seconds, bool(periodic), method, measured.closure, drifting)
    from ..geometry.rigid import fit_groups, vertex_labels_from_triangles

    coms0 = np.asarray(mass_model.coms, dtype=np.float64)
    groups = masses.size
    vlab = vertex_labels_from_triangles(tri, triangle_labels, p.shape[1])
    ref = np.asarray(p[0] if reference is None else reference, dtype=np.float64)
    fits = fit_groups(ref, p, vlab, groups=groups, residuals=False)
    com = fits.transform_points(coms0)                            # (F, S, 3)
    empty = np.bincount(vlab, minlength=groups) == 0
    if np.any(empty):                                             # no vertex: keep it still
        com[:, empty] = coms0[empty]
    return curves_from_com(com, masses, seconds, bool(periodic), method, drifting=drifting)

"""Loops and travel: whether a clip loops (in place or drifting), its travel velocity and path."""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from .splines import _period_step


__all__ = ["Travel", "travel_of", "co_moving_loop", "loop_of", "Loop", "loop_velocity", "line_velocity",
           "is_looping", "frame_steps", "step_moments", "StepMoments"]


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

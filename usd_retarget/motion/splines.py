"""Cubic B-spline bases over a clip's frame times: positions, velocities and accelerations as banded operators (periodic or not)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.interpolate import BSpline, make_interp_spline
from scipy.sparse.linalg import splu


__all__ = ["SplineBasis", "velocity_operator"]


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

    def next_frames(self) -> np.ndarray:
        """Each frame's next (F,): the one after it, wrapping for a periodic spline (its last frame is
        followed by its first); the last frame of one that does not loop is its own."""
        t = np.arange(self.frames)
        return (t + 1) % max(self.frames, 1) if self.periodic else np.minimum(t + 1, max(self.frames - 1, 0))

    def step_seconds(self) -> np.ndarray:
        """(F,) s from each frame to its next (next_frames): across a periodic seam the loop's closing
        step (_period_step), 0 at the end of a spline that does not loop."""
        nxt = self.next_frames()
        step = self.seconds[nxt] - self.seconds
        if self.periodic and self.frames > 1:
            step[-1] = _period_step(self.seconds)
        return step

    def between(self) -> sp.csr_matrix:
        """(steps, coef) CSR E: per step from a frame to its next (next_frames; the loop's closing
        step for a periodic spline, none after the last frame of one that does not loop), the
        spline's mean velocity over the step less the mean of its velocities at the two frames,
        (x(t+1) − x(t)) / Δt − (v(t) + v(t+1)) / 2, on the control points.

        It is what the frames' velocities do not see: about h²/12 of the jerk for a smooth curve, and
        the whole motion of an alternation from frame to frame (an interpolating spline's velocity at
        the frames is zero there: B1's symbol vanishes at the Nyquist frequency)."""
        cached = self.__dict__.get("_between")
        if cached is None:
            nxt = self.next_frames()
            dt = self.step_seconds()
            keep = np.flatnonzero(dt > 0)
            rate = sp.diags(1.0 / dt[keep])
            cached = (rate @ (self.B[nxt[keep]] - self.B[keep])
                      - 0.5 * (self.B1[keep] + self.B1[nxt[keep]])).tocsr()
            cached.eliminate_zeros()
            object.__setattr__(self, "_between", cached)
        return cached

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

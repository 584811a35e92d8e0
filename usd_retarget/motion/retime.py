"""Froude retiming: a bigger or smaller body moves at its own dynamically similar cadence.

Geometrically similar animals moving in a dynamically similar way keep the Froude number
v²/(g L) (Alexander & Jayes 1983): speeds scale with √L and times with √(L/g). With
``--retime froude`` a target of length L_t retimes a source of length L_s by

    k = √(L_t / L_s):     t' = t₀ + k (t − t₀)

(t₀ the clip's first time: the clip starts where it did and lasts k times as long). Lengths
scale by L_t/L_s, so at the retimed times the goals are

- linear momentum:  P_goal(t') = M_t · V_s(t) · k   (V_s the source's COM velocity at t);
- angular momentum: L_goal(t') = L_s(t) · (M_t/M_s) · k³   (L ∝ M L^1.5 g^0.5);
- travel speed:     k times the source's.

A run measures everything on the retimed timeline (both bodies' frame times mapped by k), so on
it the source's velocities are V_s/k and its angular momentum L_s/k: the goals are those times
k² (`velocity_factor`) and (M_t/M_s) k⁴ (`angular_factor`). `--retime none` (the default) is the
paper's rule: k = 1, the target plays the source's timing frame for frame.

**The length L.** A body's length is its height along the stage's up axis, averaged over the
clip's frames (geometry.mesh.body_height_m, the height the run's travel rule and the ground's
tolerance already use): a property of the body as it moves, the same for a transfer and for the
run on it, and defined for every mesh (a skeleton's hip height needs a skeleton). For bodies of
one build it is proportional to the hip height, and k depends only on the ratio.
``--froude-length SOURCE TARGET`` gives both lengths in metres instead.

**Froude numbers.** A travelling clip's is v²/(g L), v its body COM's travel speed; a clip in place
(its travel under 0.1 √(g L)) has no speed to use, so its figure is the stride frequency
f √(L/g), f = 1 / the period of its body COM height (`stride_period`). Both are unchanged by a
Froude retiming of a geometrically similar body.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

#: --retime: the paper's timing (none) or the Froude number's (froude)
RETIME_MODES = ("none", "froude")
#: standard gravity, m/s²
GRAVITY = 9.80665
#: stride_period: a peak of the autocorrelation this close to the highest is as good as it
PEAK_SHARE = 0.9
#: a clip travels when its speed is at least this share of √(g L)
TRAVELLING = 0.1


@dataclass(frozen=True)
class Retime:
    """A clip's retiming: t' = start + k (t − start), in time codes (start_code) and seconds
    (start_seconds). k = 1 (mode none) changes nothing."""

    mode: str = "none"
    length_source: float | None = None       # m
    length_target: float | None = None       # m
    k: float = 1.0
    start_code: float = 0.0
    start_seconds: float = 0.0
    here: bool = False                       # a run that retimes its target itself (not a transfer)

    @property
    def active(self) -> bool:
        return self.mode != "none"

    @property
    def velocity_factor(self) -> float:
        """The linear goal's factor on the retimed source's velocities: k²."""
        return self.k ** 2

    @property
    def angular_factor(self) -> float:
        """The angular goal's factor on the retimed source's L, before the mass ratio: k⁴."""
        return self.k ** 4

    def codes(self, time_codes) -> np.ndarray:
        """Time codes on the retimed timeline (the same values, unrounded, at mode none)."""
        c = np.asarray(time_codes, dtype=np.float64)
        return c if not self.active else self.start_code + self.k * (c - self.start_code)

    def seconds(self, seconds) -> np.ndarray:
        s = np.asarray(seconds, dtype=np.float64)
        return s if not self.active else self.start_seconds + self.k * (s - self.start_seconds)

    def animation(self, anim):
        """The MeshAnimation on the retimed timeline (its frames unchanged; anim itself at k = 1)."""
        if not self.active:
            return anim
        return dataclasses.replace(anim, time_codes=self.codes(anim.time_codes), seconds=self.seconds(anim.seconds))

    def layer_offset(self):
        """The Sdf.LayerOffset that plays a layer authored on the old timeline on the new one:
        USD maps a sublayer's or reference's time t to offset + scale · t."""
        from pxr import Sdf

        return Sdf.LayerOffset(self.start_code * (1.0 - self.k), self.k)

    def block(self) -> dict:
        """The report's and the layer's `retime` block (Froude numbers added by the run)."""
        return {"mode": self.mode, "length_source": self.length_source, "length_target": self.length_target,
                "k": self.k, "units": "m"}


def check_retime(mode: str, lengths=None) -> None:
    """Refuse (OptionError) an unknown mode, or lengths without --retime froude."""
    from ..errors import OptionError

    if mode not in RETIME_MODES:
        raise OptionError(f"--retime must be one of {', '.join(RETIME_MODES)}, got {mode!r}")
    if mode == "none" and lengths:
        raise OptionError("--froude-length needs --retime froude")


def retime_of(mode: str, source, target, lengths=None) -> Retime:
    """The Retime of a target (MeshAnimation, on the source's timeline, or None with lengths)
    against its source (MeshAnimation: the timeline's start).

    mode: RETIME_MODES; lengths: (L_source, L_target) m, else each body's height (module
    docstring). Mode none gives k = 1 and no lengths."""
    from ..errors import OptionError
    from ..geometry.mesh import body_height_m

    check_retime(mode, lengths)
    start = (float(source.time_codes[0]), float(source.seconds[0]))
    if mode == "none":
        return Retime(start_code=start[0], start_seconds=start[1])
    ls, lt = (float(v) for v in lengths) if lengths else (body_height_m(source), body_height_m(target))
    if not (np.isfinite(ls) and np.isfinite(lt) and ls > 0 and lt > 0):
        raise OptionError(f"--retime froude needs both body lengths above 0, got {ls:g} and {lt:g} m "
                          "(give --froude-length SOURCE TARGET)")
    return Retime(mode, ls, lt, float(np.sqrt(lt / ls)), *start)


def stride_period(height: np.ndarray, seconds: np.ndarray, periodic: bool) -> float | None:
    """The period (s) of a body COM height curve (F,): the lag of its autocorrelation's highest
    peak once the curve has decorrelated (after the first lag where it goes below 0) and up to
    half the clip (the first peak within PEAK_SHARE of the highest: a period, not a multiple of
    it; a lower peak between, a gallop's half-stride bounce, is not one), refined by a parabola through the peak and its neighbours. Circular when the
    clip loops; a looping clip with no such peak is one period long. None otherwise (too short,
    flat, or no peak)."""
    h = np.asarray(height, dtype=np.float64)
    h = h - h.mean()
    f = h.size
    dt = float(np.median(np.diff(np.asarray(seconds, dtype=np.float64)))) if f > 1 else 0.0
    if f < 6 or not np.any(h):
        return None
    if periodic:
        spec = np.fft.rfft(h)
        ac = np.fft.irfft(spec * np.conj(spec), n=f)
    else:
        ac = np.correlate(h, h, mode="full")[f - 1:] / (f - np.arange(f))
    below = np.flatnonzero(ac[: f // 2 + 1] < 0)
    lags = np.arange(below[0], f // 2 + 1) if below.size else np.zeros(0, np.int64)
    lags = lags[(lags >= 1) & (lags + 1 < f)]
    peaks = lags[(ac[lags] >= ac[lags - 1]) & (ac[lags] >= ac[lags + 1]) & (ac[lags] > 0)]
    if not peaks.size:
        return f * dt if periodic else None
    i = int(peaks[np.flatnonzero(ac[peaks] >= PEAK_SHARE * ac[peaks].max())[0]])    # not a multiple of it
    a, b, c = ac[i - 1], ac[i], ac[i + 1]
    den = a - 2 * b + c
    shift = 0.5 * (a - c) / den if den < 0 else 0.0
    return float((i + shift) * dt)


def froude_numbers(body_com_m: np.ndarray, seconds: np.ndarray, up: int, length_m: float, travel_speed: float,
                   periodic: bool) -> dict:
    """A clip's Froude figures (module docstring): {"kind": "speed" | "stride", "froude": the one
    that applies, "speed_froude": v²/(gL), "stride_froude": f √(L/g) (None without a period),
    "speed_m_s", "stride_period_s"}."""
    v = float(travel_speed)
    period = stride_period(np.asarray(body_com_m)[:, up], seconds, periodic)
    stride = None if period is None else float(np.sqrt(length_m / GRAVITY) / period)
    speed = v * v / (GRAVITY * length_m)
    kind = "speed" if v >= TRAVELLING * np.sqrt(GRAVITY * length_m) else "stride"
    return {"kind": kind, "froude": speed if kind == "speed" else stride, "speed_froude": speed,
            "stride_froude": stride, "speed_m_s": v, "stride_period_s": period}

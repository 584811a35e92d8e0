"""A walk on planted feet: the sample quadruped travelling at constant speed, each foot's sole
exactly still on the ground through its stance, by two-link inverse kinematics of each leg.

The known-contact clip (issue 25): where the gallop's feet are driven by joint angles (and slide
like any keyframed gait), here the feet are placed first and the legs follow. Per leg, in a
stride of CYCLE_FRAMES frames with phase offset WALK_PHASE (a lateral-sequence walk: left hind,
left fore, right hind, right fore), the foot is in stance for DUTY of the stride: its tip (the
lower leg's capsule end, whose sphere of radius rb touches y = 0) stays at one point, SPEED · DUTY
· stride long behind the hip at lift-off as it was ahead of it at touch-down. In the swing it moves
to the next footfall along a smoothstep, raised by LIFT · sin(π w). The body travels at SPEED
along +Z, lowered by CROUCH so the legs are bent, without pitch or sway (the legs stay in their
sagittal planes); neck, head and tail nod as in the gallop. Each leg's two angles about +X are
the exact solution for its foot target (law of cosines, the knee bent toward positive angles like
the gallop's fold).
"""

from __future__ import annotations

import numpy as np

from .body import BONES, Character
from .gallop import CYCLE_FRAMES, FPS, _rotation, forward_kinematics, gallop_angles

__all__ = ["SPEED", "DUTY", "LIFT", "CROUCH", "WALK_PHASE", "foot_targets", "walk_matrices"]

SPEED = 0.5        # m/s along +Z
DUTY = 0.6         # share of a stride each foot is on the ground
LIFT = 0.06        # m: the swing's height
CROUCH = 0.05      # m: how much lower than the bind pose the body walks
WALK_PHASE = {"hind_left": 0.0, "front_left": 0.25, "hind_right": 0.5, "front_right": 0.75}


def _angle(v: np.ndarray) -> np.ndarray:
    """The angle of (…, 2) vectors (y, z) in the plane _rotation(0, ·) turns: atan2(z, y)."""
    return np.arctan2(v[..., 1], v[..., 0])


def _turn(v: np.ndarray, a: np.ndarray) -> np.ndarray:
    """(…, 2) vectors (y, z) turned by angles a (…): y' = c y − s z, z' = s y + c z."""
    c, s = np.cos(a), np.sin(a)
    return np.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], axis=-1)


def foot_targets(character: Character, time_codes: np.ndarray) -> dict:
    """World foot-tip targets per leg: {leg: ((f, 3) position m, (f,) bool in stance)}."""
    seconds = (np.asarray(time_codes, np.float64) - 1.0) / FPS
    stride = CYCLE_FRAMES / FPS
    step = SPEED * DUTY * stride                               # how far the hip passes a planted foot
    out = {}
    for leg, phase in WALK_PHASE.items():
        tip = np.asarray(_lower_capsule(character, leg).b, np.float64)
        hip = np.asarray(character.pivots[f"leg_{leg}_upper"], np.float64)
        u = (seconds / stride + phase) % 1.0
        start = seconds - u * stride                           # this stride's touch-down time
        stance = u < DUTY
        planted = hip[2] + SPEED * start + step / 2            # the footfall of this stride
        w = np.clip((u - DUTY) / (1.0 - DUTY), 0.0, 1.0)
        smooth = w * w * (3.0 - 2.0 * w)
        z = np.where(stance, planted, planted + SPEED * stride * smooth)   # on to the next footfall
        y = tip[1] + np.where(stance, 0.0, LIFT * np.sin(np.pi * w))
        out[leg] = (np.stack([np.full_like(z, tip[0]), y, z], axis=1), stance)
    return out


def _lower_capsule(character: Character, leg: str):
    return next(c for c in character.capsules if c.bone == f"leg_{leg}_lower")


def walk_matrices(character: Character, time_codes: np.ndarray) -> np.ndarray:
    """World transforms of the bones per frame for the walk: (f, 12, 4, 4), column vectors."""
    time_codes = np.asarray(time_codes, np.float64)
    n = len(time_codes)
    seconds = (time_codes - 1.0) / FPS
    nod = gallop_angles(time_codes)
    angles = {bone: 0.5 * nod[bone] for bone in ("neck", "head", "tail")}
    travel = np.stack([np.zeros(n), np.full(n, -CROUCH), SPEED * seconds], axis=1)   # the body's translation
    for leg, (target, _) in foot_targets(character, time_codes).items():
        hip = np.asarray(character.pivots[f"leg_{leg}_upper"], np.float64)
        knee = np.asarray(character.pivots[f"leg_{leg}_lower"], np.float64)
        tip = np.asarray(_lower_capsule(character, leg).b, np.float64)
        u1, u2 = (knee - hip)[1:], (tip - knee)[1:]
        d = target[:, 1:] - (hip + travel)[:, 1:]                                   # (f, 2): hip to target
        l1, l2, r = np.linalg.norm(u1), np.linalg.norm(u2), np.linalg.norm(d, axis=1)
        if np.any(r > l1 + l2) or np.any(r < abs(l1 - l2)):
            raise RuntimeError(f"{character.name}: the walk's {leg} foot target is out of the leg's reach")
        cos = np.clip((r ** 2 - l1 ** 2 - l2 ** 2) / (2.0 * l1 * l2), -1.0, 1.0)
        lower = np.arccos(cos) - (_angle(u2) - _angle(u1))
        reach = u1[None] + _turn(np.broadcast_to(u2, (n, 2)), lower)
        angles[f"leg_{leg}_upper"] = _angle(d) - _angle(reach)
        angles[f"leg_{leg}_lower"] = lower
    return forward_kinematics(character, {bone: _rotation(0, angles.get(bone, np.zeros(n))) for bone in BONES},
                              travel)

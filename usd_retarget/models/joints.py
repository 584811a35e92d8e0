"""Each joint's degrees of freedom, fitted from the motion: a hinge, a universal joint or a ball,
from the spread of its rotation over the clip.

A joint's rotation at each frame is its rotation vector r(t) relative to the first frame, in the
parent's reference axes (articulated.initial_variables' joint part), of the target's motion and
of the matched source segments' (both: the target is the transfer of the source, so each shows
how the joint moves). The rows are centred and their principal axes found (SVD): the shares of
the squared spread along them, e₁ ≥ e₂ ≥ e₃ (summing to 1), say how many axes the joint turns
about. It is a hinge when e₁ ≥ EXPLAINED, a universal joint when e₁ + e₂ ≥ EXPLAINED, else a ball;
`explained` is the share its axes hold (e₁, e₁ + e₂ or 1). A small rotation vector's direction is
its axis, so for the few-tenths-of-a-radian swings of a gait this is the spread of the rotation
axes, weighted by how far the joint turns about each.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["EXPLAINED", "JointFreedom", "joint_freedoms", "KINDS"]

EXPLAINED = 0.9                   # of the squared spread a joint's axes must hold
KINDS = ("hinge", "universal", "ball")


@dataclass(frozen=True)
class JointFreedom:
    """kind: "hinge", "universal" or "ball"; dof 1, 2 or 3; explained: the share of the rotation's
    squared spread about its axes; axes (3, 3): the principal axes as rows (the first `dof` are the
    joint's), in the parent's reference axes; spread (3,) rad: the RMS rotation about each;
    frames: how many rows it was fitted on."""

    kind: str
    dof: int
    explained: float
    axes: np.ndarray
    spread: np.ndarray
    frames: int

    def summary(self) -> dict:
        return {"kind": self.kind, "dof": self.dof, "explained": self.explained,
                "axes": [[float(a) for a in row] for row in self.axes[:self.dof]],
                "spread_rad": [float(s) for s in self.spread], "frames": self.frames}


def joint_freedoms(*rotations: np.ndarray, explained: float = EXPLAINED) -> list:
    """The JointFreedom of each joint from rotation vectors (F_k, J, 3) rad (module docstring),
    the rows of every array given pooled; rows with NaN (a joint with no source partner) are
    left out. A joint that does not turn at all is a hinge about its first axis, explained 1."""
    pooled = np.concatenate([np.asarray(r, np.float64) for r in rotations], axis=0)     # (F, J, 3)
    out = []
    for j in range(pooled.shape[1]):                     # a loop over joints
        x = pooled[:, j]
        x = x[np.isfinite(x).all(axis=1)]
        centred = x - x.mean(axis=0)
        _, s, vt = np.linalg.svd(centred, full_matrices=True)
        s = np.concatenate([s, np.zeros(3 - s.size)])
        total = float((s ** 2).sum())
        share = s ** 2 / total if total > 0 else np.array([1.0, 0.0, 0.0])
        cumulative = np.cumsum(share)
        dof = int(np.searchsorted(cumulative, explained - 1e-12) + 1)
        dof = min(dof, 3)
        out.append(JointFreedom(KINDS[dof - 1], dof, float(cumulative[dof - 1]), vt,
                                s / np.sqrt(max(len(x), 1)), int(len(x))))
    return out

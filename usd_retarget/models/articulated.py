"""The articulated model: joint rotations as the variables, linear and angular momentum as the goal.

The COM model moves free segment COMs. Here the variables are, per frame, the root segment's
rotation vector and translation and every joint's rotation vector relative to the initial pose
(skeleton.forward): segment lengths hold by construction, a segment can only turn about its
joint, and rotation is seen. The variables are the control points c (F, n), n = 6 + 3 J, of the
cubic B-spline through the frames (kinematics.SplineBasis, periodic in the co-moving frame like
the COM curves): q = B c and q̇ = B1 c. A segment's COM velocity and angular velocity are the
exact time derivatives of the articulated motion: ω_root = J_l(r_root) ṙ_root,
ω_c = ω_p + R_p J_l(r_j) ṙ_j and v = u + ω × c for the rigid velocity field (u, ω) of each
segment (motion).

The model measures changes, the mesh measures the rest. The initial target's momenta and angular
momentum are measured on its mesh (the physical-truth rule: com.py's carried COMs, and the solid's
own angular momentum, com.solid_angular_momentum: every bit of the body, bending inside a segment
included); the model adds what the articulated motion changes: p_i(q) = p_i,mesh +
m_i (v_i(q) − v_i(q₀)), L(q) = L_mesh + L_fk(q) − L_fk(q₀). So the start is the mesh's own figures,
and an optimum is a change of the mesh, not of a model of it. (Measured by rigid segments alone,
horse → camel's angular error read 0.90 where the solid's is 1.15, and halving the first lowered the
second by a third.)

J(q) = Σ_t |P_goal − P|² + c Σ_i w_i |p_goal,i − p_i|² + a |L_goal − L|² / H²
       + Σ_i λ_i |c_i − c_i(q₀)|² + Σ_j λ_j ρ_j² |r_j − r_j(q₀)|² + seams (build)
with the COM model's goals, weights and regulariser λ_i (objective.MomentumProblem), a the
angular weight (dimensionless: L / H is kg·m/s for H the target's height), and ρ_j the radius of
gyration of the segment a rotation turns (its spin about its own COM costs like moving it).

The angular goal is the source's angular momentum about its COM, measured on its solid, scaled by
dynamic similarity at unchanged timing: L scales with M·H², so L_goal = L_src (M_t/M_s) (H_t/H_s)².

Joint limits are box bounds on each joint's rotation-vector components, by default the range the
initial target and the matched source segments reach over the clip, widened by
LIMIT_MARGIN_FRACTION of that range and at least LIMIT_MARGIN radians each side (a
--joint-limits file overrides them per joint), together with a bound on each joint's change from
the input. That bound comes from the mesh (edge_sensitivity, joint_change_bounds): a joint that
turns bends the blend band between its segments, most where an edge of the band is short in some
frame, so each joint may change only as far as keeps every edge within MAX_EDGE_CHANGE to first
order, and never beyond MAX_JOINT_CHANGE. They bound the control points, which bounds the curve
at every time. With the target's ground (--contacts), contact points are rows too
(articulated_ground): inequalities g ≤ 0 and a skate term, the slides comparing a frame with its
next, so those rows also depend on q(t + 1) and the Jacobian gets a third block,
blockdiag(H_next)(B[next] ⊗ I). The flight steps and the between term (the COM model's,
models.momentum: the momentum a change hides between frames) also take q̇(t + 1), a fourth.
The solver is a bounded Levenberg–Marquardt with sparse direct solves (solvers.nonlinear, the
"lm" backend, on the problem's program()). Per frame the residuals depend on q(t) and
q̇(t) only, so the Jacobian is blockdiag(H_q)(B ⊗ I) + blockdiag(H_q̇)(B1 ⊗ I) with (F, rows, n)
blocks, banded in frames: H_q̇ is exact (the residuals are linear in q̇), H_q comes from forward
differences taken in every frame at once (frames are independent), one batched evaluation of the
model. scipy's least_squares (trust region reflective, LSMR inner solves) was tried first and
stopped at its evaluation limit far above this solver's J (README).

Back on the mesh, each segment moves rigidly by its change of transform, blended across each
boundary by harmonic weights (skin; deformation.blend_weights), and every frame is translated
so that the solid's COM is the model's body COM (a translation keeps segments rigid).
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from ..motion.splines import SplineBasis
from ..geometry.deformation import skin                          # noqa: F401 (re-exported: __all__)
from .edge_bounds import edge_sensitivity, joint_change_bounds   # noqa: F401 (re-exported: __all__)
from .momentum import BETWEEN_WEIGHT
from .skeleton import (Skeleton, _lift, _log, angular_momentum, motion, pose, rates,  # noqa: F401
                       segment_coms, virtual_seams)                              # (motion: re-exported)

__all__ = ["DEFAULT_ANGULAR_WEIGHT", "LIMIT_MARGIN", "LIMIT_MARGIN_FRACTION", "ArticulatedProblem",
           "ArticulatedResult", "build", "solve", "motion", "initial_variables", "joint_limits",
           "read_joint_limits", "skin", "bone_lengths", "edge_sensitivity",
           "joint_change_bounds"]

DEFAULT_ANGULAR_WEIGHT = 1000.0  # a: |ΔL|² / H² against |ΔP|² (README: the dial)
LIMIT_MARGIN = 0.1               # rad each side of the range the motions reach, at least
LIMIT_MARGIN_FRACTION = 0.25     # of that range, each side
MAX_JOINT_CHANGE = 0.1           # rad: the most a joint's rotation-vector component may move from the input
MAX_EDGE_CHANGE = 0.05           # the skinned mesh's edge change the joint bounds allow, to first order
MAX_STRETCH = 0.025              # build's default: the most a leg's strain may move from the input
SEAM_WEIGHT = 10.0               # of a seam gap's residual (build)
BLEND_WIDTH = 0.06               # of the body height: the half-width of the skinning band (skin)
FD_STEP = 1e-7                   # rad or m: the forward differences of H_q


def initial_variables(skeleton: Skeleton, rotations: np.ndarray, translations: np.ndarray,
                      pivot: np.ndarray, periodic: bool) -> np.ndarray:
    """The variables (F, 6 + 3J) closest to per-segment rigid fits from the reference frame
    (rigid.fit_groups: rotations (F, S, 3, 3), translations (F, S, 3)): the root's rotation and its
    pivot's motion, each joint's relative rotation R_pᵀ R_c, made continuous over frames."""
    root = skeleton.root
    f = rotations.shape[0]
    r_root = _log(rotations[:, root])
    t_root = rotations[:, root] @ pivot + translations[:, root] - pivot
    rel = np.swapaxes(rotations[:, skeleton.joint_parent], -1, -2) @ rotations[:, skeleton.joint_child]
    r = np.concatenate([r_root[:, None], _log(rel)], axis=1)                    # (F, 1 + J, 3)
    r, _ = _lift(r, periodic, np.zeros(r.shape[1:]))
    return np.concatenate([r[:, 0], t_root, r[:, 1:].reshape(f, -1)], axis=1)


def joint_limits(target_q: np.ndarray, source_relative: np.ndarray | None = None, *,
                 margin: float = LIMIT_MARGIN, fraction: float = LIMIT_MARGIN_FRACTION):
    """Default joint limits (lower, upper), each (J, 3) rad: per rotation-vector component, the
    range the initial target's joints (target_q (F, 6 + 3J)) and the matched source segments'
    relative rotations (source_relative (F, J, 3), rotation vectors; NaN for a joint whose segments
    have no source partner) reach, widened each side by max(margin, fraction × range)."""
    f = target_q.shape[0]
    r = target_q[:, 6:].reshape(f, -1, 3)
    if source_relative is not None:
        r = np.concatenate([r, source_relative], axis=0)
    lo, hi = np.nanmin(r, axis=0), np.nanmax(r, axis=0)          # the target's frames are never NaN
    pad = np.maximum(margin, fraction * (hi - lo))
    return lo - pad, hi + pad


def read_joint_limits(path: str, names, lower: np.ndarray, upper: np.ndarray):
    """--joint-limits: a JSON object {joint name: {"lower": [x, y, z], "upper": [x, y, z]}} in rad
    (rotation-vector components relative to the initial pose, in the parent's reference axes);
    the joints it names take those limits, the rest keep theirs. Raises OptionError (naming the
    file) on unreadable JSON, a joint that does not exist or a lower limit above its upper."""
    from ..errors import OptionError

    try:
        with open(path) as fh:
            given = json.load(fh)
    except (OSError, ValueError) as exc:
        raise OptionError(f"cannot read joint limits: {exc}", path) from None
    if not isinstance(given, dict):
        raise OptionError("joint limits must be a JSON object of joint names", path)
    lower, upper = lower.copy(), upper.copy()
    index = {n: i for i, n in enumerate(names)}
    for name, lim in given.items():
        if name not in index:
            raise OptionError(f"no joint {name!r} (joints: {', '.join(names)})", path)
        try:
            lo = np.asarray(lim.get("lower", lower[index[name]]), dtype=np.float64).reshape(3)
            hi = np.asarray(lim.get("upper", upper[index[name]]), dtype=np.float64).reshape(3)
        except (AttributeError, TypeError, ValueError):
            raise OptionError(f"joint {name!r}: lower and upper must be three numbers (rad)", path) from None
        if np.any(lo > hi):
            raise OptionError(f"joint {name!r} has a lower limit above its upper", path)
        lower[index[name]], upper[index[name]] = lo, hi
    return lower, upper


def bone_lengths(skeleton: Skeleton, rotations: np.ndarray, translations: np.ndarray,
                 reference_coms: np.ndarray) -> np.ndarray:
    """(F, J) distance from each joint to its child segment's COM (the bones forward keeps)."""
    from .skeleton import joint_positions

    com = segment_coms(rotations, translations, reference_coms)
    return np.linalg.norm(com[:, skeleton.joint_child] - joint_positions(skeleton, rotations, translations),
                          axis=-1)


@dataclass(frozen=True)
class ArticulatedProblem:
    """One articulated problem (module docstring); make it with :func:`build`.

    skeleton; pivot (3,) m; reference_coms (S, 3) m (frame 0, about the travel path);
    basis: the spline of the frames; q0 (F, n) initial variables; lower, upper (F, n) bounds
    (the joint limits; ±inf for the root); masses (S,) kg; inertia (S, 3, 3) kg·m² (frame 0 axes);
    p_goal (F, S, 3), P_goal (F, 3) kg·m/s and L_goal (F, 3) kg·m²/s; p_mesh (F, S, 3) and
    L_mesh (F, 3): the initial target's own, measured on its mesh; segment_scale (S,) sqrt(c w_i);
    height m; angular_weight a; regulariser (S,) λ_i kg²/s²; gyration (1 + J,) ρ m of the root and
    each joint's child; lift (3,) m: the constant the start is lifted by (build: the contacts'
    lift along up, which costs no momentum), in q0's root translation; the result's COM change
    (solve) counts it, since the change is measured from the input.
    """

    skeleton: Skeleton
    pivot: np.ndarray
    reference_coms: np.ndarray
    basis: SplineBasis
    q0: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    masses: np.ndarray
    inertia: np.ndarray
    p_goal: np.ndarray
    P_goal: np.ndarray
    L_goal: np.ndarray
    p_mesh: np.ndarray
    L_mesh: np.ndarray
    segment_scale: np.ndarray
    height: float
    angular_weight: float
    regulariser: np.ndarray
    gyration: np.ndarray
    seams: tuple = (np.zeros((0, 2), np.int64), np.zeros((0, 4, 4)))
    joint_lower: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    joint_upper: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    seam_scale: np.ndarray = field(default_factory=lambda: np.zeros(0))
    contacts: object = None               # articulated_ground.Contacts, bound to the start (or None)
    axes: tuple | None = None             # per joint (3, d) its free axes (joints.JointFreedom); None: all 3
    flight: np.ndarray | None = None      # (F,) bool: steps t -> next in flight (the ballistic term), or None
    ballistic_weight: float = 0.0
    gravity: np.ndarray = field(default_factory=lambda: np.zeros(3))   # m/s², the vector
    between_weight: float = 0.0           # β of the between term (build: BETWEEN_WEIGHT); 0 leaves it out
    lift: np.ndarray = field(default_factory=lambda: np.zeros(3))      # m: the start's constant lift (build)
    stretch: object = None                # skeleton.Stretch: the legs whose lengths are variables (or None)
    stretch_scale: np.ndarray = field(default_factory=lambda: np.zeros(0))   # (K,) kg/s: the strains' regulariser
    _start: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def frames(self) -> int:
        return int(self.q0.shape[0])

    @property
    def size(self) -> int:
        return int(self.q0.size)

    @property
    def joint_columns(self) -> slice:
        """The joint rotations' columns of q (after the root's six; the strains follow them)."""
        return slice(6, 6 + 3 * self.skeleton.joint_count)

    def _pose(self, q):
        return pose(self.skeleton, self.pivot, self.reference_coms, q, self.stretch)

    def start(self):
        """The model at q0, cached: its COMs, velocities, angular momentum L_fk, the segments' affine
        maps (rot, trans: the rigid parts with no stretch at the start) (the reference every change
        is measured from)."""
        if "com" not in self._start:
            at = self._pose(self.q0)
            vel, omega = rates(self.skeleton, self.pivot, self.q0, self.basis.derivative(self.q0), at, self.stretch)
            com = at[2]
            self._start.update(com=com, vel=vel, L=angular_momentum(com, vel, at[0], omega, self.masses,
                                                                    self.inertia), rot=at[5], trans=at[6])
        return self._start

    def evaluate(self, q, q_dot, frames=None):
        """Momenta (P (F, 3), p (F, S, 3)), L (F, 3), COMs (F, S, 3) and seam gaps (F, P, 4, 3) m at
        variables q, q̇ (F, n) for the given frame indices (default all; rows of q may repeat
        frames, for the batched differences). A seam gap is how far the two segments of an
        adjacent pair carry one of its virtual boundary points apart, beyond what the input does."""
        st = self._state(q, q_dot, np.arange(self.frames) if frames is None else frames)
        return st["P"], st["p"], st["L"], st["com"], st["gap"]

    def _state(self, q, q_dot, frames, like=None, momenta=True, own=True):
        """What a frame's rows take from its own variables q, q̇ (n, ·) at frame indices `frames`,
        as a dict of (n, …) arrays: its pose (rot, trans, com and the left Jacobians, motion's),
        with `own` its seam gaps (gap) and contact points (pts, low; with contacts), and with
        `momenta` its velocities and momenta (vel, omega, P, p, L). like: a state at the same q,
        whose pose and what follows from it are taken as they are (the q̇ differences: only the
        rates are new). A frame's next is a state too (own=False: only its points)."""
        if like is None:
            st = dict(zip(("rot", "trans", "com", "jl_root", "jl_joint", "lin", "off"), self._pose(q)))
            if own:
                a, b = self.seams[0][:, 0], self.seams[0][:, 1]
                y = self.seams[1]                                               # (P, 4, 4): (point, weight)
                s0 = self.start()
                d_rot = st["lin"] - s0["rot"][frames]
                d_trans = st["off"] - s0["trans"][frames]
                g_rot, g_trans = d_rot[:, a] - d_rot[:, b], d_trans[:, a] - d_trans[:, b]   # (F, P, 3, 3), (F, P, 3)
                st["gap"] = np.einsum("fpij,pcj->fpci", g_rot, y[..., :3]) + g_trans[:, :, None] * y[None, :, :, 3:]
            if self.contacts is not None:
                from . import articulated_ground

                st["pts"] = articulated_ground.positions(self.contacts, st["lin"], st["off"], frames)
                if own:
                    st["low"] = articulated_ground.lowest_positions(self.contacts, st["lin"], st["off"], frames)
        else:
            st = {k: v for k, v in like.items() if k not in ("vel", "omega", "P", "p", "L")}
        if momenta:
            s0 = self.start()
            m = self.masses
            vel, omega = rates(self.skeleton, self.pivot, q, q_dot,
                               tuple(st[k] for k in ("rot", "trans", "com", "jl_root", "jl_joint", "lin", "off")),
                               self.stretch)
            p = self.p_mesh[frames] + m[None, :, None] * (vel - s0["vel"][frames])
            L_fk = angular_momentum(st["com"], vel, st["rot"], omega, m, self.inertia)
            st.update(vel=vel, omega=omega, P=p.sum(axis=1), p=p, L=self.L_mesh[frames] + L_fk - s0["L"][frames])
        return st

    def _next_state(self, q_next, q_dot_next, frames, like=None):
        """The state of each frame's next (_state, own=False): its points for the slides, and its
        momenta where rows compare them (flight, between)."""
        return self._state(q_next, q_dot_next, self.basis.next_frames()[frames], like=like,
                           momenta=self._needs_next_rate, own=False)

    def _rows(self, q, q_dot, frames, q_next=None, q_dot_next=None):
        """Residuals per frame (len(frames), rows): the terms', then the ground's rows
        (articulated_ground.rows), then the ballistic term's (q_next, q_dot_next: the variables and
        their rates at each frame's next, for the slides and the flight steps)."""
        ahead = None if q_next is None else self._next_state(q_next, q_dot if q_dot_next is None else q_dot_next,
                                                              frames)
        return self._combine(q, frames, self._state(q, q_dot, frames), ahead)

    def _combine(self, q, frames, here, ahead):
        """_rows from the states of the frames (here) and of their nexts (ahead; None without rows
        that compare a frame with its next); q: the frames' variables (the rotation regulariser)."""
        nxt = self.basis.next_frames()[frames]
        s0 = self.start()
        f = q.shape[0]
        com = here["com"]
        reg_c = np.sqrt(self.regulariser)[None, :, None] * (com - s0["com"][frames])
        jc = self.joint_columns
        rot_var = np.concatenate([q[:, None, :3], q[:, jc].reshape(f, -1, 3)], axis=1)
        rot0 = np.concatenate([self.q0[frames][:, None, :3], self.q0[frames][:, jc].reshape(f, -1, 3)], axis=1)
        lam_rot = np.sqrt(self.regulariser[np.r_[self.skeleton.root, self.skeleton.joint_child]]) * self.gyration
        reg_r = lam_rot[None, :, None] * (rot_var - rot0)
        if self.stretch is not None:
            reg_r = np.concatenate([reg_r.reshape(f, -1), self.stretch_scale[None] * (q[:, jc.stop:] - self.q0[frames][:, jc.stop:])],
                                   axis=1)
        ground = []
        if self.contacts is not None:
            from . import articulated_ground

            ground = [articulated_ground.rows(self.contacts, here["pts"], None if ahead is None else ahead["pts"],
                                              frames, here["low"])]
        total = self.P_goal[frames] - here["P"]
        angular = np.sqrt(self.angular_weight) / self.height * (self.L_goal[frames] - here["L"])
        if self.flight is not None:
            # in a flight step the body gains gravity's momentum and keeps its angular momentum
            dt = self.basis.step_seconds()[frames][:, None]
            on = np.sqrt(self.ballistic_weight) * self.flight[frames][:, None]
            ground.append(on * (ahead["P"] - here["P"] - float(self.masses.sum()) * self.gravity[None] * dt))
            ground.append(on * np.sqrt(self.angular_weight) / self.height * (ahead["L"] - here["L"]))
        if self.between_weight > 0:
            ground.extend(self._between_rows(frames, nxt, com, here["vel"], ahead["com"], ahead["vel"]))
        return np.concatenate([
            total,
            (self.segment_scale[None, :, None] * (self.p_goal[frames] - here["p"])).reshape(f, -1),
            angular,
            reg_c.reshape(f, -1), reg_r.reshape(f, -1), (self.seam_scale[None, :, None, None] * here["gap"]).reshape(f, -1),
            *ground], axis=1)

    _needs_next_rate = property(lambda self: self.flight is not None or self.between_weight > 0)

    def _between_rows(self, frames, nxt, com, vel, com_next, vel_next) -> list:
        """The between term's rows, total (n, 3) and segments (n, 3S), weighted as the momentum terms
        (√β, √β √(c w_i)): per step to the next frame, m_i e_i, e_i = (δc_i(t+1) − δc_i(t)) / Δt −
        (δv_i(t) + δv_i(t+1)) / 2, δ the change from the start (motion.splines.SplineBasis.between:
        an alternation the frames' velocities miss, and the contact rows could buy for nothing)."""
        s0 = self.start()
        dt = self.basis.step_seconds()[frames]
        live = (nxt != frames) & (dt > 0)                     # no step after a non-looping clip's end
        inv = np.where(live, 1.0 / np.where(live, dt, 1.0), 0.0)[:, None, None]
        d_pos = (com_next - s0["com"][nxt]) - (com - s0["com"][frames])
        d_vel = (vel - s0["vel"][frames]) + (vel_next - s0["vel"][nxt])
        e = self.masses[None, :, None] * (d_pos * inv - 0.5 * d_vel * live[:, None, None])
        b = np.sqrt(self.between_weight)
        return [b * e.sum(axis=1), (b * self.segment_scale[None, :, None] * e).reshape(e.shape[0], -1)]

    def variables(self, x: np.ndarray) -> np.ndarray:
        """The frame values q = B c (F, n) of the program's variables x (controls)."""
        return np.asarray(self.basis.B @ self.controls(x).reshape(self.q0.shape))

    def _axes_map(self) -> tuple:
        """(c₀ (F, n), T (n, m) dense), cached: a frame's control points change by T z from the
        input's c₀, the root's six freely, each joint's along its free axes (axes)."""
        if "axes_map" not in self._start:
            blocks = [np.eye(6)] + [np.asarray(a, np.float64) for a in self.axes]
            if self.stretch is not None:
                blocks.append(np.eye(self.stretch.count))
            self._start["axes_map"] = (self.basis.coefficients(self.q0), sp.block_diag(blocks).toarray())
        return self._start["axes_map"]

    def controls(self, x: np.ndarray) -> np.ndarray:
        """The spline's control points (F·n,) of the program's variables x: x itself, or with free
        axes c₀ + (I ⊗ T) z (the joints turn about their fitted axes only)."""
        if self.axes is None:
            return x
        c0, T = self._axes_map()
        return (c0 + np.asarray(x, np.float64).reshape(self.frames, -1) @ T.T).ravel()

    def _reduced_box(self, lower: np.ndarray, upper: np.ndarray):
        """Bounds (F, m) on z that keep c₀ + T z inside lower ≤ c ≤ upper (F, n): exact for one axis
        (the interval every component allows), an inner box for several (each axis at most the
        least room of any component it moves, shared by the axes that move it)."""
        c0 = self._axes_map()[0]
        room_lo, room_hi = lower - c0, upper - c0                       # (F, n), ≤ 0 ≤ at an inside start
        lo_out, hi_out = [room_lo[:, :6]], [room_hi[:, :6]]
        for j, a in enumerate(self.axes):
            a = np.asarray(a, np.float64)                               # (3, d)
            cols = slice(6 + 3 * j, 9 + 3 * j)
            rl, rh = room_lo[:, cols], room_hi[:, cols]                 # (F, 3)
            if a.shape[1] == 3 and np.allclose(a, np.eye(3)):
                lo_out.append(rl)
                hi_out.append(rh)
                continue
            if a.shape[1] == 1:
                k = np.abs(a[:, 0]) > 1e-9
                with np.errstate(divide="ignore", invalid="ignore"):
                    ends = np.stack([rl[:, k] / a[k, 0], rh[:, k] / a[k, 0]], axis=-1)    # (F, k, 2)
                zl, zh = ends.min(axis=-1).max(axis=1), ends.max(axis=-1).min(axis=1)
                zh = np.maximum(zh, zl)                                 # an empty interval: pinned
                lo_out.append(zl[:, None])
                hi_out.append(zh[:, None])
                continue
            share = np.abs(a).sum(axis=1)                               # (3,): how much the axes move each
            room = np.minimum(-rl, rh)                                  # symmetric room per component
            with np.errstate(divide="ignore", invalid="ignore"):
                r = np.where(share > 1e-9, room / share, np.inf).min(axis=1)
            r = np.maximum(r, 0.0)[:, None]
            lo_out.append(np.repeat(-r, a.shape[1], axis=1))
            hi_out.append(np.repeat(r, a.shape[1], axis=1))
        end = self.joint_columns.stop                                   # the strains: their own box
        lo_out.append(room_lo[:, end:])
        hi_out.append(room_hi[:, end:])
        return np.concatenate(lo_out, axis=1), np.concatenate(hi_out, axis=1)

    def _matrices(self) -> list:
        """The matrices that take control points to each frame's inputs of _rows: q = B c, q̇ = B1 c,
        q(next frame) = B[next] c when rows compare a frame with the next (slides, flight) and
        q̇(next frame) = B1[next] c for the flight steps (next: basis.next_frames; the variables are
        about the travel path, so a periodic clip's last frame is followed by its first)."""
        mats = [sp.csr_matrix(self.basis.B), sp.csr_matrix(self.basis.B1)]
        skate = self.contacts is not None and "skate" in self.contacts.kinds
        if skate or self._needs_next_rate:
            mats.append(mats[0][self.basis.next_frames()])
        if self._needs_next_rate:
            mats.append(mats[1][self.basis.next_frames()])
        return mats

    def residuals(self, x: np.ndarray) -> np.ndarray:
        """All residuals (F·rows,) at control points x (F·n,): q = B c, q̇ = B1 c (and q(t + 1))."""
        c = x.reshape(self.q0.shape)
        inputs = [np.asarray(m @ c) for m in self._matrices()]
        return self._rows(*inputs[:2], np.arange(self.frames), *inputs[2:]).ravel()

    def blocks(self, inputs, chunk: int = 1 << 20, batch: int = 16):
        """H_q, H_q̇ (and H_q(t+1)): (F, rows, n) derivatives of each frame's residuals with respect to
        each of its inputs (q(t), q̇(t), and q(t + 1) where rows use it; `inputs` (F, n) each, as
        _matrices makes them). H_q̇ exactly (linear), the others by forward differences. Frames are
        independent, so `batch` variables are moved together in a block of frames, each batch at
        most `chunk` residual values: the evaluation and the writes into H stay in cache however
        long the clip (one variable over every frame at once wrote H a column at a time, which grew
        8× for 5× the frames at 480). A moved input recomputes only what depends on it (_state):
        q(t) the frame's own state, q̇(t) its rates alone, q(t + 1) the next frame's; the rest is
        the unmoved state's (the same values as moving every input through _rows, but for the
        rounding; 0.7× the optimiser's time on the horse tiled to 240 frames, and `chunk` 2²⁰
        against 2¹⁸ another 0.75× of the Jacobian's)."""
        f, n = inputs[0].shape
        m = len(inputs)
        frames = np.arange(f)
        rate_next = 3 if m > 3 else 1                        # the input the next frame's rates come from
        here0 = self._state(inputs[0], inputs[1], frames)
        ahead0 = self._next_state(inputs[2], inputs[rate_next], frames) if m > 2 else None
        base = self._combine(inputs[0], frames, here0, ahead0)                   # (F, rows)
        rows = base.shape[1]
        h = [np.empty((f, rows, n)) for _ in range(m)]
        b_max = max(1, min(n, int(batch)))
        span = max(1, chunk // max(m * b_max * rows, 1))                       # frames per block
        step = [FD_STEP, 1.0, FD_STEP, 1.0][:m]                                # exact in q̇: linear

        def take(state, idx):
            return None if state is None else {k: v[idx] for k, v in state.items()}

        for f0 in range(0, f, span):
            fs = frames[f0:f0 + span]
            for lo in range(0, n, b_max):
                ks = np.arange(lo, min(lo + b_max, n))
                b = ks.size
                idx = np.tile(fs, b)
                same = [a[idx] for a in inputs]                                # (b·frames, n) each, unmoved
                here, ahead = take(here0, idx), take(ahead0, idx)
                for k in range(m):
                    moved = np.repeat(inputs[k][None, fs], b, axis=0)         # (b, frames, n)
                    moved[np.arange(b), :, ks] += step[k]
                    moved = moved.reshape(-1, n)
                    if k == 0:
                        rows_k = self._combine(moved, idx, self._state(moved, same[1], idx), ahead)
                    elif k == 1:
                        rows_k = self._combine(same[0], idx, self._state(same[0], moved, idx, like=here), ahead)
                    elif k == 2:
                        rows_k = self._combine(same[0], idx, here, self._next_state(moved, same[rate_next], idx))
                    else:
                        rows_k = self._combine(same[0], idx, here, self._next_state(same[2], moved, idx, like=ahead))
                    out = rows_k.reshape(b, fs.size, rows) - base[None, fs]
                    h[k][fs[0]:fs[-1] + 1, :, lo:lo + b] = np.moveaxis(out / step[k], 0, -1)
        return h

    def jacobian(self, x: np.ndarray, block: int = 1 << 20) -> sp.csr_matrix:
        """The residuals' Jacobian at control points x: Σ_k blockdiag(H_k) (M_k ⊗ I) over the inputs
        (M_k: B, B1 and B[next], _matrices), sparse and banded in frames (each frame's rows touch
        the control points of its span). Only the (row, variable) pairs a residual depends on are
        stored: the pattern of the first Jacobian, widened whenever a later one has more. Frame t's
        values are the outer products Σ_k M_k[t, u] H_k[t] over the control points u of its span,
        laid into CSR order by one permutation per span width, a block of frames (about `block`
        values) at a time."""
        c = x.reshape(self.q0.shape)
        h = self.blocks([np.asarray(m @ c) for m in self._matrices()])
        f, rows, n = h[0].shape
        touched = np.logical_or.reduce([(hk != 0).any(axis=0) for hk in h])      # (rows, n)
        pattern = self._start.get("pattern")
        if pattern is None or (touched & ~pattern["mask"]).any():
            pattern = self._pattern(touched | (pattern["mask"] if pattern is not None else False))
        r_idx, k_idx = pattern["entries"]
        values_of = pattern["values"]                                           # (F, w) each: by place in the span
        w_max, e = values_of[0].shape[1], r_idx.size
        data = np.empty(pattern["indices"].size)
        step = max(1, int(block) // max(w_max * e, 1))
        for lo, hi, w in pattern["runs"]:                  # frames of one span width, in blocks
            perm, first = pattern["perms"][w], pattern["frame_start"]
            for a in range(lo, hi, step):
                z = min(a + step, hi)
                values = values_of[0][a:z, :w, None] * h[0][a:z, r_idx, k_idx][:, None, :]
                for bv, hk in zip(values_of[1:], h[1:]):
                    values += bv[a:z, :w, None] * hk[a:z, r_idx, k_idx][:, None, :]
                data[first[a]:first[z]] = values.reshape(z - a, w * e)[:, perm].ravel()
        return sp.csr_matrix((data, pattern["indices"], pattern["indptr"]), shape=(f * rows, f * n))

    def _pattern(self, mask: np.ndarray) -> dict:
        """The Jacobian's CSR structure for a (rows, n) mask of the (residual, variable) pairs that
        can be non-zero; it depends only on the spline, the sizes and the mask, and is cached.
        Row (t, r) holds, for each control point u of frame t's span (U: the union of B's and B1's
        entries in row t), the masked variables k of row r as columns (u, k). Also: B's and B1's
        values by place in U (F, w), the runs of frames of one span width, and for each width the
        permutation from a frame's (place, entry) values to its CSR order."""
        f, n = self.q0.shape
        rows = mask.shape[0]
        r_idx, k_idx = np.nonzero(mask)                                        # row-major
        e = r_idx.size
        count = np.bincount(r_idx, minlength=rows)                             # masked variables per row
        start = np.concatenate([[0], np.cumsum(count)])                        # of each row, per place
        within = np.arange(e) - start[r_idx]                                   # k's place in its row
        mats = self._matrices()
        union = sp.csr_matrix(sum(abs(m) for m in mats).astype(bool).astype(np.float64))
        union.sort_indices()
        width = np.diff(union.indptr)                                          # control points per frame
        w_max = int(width.max(initial=1))
        values = []
        for mat in mats:                                                       # (F, w): each entry by place in U
            mat.sort_indices()
            by_place = np.zeros((f, w_max))
            t = np.repeat(np.arange(f), np.diff(mat.indptr))
            place = np.searchsorted(np.repeat(np.arange(f), width) * f + union.indices,
                                    t * f + mat.indices) - union.indptr[t]
            by_place[t, place] = mat.data
            values.append(by_place)
        perms = {}
        for w in np.unique(width).tolist():            # frame-local: (place u, entry) -> CSR position
            u = np.arange(w)[:, None]
            perm = np.empty(w * e, dtype=np.int64)
            perm[(w * start[r_idx])[None, :] + u * count[r_idx][None, :] + within[None, :]] = u * e + np.arange(e)[None, :]
            perms[w] = perm
        cut = np.flatnonzero(np.diff(width)) + 1
        edges = np.concatenate([[0], cut, [f]]).astype(np.int64)
        runs = [(int(a), int(b), int(width[a])) for a, b in zip(edges[:-1], edges[1:])]
        frame_start = np.concatenate([[0], np.cumsum(width * e)])             # each frame's first value
        # columns: row (t, r) is [for u in U_t: u n + k for k in row r's mask]
        length = (width[:, None] * count[None, :]).ravel()                     # (F·rows,)
        indptr = np.concatenate([[0], np.cumsum(length)])
        if width.size and np.all(width == width[0]):     # one template for every frame (a periodic spline)
            w = int(width[0])
            place = np.concatenate([np.repeat(np.arange(w), c) for c in count])           # per entry of a frame
            k_of = np.concatenate([np.tile(k_idx[start[r]:start[r + 1]], w) for r in range(rows)])
            indices = (union.indices.reshape(f, w)[:, place] * n + k_of[None, :]).ravel()
        else:                                            # rows of several widths: entry by entry
            t_of = np.repeat(np.repeat(np.arange(f), rows), length)
            r_of = np.repeat(np.tile(np.arange(rows), f), length)
            offset = np.arange(indptr[-1]) - np.repeat(indptr[:-1], length)    # within the row
            c_row = np.maximum(count[r_of], 1)
            u = union.indices[union.indptr[t_of] + offset // c_row]
            indices = u * n + k_idx[start[r_of] + offset % c_row]
        pattern = {"mask": mask.copy(), "entries": (r_idx, k_idx), "values": values, "perms": perms,
                   "runs": runs, "frame_start": frame_start, "indices": indices, "indptr": indptr}
        self._start["pattern"] = pattern
        return pattern

    def program(self):
        """The problem as a solvers.nonlinear.NonlinearProgram over the spline's control points:
        its residual blocks by name ("total", "segment", "angular", "regulariser" (the COMs'),
        "rotation_regulariser", "seams"; their rows in _rows' order) and the box of the joint
        limits and change bounds on the control points (the curve stays inside the box its control
        points are in: B-spline bases are non-negative and sum to 1)."""
        from ..solvers.nonlinear import Box, NonlinearProgram, ResidualTerm

        s, joints, seams = self.masses.size, self.skeleton.joint_count, self.seams[0].shape[0]
        strains = 0 if self.stretch is None else self.stretch.count
        sizes = (("total", 3), ("segment", 3 * s), ("angular", 3), ("regulariser", 3 * s),
                 ("rotation_regulariser", 3 * (1 + joints) + strains), ("seams", 12 * seams))
        ends = np.cumsum([n for _, n in sizes])
        terms = tuple(ResidualTerm(name, int(e - n), int(e)) for (name, n), e in zip(sizes, ends))
        box = Box("joint_limits", "--joint-limits, --max-joint-change, --max-edge-change", self.lower.ravel(),
                  self.upper.ravel())
        ground_terms, ground = ((), ()) if self.contacts is None else self.contacts.items(
            int(ends[-1]), (float(self.masses.sum()) / self.contacts.dt) ** 2)
        first = int(ends[-1]) + (0 if self.contacts is None else self.contacts.row_count)
        if self.flight is not None:
            ground_terms += (ResidualTerm("ballistic", first, first + 6),)
            first += 6
        if self.between_weight > 0:
            ground_terms += (ResidualTerm("between", first, first + 3 + 3 * s),)
        if self.axes is None:
            return NonlinearProgram(terms + ground_terms, (box,), self.basis.coefficients(self.q0).ravel(),
                                    self.frames, self.residuals, self.jacobian, ground)
        lo, hi = self._reduced_box(self.lower, self.upper)
        box = Box("joint_limits", box.option, lo.ravel(), hi.ravel())
        expand = sp.kron(sp.identity(self.frames), sp.csr_matrix(self._axes_map()[1]), format="csr")   # (F n, F m)
        return NonlinearProgram(terms + ground_terms, (box,), np.zeros(lo.size), self.frames,
                                lambda z: self.residuals(self.controls(z)),
                                lambda z: self.jacobian(self.controls(z)) @ expand, ground)

    def limit_violation(self, x: np.ndarray) -> float:
        """The largest excess of any joint variable, at any frame, beyond its joint limits, rad (0 when
        within)."""
        r = self.variables(x)[:, self.joint_columns].reshape(self.frames, -1, 3)
        return float(max(np.max(self.joint_lower[None] - r, initial=0.0), np.max(r - self.joint_upper[None], initial=0.0)))


def build(skeleton: Skeleton, pivot, reference_coms, basis: SplineBasis, q0, masses, inertia, p_goal, P_goal,
          L_goal, p_mesh, L_mesh, *, c: float, weights, regulariser, height: float,
          angular_weight: float = DEFAULT_ANGULAR_WEIGHT, limits=None,
          max_joint_change: float = MAX_JOINT_CHANGE, seams=None,
          seam_weight: float = SEAM_WEIGHT, contacts=None, axes=None, flight=None,
          ballistic_weight: float = 0.1, gravity=None, between_weight: float | None = None,
          stretch=None, max_stretch: float = MAX_STRETCH) -> ArticulatedProblem:
    """An ArticulatedProblem. limits: (lower, upper) (J, 3) rad for the joints (None: unbounded);
    the start is clipped into them (a hyperextended input is brought inside). max_joint_change:
    rad, one for every joint or (J,) per joint (joint_change_bounds): each joint variable's spline
    control points stay within this of the input's (inf: off), the articulated counterpart of the
    COM model's distance bound: without it, light segments swing far for little cost and tear the
    mesh across their boundaries. The bounds are on control
    points c (q = B c), which hold them at every time (solve).
    seams: (pairs (P', 2), points (P', 3) m) points on the shared boundaries of adjacent segment
    pairs in the reference frame (a pair may repeat, one row per point). A pair that is not a joint
    of the tree (or one whose joint sits away from its boundary) can only move apart; each point's
    gap is a residual, sqrt(seam_weight) (m_a + m_b) / Δt · gap: a gap opened over one frame step
    costs like the momentum of both segments moving by it in that step. The gaps of one pair are
    G y + g for its points y (G, g: the change of the two segments' relative transform), so their
    squares sum to a quadratic form in (G, g) with the 4 × 4 moment matrix M = Σ [y; 1][y; 1]ᵀ:
    four "virtual points" (the columns of a square root of M) give the same cost, and are what the
    problem holds, (P, 4, 4) per unique pair.
    contacts: articulated_ground.Contacts (None: no ground rows); their bounds are taken from the
    start (articulated_ground.bind), so the input is always feasible.
    axes: per joint a (3, d) array of the axes it may turn about (joints.JointFreedom: a hinge's
    one, a universal joint's two; the identity for a ball); None: every joint a ball.
    flight: (F,) bool, the steps from a frame to its next that are in flight (None: no ballistic
    term): there the body's momentum gains M g Δt (gravity (3,) m/s²) and its angular momentum
    stays, as the residual √w (P(t+1) − P(t) − M g Δt) and √w √a / H (L(t+1) − L(t)), w =
    ballistic_weight (the COM model's ballistic term, in the same units). between_weight: β of the
    between term (ArticulatedProblem._between_rows; the COM model's, models.momentum); 0: none;
    None: BETWEEN_WEIGHT with contact rows or a flight term, the rows that see the frames'
    positions and bought an alternation, else 0 (the momentum rows alone did not: horse → camel's
    P by frame steps was 0.443 against the input's 0.448, and the term took the solve 2.3× longer).
    stretch: skeleton.Stretch, the legs whose lengths are variables too (q0's columns after the
    joints', zero at the input; added when q0 has none), each strain's control points within
    ±max_stretch of the input's (one for all, or (K,) per leg: edge_bounds.strain_bounds), and regularised like the COMs it moves (_stretch_scale)."""
    q0 = np.asarray(q0, dtype=np.float64)
    jc = slice(6, 6 + 3 * skeleton.joint_count)
    strains = 0 if stretch is None else stretch.count
    if q0.shape[1] == jc.stop and strains:
        q0 = np.concatenate([q0, np.zeros((q0.shape[0], strains))], axis=1)
    f, n = q0.shape
    if n != jc.stop + strains:
        raise ValueError(f"build: q0 has {n} columns, the skeleton and stretch take {jc.stop + strains}")
    lower, upper = np.full((f, n), -np.inf), np.full((f, n), np.inf)
    coefficients = basis.coefficients(q0)
    c0 = coefficients[:, jc]
    change = np.repeat(np.broadcast_to(np.asarray(max_joint_change, np.float64), (skeleton.joint_count,)), 3)
    lower[:, jc], upper[:, jc] = c0 - change, c0 + change                    # inf: off
    reach = np.broadcast_to(np.asarray(max_stretch, np.float64), (strains,))
    lower[:, jc.stop:] = coefficients[:, jc.stop:] - reach
    upper[:, jc.stop:] = coefficients[:, jc.stop:] + reach
    if limits is not None:
        lo = np.broadcast_to(np.asarray(limits[0], np.float64).reshape(1, -1), c0.shape)
        hi = np.broadcast_to(np.asarray(limits[1], np.float64).reshape(1, -1), c0.shape)
        # An interpolating spline's control points overshoot its values: where the input's frames
        # are all within the limits, its own control points stay allowed (clipping them would move
        # a joint the limits do not ask to move). Where an input frame is beyond a limit, the
        # control points of its span keep the limit strictly, and the start is brought inside.
        q = q0[:, jc]
        beyond = (q < lo) | (q > hi)                                            # (F, 3J) frames
        strict = (abs(sp.csr_matrix(basis.B)).T @ beyond.astype(np.float64)) > 0   # control points spanning them
        lo_c = np.where(strict, lo, np.minimum(lo, c0))
        hi_c = np.where(strict, hi, np.maximum(hi, c0))
        lower[:, jc] = np.maximum(lower[:, jc], lo_c)
        upper[:, jc] = np.minimum(upper[:, jc], hi_c)
        upper[:, jc] = np.maximum(upper[:, jc], lower[:, jc])          # a start beyond a limit: the limit
    jn = skeleton.joint_count
    joint_lower, joint_upper = ((np.full((jn, 3), -np.inf), np.full((jn, 3), np.inf)) if limits is None else
                                (np.asarray(limits[0], np.float64).reshape(jn, 3),
                                 np.asarray(limits[1], np.float64).reshape(jn, 3)))
    m = np.asarray(masses, dtype=np.float64)
    inertia = np.asarray(inertia, dtype=np.float64)
    pairs, points = seams if seams is not None else (np.zeros((0, 2), np.int64), np.zeros((0, 3)))
    pairs, virtual = virtual_seams(np.asarray(pairs, dtype=np.int64).reshape(-1, 2),
                                    np.asarray(points, dtype=np.float64).reshape(-1, 3))
    dt = float(np.median(np.diff(basis.seconds))) if basis.frames > 1 else 1.0
    seam_scale = np.sqrt(seam_weight) * m[pairs].sum(axis=1) / dt
    gyration = np.sqrt(np.trace(inertia, axis1=1, axis2=2) / (2.0 * m))        # ρ² = (Ixx+Iyy+Izz) / 2m
    problem = ArticulatedProblem(skeleton, np.asarray(pivot, np.float64), np.asarray(reference_coms, np.float64), basis,
                                 q0, lower, upper, m, inertia, np.asarray(p_goal, np.float64),
                                 np.asarray(P_goal, np.float64), np.asarray(L_goal, np.float64),
                                 np.asarray(p_mesh, np.float64), np.asarray(L_mesh, np.float64),
                                 np.sqrt(float(c) * np.asarray(weights, np.float64)), float(height),
                                 float(angular_weight), np.asarray(regulariser, np.float64),
                                 gyration[np.r_[skeleton.root, skeleton.joint_child]],
                                 seams=(pairs, virtual), seam_scale=seam_scale,
                                 joint_lower=joint_lower, joint_upper=joint_upper,
                                 axes=None if axes is None else tuple(np.asarray(a, np.float64) for a in axes),
                                 flight=None if flight is None else np.asarray(flight, bool),
                                 ballistic_weight=float(ballistic_weight),
                                 gravity=np.zeros(3) if gravity is None else np.asarray(gravity, np.float64),
                                 between_weight=0.0 if basis.frames < 2 else float(
                                     (BETWEEN_WEIGHT if contacts is not None or flight is not None else 0.0)
                                     if between_weight is None else between_weight),
                                 stretch=stretch if strains else None,
                                 stretch_scale=np.zeros(0) if not strains else
                                 _stretch_scale(stretch, np.asarray(regulariser, np.float64)))
    if contacts is None:
        return problem
    from .articulated_ground import bind

    # bound from where the solver starts: its program's start clipped into the joint-limit box
    program = problem.program()
    box = program.constraints[0]
    c = problem.controls(np.clip(program.x0, box.lower, box.upper)).reshape(problem.q0.shape)
    rot, trans = problem._pose(np.asarray(basis.B @ c))[5:7]
    bound = bind(contacts, rot, trans)
    # the start lifted by a constant (no momentum) that holds every row: left to the solve, the lift
    # came frame by frame (a grounded non-cyclic clip: P 0.54 against the input's 0.41)
    lift = bound.lift * np.eye(3)[bound.up]
    return dataclasses.replace(problem, q0=problem.q0 + np.r_[0, 0, 0, lift, np.zeros(problem.q0.shape[1] - 6)],
                               contacts=bound, lift=lift, _start={})


def _stretch_scale(stretch, regulariser: np.ndarray) -> np.ndarray:
    """(K,) kg/s: each strain's regulariser, as the COM regulariser of what it moves,
    √(Σ_s λ_s |com_shift_s|²) over its group's segments."""
    k = stretch.slot
    on = k >= 0
    return np.sqrt(np.bincount(k[on], weights=regulariser[on] * (stretch.com_shift[on] ** 2).sum(axis=1),
                               minlength=stretch.count))


@dataclass(frozen=True)
class ArticulatedResult:
    """x (F, n) optimised variables; com (F, S, 3) the model's COMs (about the travel path, as the
    COM model's x); rotations, translations (F, S, 3, 3), (F, S, 3): every segment's rigid transform
    from the reference frame about its joint (skeleton.forward); linear, offsets: the segments' maps
    with their strains (skeleton.affine; the same arrays without a stretch); success, message, nit, nfev, cost (½|r|²) and initial_cost in scipy's
    vocabulary; max_joint_limit_violation rad; raw: the lm backend's solvers.nonlinear.NonlinearResult
    (its violations, enforced boxes and term values); timings."""

    x: np.ndarray
    com: np.ndarray
    rotations: np.ndarray
    translations: np.ndarray
    success: bool
    message: str
    nit: int
    nfev: int
    cost: float
    initial_cost: float
    max_joint_limit_violation: float
    raw: object = field(repr=False)
    timings: dict = field(default_factory=dict)
    linear: np.ndarray | None = None
    offsets: np.ndarray | None = None

    @property
    def strains(self) -> np.ndarray:
        """(F, K) the legs' strains (x's columns after the joints')."""
        return self.x[:, 6 + 3 * (self.translations.shape[1] - 1):]




def solve(problem: ArticulatedProblem, *, max_iter: int = 50, tol: float = 3e-3) -> ArticulatedResult:
    """Minimise the problem's J by bounded nonlinear least squares: its program (program()) by the
    "lm" backend (solvers.backends.optimise, which refuses a program it cannot hold)."""
    from ..solvers.backends import optimise

    t0 = time.perf_counter()
    res = optimise(problem, "lm", max_iter=max_iter, tol=tol)
    q = problem.variables(res.x)
    rot, trans, com, _, _, lin, off = problem._pose(q)
    s0 = problem.start()
    violation = problem.limit_violation(res.x)
    success = res.success and violation <= 1e-9
    message = res.message if violation <= 1e-9 else f"{res.message}; joint limits exceeded by {violation:.3g} rad"
    return ArticulatedResult(q, com - s0["com"] + problem.lift, rot, trans, success, message, res.nit, res.nfev, res.cost,
                             res.initial_cost, violation, res, {"solve": time.perf_counter() - t0}, lin, off)

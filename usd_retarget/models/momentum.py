"""The paper's momentum objective J over target segment COM positions, its exact gradient, and the length/speed constraints.

Variables are the target segments' centre-of-mass positions x: (frames F, segments S, 3)
float64 in metres. Velocities are a fixed linear map of positions, v = D @ x with D = B1 B⁻¹ the
cubic B-spline derivative (:class:`usd_retarget.kinematics.SplineBasis`: B and B1 are banded, so
D is applied in O(F) without being formed), so

    J(x) = Σ_t [ |P_goal(t) − Σ_i m_i v_i(t)|²  +  c Σ_i w_i |p_goal,i(t) − m_i v_i(t)|² ]
           + Σ_i λ_i Σ_t |x_i(t) − x0_i(t)|²

is quadratic in x; J and its gradient cost a few banded products. Units: J is in
kg²·m²/s² (momentum squared, summed over frames); λ_i in kg²/s².

The "between" term (weight β, BETWEEN_WEIGHT = 1 from :meth:`MomentumProblem.build`): the
spline's velocities at the frames do not see an alternation of the positions from frame to frame
(an interpolating spline's derivative at its knots vanishes at the Nyquist frequency), so without it
J has a null space there, held only by the tiny regulariser, and the ground's per-frame constraints
and the free-fall term used it: on horse → camel the output's body COM alternated by 1.2 mm from
frame to frame, invisible to J and to central differences, and its momentum over each frame step
was 5.7× the input's. With E the spline's mean velocity over each step less the mean of its two
frame velocities (motion.splines.SplineBasis.between) and e = E (x − x0) the change's motion between
the frames, the term is

    β Σ_steps [ |Σ_i m_i e_i|² + c Σ_i w_i m_i² |e_i|² ]

with the momentum terms' own weights: momentum a change hides between frames counts like a
momentum error. It is about (ωh)²/12 of a smooth change of frequency ω, and zero at x0.

Why the regulariser: the momentum terms only see velocities, and D annihilates constants, so
adding any constant offset to a segment's COM curve leaves them unchanged — without λ the
optimum is not unique. The regulariser keeps the result near the initial target animation
where the momentum does not care. Its default weight is relative to the momentum curvature at
the slowest motion the frames can express (one cycle over the clip): see :meth:`MomentumProblem.build`.

Constraints (the paper's 2.3.3):
  (a) length: for each adjacent segment pair (a, b) and frame t,
      | ‖x_a(t) − x_b(t)‖ − d0(t) | ≤ ε d0(t), d0 = distance in the initial target animation;
  (b) speed: v_min,i ≤ ‖v_i(t)‖ ≤ v_max,i;
  (c) offset (ours): ‖(x_a(t) − x_b(t)) − (x0_a(t) − x0_b(t))‖ ≤ δ d0(t): the whole relative COM
      vector of adjacent segments, not only its length, moves by at most δ d0. It implies (a)
      whenever δ ≤ ε and bounds the shear between neighbours too, which the mesh has to absorb
      when the COM changes are carried back to the vertices: the length constraint alone lets a
      limb's COM slide sideways past its neighbour by any amount (on horse → camel, 2 × d0),
      which no smooth deformation realises within a few per cent of edge strain. δ = inf turns
      it off (the paper's constraints only).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

__all__ = ["MomentumProblem", "as_operator", "goal_momenta", "GOAL_MODES", "DEFAULT_C", "DEFAULT_EPSILON", "DEFAULT_OFFSET",
           "DEFAULT_REGULARISATION", "DEFAULT_SPEED_FACTORS", "BETWEEN_WEIGHT"]

GOAL_MODES = ("velocity", "momentum")
DEFAULT_C = 1.0
DEFAULT_EPSILON = 0.05
DEFAULT_OFFSET = 0.01
DEFAULT_REGULARISATION = 1e-3
DEFAULT_SPEED_FACTORS = (0.5, 1.5)
BETWEEN_WEIGHT = 1.0
_TINY = 1e-12


def goal_momenta(source_velocity: np.ndarray, source_masses: np.ndarray, target_masses: np.ndarray,
                 target_to_source: np.ndarray, mode: str = "velocity") -> tuple[np.ndarray, np.ndarray]:
    """Goal momenta of the target: per segment p_goal (F, S, 3) and total P_goal (F, 3), kg·m/s.

    source_velocity: (F, S_src, 3) float64, source segment COM velocities in m/s
    source_masses: (S_src,) kg; target_masses: (S,) kg
    target_to_source: (S,) int, the source segment matched to each target segment
    mode:
      "velocity" (default; the paper's choice when the total masses differ): the target moves its
          COMs like the source. Segment i: p_goal,i = m_i · v_src[match(i)]; total:
          P_goal = M_t · V_src, V_src the source body COM velocity Σ_j M_j v_j / M_s. This equals
          the source momentum scaled by M_t / M_s.
      "momentum": raw source momentum. Total: P_goal = Σ_j M_j v_j. Segment: the matched source
          segment's momentum M_j v_j, shared among the target segments matched to the same
          source segment in proportion to their masses (so nothing is counted twice).
    """
    v = np.asarray(source_velocity, dtype=np.float64)
    ms = np.asarray(source_masses, dtype=np.float64).reshape(-1)
    mt = np.asarray(target_masses, dtype=np.float64).reshape(-1)
    match = np.asarray(target_to_source, dtype=np.int64).reshape(-1)
    if v.ndim != 3 or v.shape[2] != 3 or v.shape[1] != ms.size:
        raise ValueError(f"goal_momenta: source_velocity must be (F, {ms.size}, 3), got {v.shape}")
    if match.size != mt.size or (match.size and (match.min() < 0 or match.max() >= ms.size)):
        raise ValueError("goal_momenta: target_to_source must hold one source segment index per target segment")
    source_momentum = v * ms[None, :, None]                                  # (F, S_src, 3)
    if mode == "velocity":
        com_velocity = source_momentum.sum(axis=1) / ms.sum()
        return v[:, match] * mt[None, :, None], com_velocity * mt.sum()
    if mode == "momentum":
        share_total = np.bincount(match, weights=mt, minlength=ms.size)       # (S_src,)
        share = mt / share_total[match]
        return source_momentum[:, match] * share[None, :, None], source_momentum.sum(axis=1)
    raise ValueError(f"goal_momenta: mode must be one of {GOAL_MODES}, got {mode!r}")


def as_operator(D, seconds=None):
    """A kinematics.SplineBasis for D: itself when it is one, else a dense (F, F) velocity matrix
    wrapped as B = I, B1 = D (entries below 1e-15 of the largest dropped)."""
    from ..motion.splines import SplineBasis

    if isinstance(D, SplineBasis):
        return D
    d = np.ascontiguousarray(D, dtype=np.float64)
    big = np.abs(d).max() if d.size else 0.0
    b1 = sp.csr_matrix(np.where(np.abs(d) > 1e-15 * big, d, 0.0))
    f = d.shape[0]
    t = np.arange(f, dtype=np.float64) if seconds is None else np.asarray(seconds, np.float64)
    return SplineBasis(sp.identity(f, format="csr"), b1, sp.csr_matrix((f, f)), t, False, -1)


@dataclass(frozen=True)
class MomentumProblem:
    """One momentum-matching problem; build it with :meth:`build` for the documented defaults.

    operator: the velocity operator, a kinematics.SplineBasis (sparse: x = B c, v = B1 c for the
        spline's control points c, so v = B1 B⁻¹ x); `D` is its dense (F, F) form, made on demand
    masses: (S,) target segment masses m_i, kg
    p_goal: (F, S, 3) segment goal momenta, kg·m/s;  P_goal: (F, 3) total goal momentum
    weights: (S,) w_i;  c: weight of the segment term
    x0: (F, S, 3) initial target COM positions, m
    regulariser: (S,) λ_i, kg²/s² (absolute)
    adjacency: (pairs, 2) int64 adjacent segment pairs;  d0: (F, pairs) their distances in x0, m
    epsilon: relative length tolerance ε
    v_min, v_max: (S,) speed bounds, m/s (v_min = 0 means no lower bound)
    offset_bound: δ of the offset constraint (c), a fraction of d0 (inf: off)
    """

    operator: object
    masses: np.ndarray
    p_goal: np.ndarray
    P_goal: np.ndarray
    weights: np.ndarray
    c: float
    x0: np.ndarray
    regulariser: float
    adjacency: np.ndarray
    d0: np.ndarray
    epsilon: float
    v_min: np.ndarray
    v_max: np.ndarray
    offset_bound: float = np.inf
    names: tuple = ()
    extra: tuple = ()        # more convex constraints on the control points z (ground contact, balance)
    extra_terms: tuple = ()  # more convex.LeastSquares terms on z (free fall in flight); not in J()
    between_weight: float = 0.0   # of the "between" term (module docstring); build() gives BETWEEN_WEIGHT
    _Dop: object = field(init=False, repr=False, compare=False)
    _incidence: object = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        f, s = self.frames, self.segments
        checks = {"operator": (self.operator.B.shape, (f, f)), "p_goal": (self.p_goal.shape, (f, s, 3)),
                  "P_goal": (self.P_goal.shape, (f, 3)), "weights": (self.weights.shape, (s,)),
                  "masses": (self.masses.shape, (s,)), "d0": (self.d0.shape, (f, len(self.adjacency))),
                  "v_min": (self.v_min.shape, (s,)), "v_max": (self.v_max.shape, (s,)),
                  "regulariser": (np.shape(self.regulariser), (s,))}
        for name, (got, want) in checks.items():
            if tuple(got) != want:
                raise ValueError(f"MomentumProblem: {name} must have shape {want}, got {tuple(got)}")
        if self.adjacency.size and (self.adjacency.min() < 0 or self.adjacency.max() >= s):
            raise ValueError("MomentumProblem: adjacency refers to a segment that does not exist")
        op = self.operator
        object.__setattr__(self, "_Dop", (op.B1.tocsr(), op.B1.T.tocsr()))
        pairs = len(self.adjacency)
        inc = sp.csr_matrix((np.concatenate([np.ones(pairs), -np.ones(pairs)]),
                             (np.tile(np.arange(pairs), 2), self.adjacency.T.reshape(-1))), shape=(pairs, s))
        object.__setattr__(self, "_incidence", inc)

    # ------------------------------------------------------------------ construction
    @classmethod
    def build(cls, D, masses, p_goal, P_goal, x0, adjacency=None, *, c: float = DEFAULT_C,
              weights=None, epsilon: float = DEFAULT_EPSILON, speed_bounds=None,
              speed_factors: tuple[float, float] = DEFAULT_SPEED_FACTORS,
              regularisation: float = DEFAULT_REGULARISATION, seconds=None,
              offset_bound: float = DEFAULT_OFFSET, names=None,
              between_weight: float = BETWEEN_WEIGHT) -> "MomentumProblem":
        """A problem with the documented defaults.

        weights: None -> each segment's share of the target mass, w_i = m_i / Σ m (heavy segments
            matter more); or (S,) values given per segment.
        adjacency: (pairs, 2) segment pairs whose COM distance is constrained (None: none);
            d0 is measured in x0 at every frame.
        speed_bounds: None -> derived from the goal (= source) COM speeds of each segment,
            v_goal,i(t) = |p_goal,i(t)| / m_i (in "velocity" mode exactly the matched source
            segment's speed, so already on the target's scale of motion):
            v_min,i = speed_factors[0] · min_t v_goal,i, v_max,i = speed_factors[1] · max_t v_goal,i
            (defaults 0.5 and 1.5); a segment whose goal barely moves gets v_max from at least
            10 % of the fastest goal segment's top speed, and a motionless goal gets no upper
            bound (v_max = inf). The bounds are then widened to hold the initial target's own
            speed range (x0 is always feasible): the optimiser may not make any segment faster or
            slower than both animations already are. Or a pair (v_min, v_max) of scalars or (S,) arrays, m/s.
        offset_bound: δ of constraint (c) (module docstring), default 0.01 (edge changes stay near 6 % on the shot matrix, tests/test_shots.py; 0.02 reached 13 %); inf turns it off.
        names: segment names, for the messages of a run that cannot meet a constraint.
        between_weight: β of the "between" term (module docstring); 0 leaves it out.
        regularisation: relative λ. λ_i = regularisation · k_i · (2π / T)², with k_i = m_i²(1 + c w_i)
            the momentum curvature of moving segment i alone and T the clip duration (from
            `seconds`, else F frames at 1/24 s): a one-cycle-per-clip motion of any segment is
            penalised by the regulariser at `regularisation` times its momentum cost, faster
            motion even less. With the default 1e-3 the regulariser shrinks a one-cycle correction
            by about 0.1 % (a ramp over a non-looping clip by about 0.3 %) and otherwise only fixes
            each segment's mean position to x0's.
        """
        op = as_operator(D, seconds)
        m = np.asarray(masses, dtype=np.float64).reshape(-1)
        x0 = np.asarray(x0, dtype=np.float64)
        f, s = x0.shape[0], m.size
        w = m / m.sum() if weights is None else np.asarray(weights, dtype=np.float64).reshape(-1)
        p_goal = np.asarray(p_goal, dtype=np.float64)
        adjacency = np.zeros((0, 2), np.int64) if adjacency is None else np.asarray(adjacency, np.int64).reshape(-1, 2)
        d0 = np.linalg.norm(x0[:, adjacency[:, 0]] - x0[:, adjacency[:, 1]], axis=-1)
        if speed_bounds is None:
            v_goal = np.linalg.norm(p_goal, axis=-1) / m[None, :]
            v_init = np.linalg.norm(op.derivative(x0), axis=-1)
            v_min = np.minimum(speed_factors[0] * v_goal.min(axis=0), v_init.min(axis=0))
            top = v_goal.max(axis=0)
            floor = 0.1 * top.max() if top.size else 0.0
            v_max = (np.maximum(speed_factors[1] * np.maximum(top, floor), v_init.max(axis=0))
                     if floor > 0 else np.full(s, np.inf))
        else:
            v_min = np.broadcast_to(np.asarray(speed_bounds[0], np.float64), (s,)).copy()
            v_max = np.broadcast_to(np.asarray(speed_bounds[1], np.float64), (s,)).copy()
        if seconds is not None:
            t = np.asarray(seconds, dtype=np.float64)
            duration = float(t[-1] - t[0] + (np.median(np.diff(t)) if t.size > 1 else 1.0))
        else:
            duration = f / 24.0
        lam = float(regularisation) * m ** 2 * (1.0 + c * w) * (2.0 * np.pi / duration) ** 2
        return cls(operator=op, masses=m, p_goal=p_goal, P_goal=np.asarray(P_goal, np.float64), weights=w,
                   c=float(c), x0=x0, regulariser=np.asarray(lam, np.float64), adjacency=adjacency, d0=d0,
                   epsilon=float(epsilon), v_min=v_min, v_max=v_max, offset_bound=float(offset_bound),
                   names=tuple(names or ()), between_weight=float(between_weight))

    # ------------------------------------------------------------------ sizes
    @property
    def labels(self) -> tuple:
        """Segment names for messages (the given names, else "segment 0", ...)."""
        return tuple(self.names) if len(self.names) == self.segments else tuple(
            f"segment {i}" for i in range(self.segments))

    @property
    def frames(self) -> int:
        return int(self.x0.shape[0])

    @property
    def segments(self) -> int:
        return int(self.masses.shape[0])

    @property
    def size(self) -> int:
        """Number of optimisation variables, F · S · 3."""
        return int(self.x0.size)

    def _x(self, x) -> np.ndarray:
        return np.asarray(x, dtype=np.float64).reshape(self.x0.shape)

    @property
    def D(self) -> np.ndarray:
        """The dense (F, F) velocity operator B1 B⁻¹ (O(F²); cached)."""
        cached = self.__dict__.get("_dense")
        if cached is None:
            op = self.operator
            cached = op.B1.toarray() if op.degree < 0 else op.dense(1)
            object.__setattr__(self, "_dense", cached)
        return cached

    def _d(self, y: np.ndarray) -> np.ndarray:
        """D @ y for y (F, ...) (same shape back): B1 (B⁻¹ y), two banded products."""
        c = self.operator.coefficients(y) if self.operator.degree >= 0 else y
        return np.asarray(self._Dop[0] @ c.reshape(self.frames, -1)).reshape(y.shape)

    def _dt(self, y: np.ndarray) -> np.ndarray:
        """Dᵀ @ y for y (F, ...): B⁻ᵀ (B1ᵀ y)."""
        g = np.asarray(self._Dop[1] @ y.reshape(self.frames, -1))
        if self.operator.degree >= 0 and self.frames > 1:
            g = self.operator._lu().solve(np.ascontiguousarray(g), trans="T")
        return np.asarray(g).reshape(y.shape)

    # ------------------------------------------------------------------ kinematics
    def velocities(self, x) -> np.ndarray:
        """COM velocities D @ x: (F, S, 3) m/s."""
        return self._d(self._x(x))

    def momenta(self, x) -> tuple[np.ndarray, np.ndarray]:
        """Segment momenta (F, S, 3) and total momentum (F, 3), kg·m/s."""
        p = self.velocities(x) * self.masses[None, :, None]
        return p, p.sum(axis=1)

    # ------------------------------------------------------------------ objective
    def _residuals(self, x, velocities=None):
        if velocities is None:
            p, total = self.momenta(x)
        else:
            p = velocities * self.masses[None, :, None]
            total = p.sum(axis=1)
        return total - self.P_goal, p - self.p_goal

    def terms(self, x, velocities=None) -> dict[str, float]:
        """The parts of J: {"total", "segment" (already times c), "regulariser", "between" (times β)}.
        velocities: D @ x when the caller has it already (F, S, 3)."""
        x = self._x(x)
        r_tot, r_seg = self._residuals(x, velocities)
        return {"total": float((r_tot ** 2).sum()),
                "segment": float(self.c * ((r_seg ** 2).sum(axis=(0, 2)) * self.weights).sum()),
                "regulariser": float((((x - self.x0) ** 2).sum(axis=(0, 2)) * self.regulariser).sum()),
                "between": self._between(x)[0]}

    # ------------------------------------------------------------------ the between term
    def _between_e(self, x) -> np.ndarray:
        """e = E (x − x0): (steps, S, 3) m/s, the change's motion between the frames."""
        op = self.operator
        c = op.coefficients(self._x(x) - self.x0)
        return np.asarray(op.between() @ c.reshape(self.frames, -1)).reshape(-1, self.segments, 3)

    def _k(self, y: np.ndarray) -> np.ndarray:
        """K y over the segment axis of y (..., S, 3): K = m mᵀ + c diag(w m²)."""
        m = self.masses[None, :, None]
        return m * (y * m).sum(axis=-2, keepdims=True) + (self.c * self.weights)[None, :, None] * m ** 2 * y

    def _between_grad(self, e: np.ndarray) -> np.ndarray:
        """∂/∂x of β Σ eᵀ K e at e: 2 β Eₓᵀ K e, Eₓ = E B⁻¹: (F, S, 3)."""
        op = self.operator
        g = np.asarray(op.between().T @ (2.0 * self.between_weight * self._k(e)).reshape(e.shape[0], -1))
        if op.degree >= 0 and self.frames > 1:
            g = op._lu().solve(np.ascontiguousarray(g), trans="T")
        return np.asarray(g).reshape(self.x0.shape)

    @property
    def has_between(self) -> bool:
        """Whether J has the between term: β > 0 and a spline operator over two or more frames."""
        return self.between_weight > 0 and getattr(self.operator, "degree", -1) >= 0 and self.frames >= 2

    def between_operator(self) -> sp.csr_matrix:
        """E on the control points (motion.splines.SplineBasis.between), (steps, F)."""
        return self.operator.between()

    def _between(self, x) -> tuple[float, np.ndarray | None]:
        """(β Σ eᵀ K e, e) at x; (0, None) without the term (has_between)."""
        if not self.has_between:
            return 0.0, None
        e = self._between_e(x)
        return float(self.between_weight * (e * self._k(e)).sum()), e

    def J(self, x, velocities=None) -> float:
        """The objective J(x), kg²·m²/s² (velocities: D @ x when already known)."""
        return float(sum(self.terms(x, velocities).values()))

    def J_and_grad(self, x) -> tuple[float, np.ndarray]:
        """J(x) and its gradient (F, S, 3), from one pair of D products."""
        val, g_v, g_x = self.value_parts(self._x(x))
        return val, self._dt(g_v) + g_x

    def value_parts(self, x, velocities=None) -> tuple[float, np.ndarray, np.ndarray]:
        """J at x (F, S, 3) and its gradient in two parts: g_v (F, S, 3), the gradient with respect
        to the velocities (∇J = Dᵀ g_v + g_x), and g_x, the regulariser's. The one definition of
        J's value and gradient (velocities: D @ x when the caller has it already)."""
        r_tot, r_seg = self._residuals(x, velocities)
        cw = self.c * self.weights
        between, e = self._between(x)
        val = (r_tot ** 2).sum() + ((r_seg ** 2).sum(axis=(0, 2)) * cw).sum() \
            + (((x - self.x0) ** 2).sum(axis=(0, 2)) * self.regulariser).sum() + between
        g_v = 2.0 * (self.masses[None, :, None] * r_tot[:, None, :]
                     + (cw * self.masses)[None, :, None] * r_seg)
        g_x = 2.0 * self.regulariser[None, :, None] * (x - self.x0)
        if e is not None:
            g_x = g_x + self._between_grad(e)
        return float(val), g_v, g_x

    def grad(self, x) -> np.ndarray:
        """Exact gradient of J: (F, S, 3)."""
        return self.J_and_grad(x)[1]

    def hessp(self, vec) -> np.ndarray:
        """Hessian of J (a constant) times a direction vec (F, S, 3): (F, S, 3)."""
        y = self._x(vec)
        dv = self._d(y)
        m = self.masses[None, :, None]
        g_v = 2.0 * (m * (dv * m).sum(axis=1, keepdims=True) + (self.c * self.weights)[None, :, None] * m ** 2 * dv)
        out = self._dt(g_v) + 2.0 * self.regulariser[None, :, None] * y
        if self.has_between:
            out = out + self._between_grad(self._between_e(self.x0 + y))
        return out

    @property
    def speed_scale(self) -> np.ndarray:
        """(S,) m/s: what a speed bound's violation is measured in, each segment's v_max; where that
        is not a positive number, the largest that is (1 m/s when none is). The one definition."""
        vmax = np.asarray(self.v_max, np.float64)
        usable = np.isfinite(vmax) & (vmax > 0)
        return np.where(usable, vmax, float(vmax[usable].max()) if usable.any() else 1.0)

    def whitening(self) -> "Whitening":
        """The exact inverse square root of J's (constant) Hessian, as a change of variables (cached)."""
        cached = self.__dict__.get("_whitening")
        if cached is None:
            cached = Whitening.of(self)
            object.__setattr__(self, "_whitening", cached)
        return cached

    # ------------------------------------------------------------------ as a cone program
    def program(self) -> "Program":
        """J as a sum of convex.LeastSquares terms and the constraints as a set of norm bounds, over
        the spline's control points z = c.ravel() (x = B c, v = B1 c: every matrix banded in time).

        Terms: "total" |Σ m_i v_i − P_goal|², "segment" Σ c w_i |m_i v_i − p_goal,i|², "regulariser"
        Σ λ_i |x_i − x0_i|², and the between term's two parts "between_total" and "between_segment"
        (their sum is J exactly). Constraints: "offset" (c) and "speed_max" are
        second-order cones; "speed_min" and "length_min" are not convex (convex.NormAtLeast);
        "length_max" is a cone. With the offset bound on and δ ≤ ε the length band follows from it
        and is left out. These are of form "momentum"; `extra` and `extra_terms` (the ground's)
        follow as they were given.
        """
        from ..solvers.convex import LeastSquares, NormAtLeast, NormAtMost

        op = self.operator
        f, s = self.frames, self.segments
        n3 = 3 * s
        eye3 = sp.identity(3, format="csr")
        X = sp.kron(op.B, sp.identity(n3), format="csr")              # z -> x (F, S, 3)
        V = sp.kron(op.B1, sp.identity(n3), format="csr")             # z -> v
        per_item = lambda w: np.repeat(np.broadcast_to(w, (f, s)).ravel(), 3)   # noqa: E731
        cw = self.c * self.weights
        own = "momentum"                       # this problem's own structure (convex.FORMS)
        terms = [
            LeastSquares("total", sp.kron(op.B1, sp.kron(self.masses[None, :], eye3), format="csr"),
                         self.P_goal.ravel(), dense_coupling=True, form=own),
            LeastSquares("segment", sp.diags(per_item(np.sqrt(cw) * self.masses)) @ V,
                         (np.sqrt(cw)[None, :, None] * self.p_goal).ravel(), form=own),
            LeastSquares("regulariser", sp.diags(per_item(np.sqrt(self.regulariser))) @ X,
                         (np.sqrt(self.regulariser)[None, :, None] * self.x0).ravel(), form=own),
        ]
        names = self.labels
        pair_names = tuple(f"{names[a]}-{names[b]}" for a, b in self.adjacency)
        pairs = len(self.adjacency)
        constraints = []
        vmax = np.broadcast_to(self.v_max, (f, s)).ravel()
        vscale = np.broadcast_to(self.speed_scale, (f, s)).ravel()
        constraints.append(NormAtMost("speed_max", "--speed-factors", names, (f, s), V, vmax, vscale, form=own))
        vmin = np.broadcast_to(self.v_min, (f, s)).ravel()
        constraints.append(NormAtLeast("speed_min", "--speed-factors", names, (f, s), V, vmin, vscale, form=own))
        if pairs:
            P = sp.kron(op.B, sp.kron(self._incidence, eye3), format="csr")     # z -> x_a − x_b
            d0 = self.d0.ravel()
            d0s = np.maximum(d0, _TINY)
            rel0 = (self.x0[:, self.adjacency[:, 0]] - self.x0[:, self.adjacency[:, 1]]).reshape(-1, 3)
            if self.has_offsets:
                constraints.append(NormAtMost("offset", "--offset", pair_names, (f, pairs), P,
                                              self.offset_bound * d0, self.offset_bound * d0s, centre=rel0, form=own))
            if not (self.has_offsets and self.offset_bound <= self.epsilon):
                constraints.append(NormAtMost("length_max", "--epsilon", pair_names, (f, pairs), P,
                                              (1 + self.epsilon) * d0, self.epsilon * d0s, form=own))
                constraints.append(NormAtLeast("length_min", "--epsilon", pair_names, (f, pairs), P,
                                               (1 - self.epsilon) * d0, self.epsilon * d0s, form=own))
        if self.has_between:                   # e = E (c − c0): the change's motion between frames
            E = self.between_operator()
            root = np.sqrt(self.between_weight)
            z0 = self.operator.coefficients(self.x0).ravel()
            steps = E.shape[0]
            A_tot = sp.kron(E, sp.kron(self.masses[None, :], eye3), format="csr") * root
            A_seg = sp.diags(np.repeat(np.broadcast_to(np.sqrt(cw) * self.masses, (steps, s)).ravel(), 3)) \
                @ sp.kron(E, sp.identity(n3), format="csr") * root
            terms += [LeastSquares("between_total", A_tot, A_tot @ z0, dense_coupling=True, form=own),
                      LeastSquares("between_segment", A_seg.tocsr(), A_seg @ z0, form=own)]
        constraints.extend(self.extra)
        terms.extend(self.extra_terms)
        return Program(terms, constraints, self.operator.coefficients(self.x0).ravel(), self)

    # ------------------------------------------------------------------ constraints
    def lengths(self, x) -> tuple[np.ndarray, np.ndarray]:
        """Adjacent-pair COM distances ℓ (F, pairs) and unit directions u = (x_a − x_b)/ℓ (F, pairs, 3)."""
        x = self._x(x)
        diff = x[:, self.adjacency[:, 0]] - x[:, self.adjacency[:, 1]]
        ell = np.linalg.norm(diff, axis=-1)
        return ell, diff / np.maximum(ell, _TINY)[..., None]

    def length_constraint(self, x) -> np.ndarray:
        """Normalised length change (ℓ − d0) / (ε d0): (F, pairs); feasible in [−1, 1]."""
        ell, _ = self.lengths(x)
        return (ell - self.d0) / (self.epsilon * np.maximum(self.d0, _TINY))

    def length_jacobian(self, x) -> sp.csr_matrix:
        """Jacobian of length_constraint().ravel() w.r.t. x.ravel(): sparse (F·pairs, F·S·3)."""
        _, u = self.lengths(x)
        return self._pair_jacobian(u / (self.epsilon * np.maximum(self.d0, _TINY))[..., None])

    def _pair_jacobian(self, u: np.ndarray) -> sp.csr_matrix:
        """Sparse (F·pairs, F·S·3) Jacobian of a per-pair quantity whose gradient is +u (F, pairs, 3)
        on the pair's first segment and −u on its second."""
        f, s, pairs = self.frames, self.segments, len(self.adjacency)
        rows = np.broadcast_to((np.arange(f)[:, None] * pairs + np.arange(pairs)[None, :])[..., None], (f, pairs, 3))
        k = np.arange(3)[None, None, :]
        col_a = np.arange(f)[:, None, None] * (3 * s) + 3 * self.adjacency[None, :, 0, None] + k
        col_b = np.arange(f)[:, None, None] * (3 * s) + 3 * self.adjacency[None, :, 1, None] + k
        return sp.csr_matrix((np.concatenate([u.ravel(), -u.ravel()]),
                              (np.concatenate([rows.ravel(), rows.ravel()]),
                               np.concatenate([col_a.ravel(), col_b.ravel()]))), shape=(f * pairs, self.size))

    def length_vjp(self, x, weight: np.ndarray) -> np.ndarray:
        """Σ weight · ∂ length_constraint / ∂x for weight (F, pairs): (F, S, 3), without forming the Jacobian."""
        _, u = self.lengths(x)
        r = (np.asarray(weight) / (self.epsilon * np.maximum(self.d0, _TINY)))[..., None] * u   # (F, P, 3)
        g = self._incidence.T @ r.transpose(1, 0, 2).reshape(len(self.adjacency), -1)          # (S, F*3)
        return np.asarray(g).reshape(self.segments, self.frames, 3).transpose(1, 0, 2)

    @property
    def has_offsets(self) -> bool:
        return bool(len(self.adjacency)) and bool(np.isfinite(self.offset_bound))

    def offsets(self, x) -> np.ndarray:
        """Change of the adjacent pairs' relative COM vectors from x0: (F, pairs, 3), m."""
        x = self._x(x)
        a, b = self.adjacency[:, 0], self.adjacency[:, 1]
        return (x[:, a] - x[:, b]) - (self.x0[:, a] - self.x0[:, b])

    def offset_constraint(self, x) -> np.ndarray:
        """Normalised offset ‖r‖ / (δ d0): (F, pairs); feasible ≤ 1."""
        r = self.offsets(x)
        return np.sqrt((r ** 2).sum(axis=-1) + _TINY ** 2) / (self.offset_bound * np.maximum(self.d0, _TINY))

    def offset_vjp(self, x, weight: np.ndarray) -> np.ndarray:
        """Σ weight · ∂ offset_constraint / ∂x for weight (F, pairs): (F, S, 3)."""
        r = self.offsets(x)
        norm = np.sqrt((r ** 2).sum(axis=-1) + _TINY ** 2)
        q = (np.asarray(weight) / (self.offset_bound * np.maximum(self.d0, _TINY)) / norm)[..., None] * r
        g = self._incidence.T @ q.transpose(1, 0, 2).reshape(len(self.adjacency), -1)
        return np.asarray(g).reshape(self.segments, self.frames, 3).transpose(1, 0, 2)

    def offset_jacobian(self, x) -> sp.csr_matrix:
        """Jacobian of offset_constraint().ravel() w.r.t. x.ravel(): sparse (F·pairs, F·S·3)."""
        r = self.offsets(x)
        norm = np.sqrt((r ** 2).sum(axis=-1) + _TINY ** 2)
        return self._pair_jacobian(r / (norm * self.offset_bound * np.maximum(self.d0, _TINY))[..., None])

    def speeds(self, x) -> tuple[np.ndarray, np.ndarray]:
        """COM speeds ‖v_i(t)‖ (F, S) and unit velocity directions (F, S, 3)."""
        v = self.velocities(x)
        speed = np.sqrt((v ** 2).sum(axis=-1) + _TINY ** 2)
        return speed, v / speed[..., None]

    def speed_jacobian(self, x) -> sp.csr_matrix:
        """Jacobian of speeds(x)[0].ravel() w.r.t. x.ravel(): sparse (F·S, F·S·3) (F·3 entries a row
        for a dense D; fine at the paper's size, large beyond a few hundred frames)."""
        _, u = self.speeds(x)
        f, s = self.frames, self.segments
        coo = sp.coo_matrix(self.D)
        t, tau, val = coo.row[:, None, None], coo.col[:, None, None], coo.data[:, None, None]
        i = np.arange(s)[None, :, None]
        k = np.arange(3)[None, None, :]
        rows = np.broadcast_to(t * s + i, (coo.nnz, s, 3))
        cols = tau * (3 * s) + 3 * i + k
        data = val * u[coo.row]                                              # (nnz, S, 3)
        return sp.csr_matrix((data.ravel(), (rows.ravel(), cols.ravel())), shape=(f * s, self.size))

    def speed_vjp(self, x, weight: np.ndarray) -> np.ndarray:
        """Σ weight · ∂ speed / ∂x for weight (F, S): (F, S, 3)."""
        _, u = self.speeds(x)
        return self._dt(np.asarray(weight)[..., None] * u)

    def violations(self, x, velocities=None) -> tuple[float, float, float]:
        """Worst constraint violations: (length excess beyond ε as a fraction of d0, speed excess in
        m/s, offset excess beyond δ as a fraction of d0).

        Length: max over frames and pairs of max(|ℓ − d0| / d0 − ε, 0). Speed: max over frames and
        segments of max(‖v‖ − v_max, v_min − ‖v‖, 0). Offset: max of ‖r‖ / d0 − δ. All 0 when every
        constraint holds. velocities: D @ x when already known.
        """
        ell, _ = self.lengths(x)
        length = np.abs(ell - self.d0) / np.maximum(self.d0, _TINY) - self.epsilon
        speed = self.speeds(x)[0] if velocities is None else np.sqrt((velocities ** 2).sum(axis=-1) + _TINY ** 2)
        excess = np.maximum(speed - self.v_max[None, :], self.v_min[None, :] - speed)
        offset = 0.0
        if self.has_offsets:
            offset = float(max((np.linalg.norm(self.offsets(x), axis=-1) / np.maximum(self.d0, _TINY)
                                - self.offset_bound).max(initial=0.0), 0.0))
        return (float(max(length.max(initial=0.0), 0.0)), float(max(excess.max(initial=0.0), 0.0)), offset)


@dataclass(frozen=True)
class Whitening:
    """x = x_ref + T z with Tᵀ H T = I: J becomes |z − z*|² + const, perfectly conditioned.

    J's Hessian is H = 2 ((DᵀD + β EₓᵀEₓ) ⊗ K + I_F ⊗ Λ) ⊗ I₃ with K = m mᵀ + c diag(w m²),
    Λ = diag(λ) (S, S) and Eₓ = E B⁻¹ the between term's operator (zero without it). With
    K' = Λ^(-1/2) K Λ^(-1/2) = U diag(b) Uᵀ and DᵀD + β EₓᵀEₓ = Q diag(a) Qᵀ,
    T = (Q ⊗ Λ^(-1/2) U) diag(2(a_f b_s + 1))^(-1/2) ⊗ I₃. Setting it up costs one (F, F) and one
    (S, S) symmetric eigendecomposition; applying T or Tᵀ costs one (F, F) @ (F, 3S) product.
    Q: (F, F); U: (S, S) (already times Λ^(-1/2)); scale: (F, S) = (2(a b + 1))^(-1/2).
    """

    Q: np.ndarray
    U: np.ndarray
    scale: np.ndarray

    @classmethod
    def of(cls, problem: "MomentumProblem") -> "Whitening":
        gram = problem.D.T @ problem.D
        if problem.has_between:
            ex = np.asarray(problem.between_operator() @ problem.operator.coefficients(np.eye(problem.frames)))
            gram = gram + problem.between_weight * (ex.T @ ex)
        a, q = np.linalg.eigh(gram)
        m = problem.masses
        lam = np.maximum(np.asarray(problem.regulariser, np.float64), 1e-300)
        root = 1.0 / np.sqrt(lam)
        k = np.outer(m, m) + np.diag(problem.c * problem.weights * m ** 2)
        b, u = np.linalg.eigh(root[:, None] * k * root[None, :])
        curvature = 2.0 * (np.maximum(a, 0.0)[:, None] * np.maximum(b, 0.0)[None, :] + 1.0)
        return cls(Q=q, U=root[:, None] * u, scale=1.0 / np.sqrt(curvature))

    def capped(self, condition: float) -> "Whitening":
        """A partial whitening: curvatures below max/condition are not amplified (T stays a
        change of variables; Tᵀ H T then has condition number ≤ condition on the stiff modes)."""
        curvature = 1.0 / self.scale ** 2
        return Whitening(self.Q, self.U, 1.0 / np.sqrt(np.maximum(curvature, curvature.max() / float(condition))))

    def apply(self, z: np.ndarray) -> np.ndarray:
        """T z for z (F, S, 3) or flat: (F, S, 3)."""
        f, s = self.scale.shape
        y = np.asarray(z).reshape(f, s, 3) * self.scale[..., None]
        y = (self.Q @ y.reshape(f, -1)).reshape(f, s, 3)
        return np.matmul(self.U, y)                       # (S,S) @ (F,S,3) over the segment axis

    def apply_t(self, g: np.ndarray) -> np.ndarray:
        """Tᵀ g for g (F, S, 3) or flat: (F, S, 3)."""
        f, s = self.scale.shape
        y = np.matmul(self.U.T, np.asarray(g).reshape(f, s, 3))
        y = (self.Q.T @ y.reshape(f, -1)).reshape(f, s, 3)
        return y * self.scale[..., None]


@dataclass(frozen=True)
class Program:
    """A MomentumProblem as terms and constraints over control points z (MomentumProblem.program)."""

    terms: list
    constraints: list
    z0: np.ndarray
    problem: MomentumProblem

    def positions(self, z) -> np.ndarray:
        """COM positions x = B c (F, S, 3) for control points z."""
        p = self.problem
        c = np.asarray(z, np.float64).reshape(p.frames, -1)
        return np.asarray(p.operator.B @ c).reshape(p.x0.shape)

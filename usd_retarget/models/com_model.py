"""The COM model (the paper's): free segment COMs under the momentum goal, with the ground's terms.

Its program is the goal's (models.momentum.MomentumProblem: the total and segment momentum
terms, the regulariser, the length, offset and speed bounds) plus, when the run has the target's
ground, the ground's constraints and terms (models.ground_terms: constraints, ballistic_term,
sink_term, slide_term) and the body's angular momentum (angular_rows: no frame farther from the
angular goal than the input, and a term towards it), all seen through the carry's linear field.
With --no-ground it is the paper's problem alone. A solver of solvers.backends takes it or refuses
it. The optimum is carried onto the mesh by geometry.deformation.deform_to_coms; a solution that
puts a vertex the floor's rows did not hold under the floor is solved again with it
(_refine_floor).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ..errors import OptionError
from ..solvers.backends import DEFAULT_METHOD, methods_for
from .base import Model, Solution, angular_goal_scale, rms_norm


class ComModel(Model):
    name = "com"
    methods = (DEFAULT_METHOD, *(m for m in methods_for("momentum") if m != DEFAULT_METHOD))
    options = ("epsilon", "offset", "speed_factors", "deform", "rings", "solver", "time_limit", "skate",
               "penetration", "ballistic", "balance", "skate_tolerance", "ballistic_weight")

    def solve(self, shot, options, body) -> Solution:
        from ..solvers.backends import optimise

        field = angular = None
        problem = shot.goal                        # --no-ground: the paper's problem, linear momentum alone
        if shot.ground is not None:
            field = carry_field(shot, body, options)
            angular = angular_figures(shot, body, field)
            problem = with_angular_terms(with_ground_terms(shot, options, field), shot, angular)

        def solve(problem, start=None):
            settings = dict(options.solver_settings)
            if start is not None:                  # a re-solve: from the last result, with ADMM's duals
                settings["x_start"] = start.x
                if getattr(start.raw, "state", None) is not None:
                    settings["warm"] = start.raw.state
            try:
                return optimise(problem, options.method, **settings)
            except OptionError as exc:             # a backend that cannot hold a term refuses
                raise exc if exc.path else OptionError(exc.what, shot.target.stage_path,
                                                       shot.target.prim_path) from None

        result = solve(problem)
        if shot.ground is not None and options.penetration:
            problem, result = _refine_floor(problem, result, shot, field, solve)
        return Solution(problem, result, variables=problem.size, state={"field": field, "angular": angular})

    def report(self, shot, solution, moved) -> dict:
        """`angular_momentum` with the ground's terms: the RMS over frames of the difference from the
        angular goal (kg·m²/s, about the body COM, on the analysis surface) at the start and on the
        written mesh, the goal's RMS and the term's weight."""
        angular = (solution.state or {}).get("angular")
        if angular is None:
            return {}
        target = shot.target
        after = angular.measure(moved.points, target.meters_per_unit, target.seconds, bool(shot.initial.curves.periodic))
        return {"angular_momentum": {"units": "kg*m^2/s", "goal_rms": rms_norm(angular.goal),
                                     "before": {"total_rms": rms_norm(angular.start - angular.goal)},
                                     "after": {"total_rms": rms_norm(after - angular.goal)},
                                     "weight": ANGULAR_WEIGHT}}

    def carry(self, shot, solution, body, options):
        from ..geometry.com import body_moments
        from ..geometry.deformation import deform_to_coms
        from ..geometry.mesh import body_height_m

        target, ini = shot.target, shot.initial
        field = (solution.state or {}).get("field") or carry_field(shot, body, options)
        return deform_to_coms(target.points_m, target.topology.triangles, body.vertex_labels,
                              shot.target_segments.count, solution.result.x + shot.new_travel[:, None, :],
                              ini.mass.masses, body.measure, lambda pts: body_moments(pts, body.closed)[1],
                              method=options.deform, tolerance=1e-4 * body_height_m(target),
                              start_com=ini.curves.com, field=field)


#: weight of the angular term, |L − L_goal|² / H² against the momentum terms (docs/method.md)
ANGULAR_WEIGHT = 1.0
#: of the RMS of the angular goal (or of the start's gap, when larger): what a violation of the angular bound is measured in
ANGULAR_SCALE = 0.1           # (at 1e-2 ADMM took 5 820 steps on the 480-frame horse variant, at 0.1 2 900)
#: how many times a run re-solves with the vertices the floor's rows missed (_refine_floor)
FLOOR_REFINES = 3


@dataclass(frozen=True)
class AngularFigures:
    """The body's angular momentum at the start and its first-order change (geometry.com
    angular_sensitivity), and the goal: the source's, scaled by dynamic similarity (as the
    articulated model's: M H² on one timeline, M L^1.5 g^0.5 on a Froude-retimed one).

    start, goal: (F, 3) kg·m²/s; a, b: (F, S, 3); height: the target's height, m; surface: (vertices,
    triangles, density) of the target's analysis surface (com.analysis_surface), for measure()."""

    start: np.ndarray
    goal: np.ndarray
    a: np.ndarray
    b: np.ndarray
    height: float
    surface: tuple

    def measure(self, points: np.ndarray, unit: float, seconds: np.ndarray, periodic: bool) -> np.ndarray:
        """(F, 3) the angular momentum of points (F, V, 3) (unit: metres per their unit) on the same
        surface, as start was measured."""
        from ..geometry.com import angular_sensitivity

        keep, tri, density = self.surface
        return angular_sensitivity(np.asarray(points)[:, keep] * float(unit), tri, seconds, periodic,
                                   np.zeros((keep.size, 0)), density=density)[0]


def angular_figures(shot, body, field) -> AngularFigures:
    """AngularFigures of the shot's target on the carry's field and the goal from the source's solid,
    each on its closed surface decimated to at most com.ANALYSIS_FACES triangles of its own vertices
    (com.analysis_surface: at 134 782 vertices a pass over every triangle per frame took a minute a
    body; on the shared horse halving the triangles moves L by 0.8 %), at the density that gives it
    the analysis's mass."""
    from ..geometry.com import analysis_solid, angular_sensitivity, body_triangles
    from ..geometry.mesh import body_height_m

    target, ini, source, src = shot.target, shot.initial, shot.source, shot.source_analysis
    periodic = bool(ini.curves.periodic)

    def surface(anim, closed, analysis):
        return analysis_solid(anim.frame_m(0), closed, analysis.mass.total_mass)

    keep, tri, density = surface(target, body.closed, ini)
    start, a, b = angular_sensitivity(np.asarray(target.points_m)[:, keep], tri, target.seconds, periodic,
                                      field.rows(keep), density=density)
    s_keep, s_tri, s_density = surface(source, body_triangles(source.triangles, src.mass.exact, source.vertex_count),
                                       src)
    source_L = angular_sensitivity(np.asarray(source.points_m)[:, s_keep], s_tri, source.seconds,
                                   bool(src.curves.periodic), np.zeros((s_keep.size, 0)), density=s_density)[0]
    h_t = body_height_m(target)
    scale = angular_goal_scale(src, ini, body_height_m(source), h_t, shot.retime)
    return AngularFigures(start, source_L * scale, a, b, h_t, (keep, tri, density))


def _skew(v: np.ndarray) -> np.ndarray:
    """[v]× (..., 3, 3) of vectors v (..., 3): [v]× u = v × u."""
    out = np.zeros(v.shape + (3,))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


def _cross_rows(M, vectors: np.ndarray) -> sp.csr_matrix:
    """(3F, F·S·3) rows of Σ_j vectors_j(t) × (M c)_j(t) on control points c (F, S, 3) raveled: M a
    time operator (F, F) (the spline's B or B1), vectors (F, S, 3)."""
    f, s = vectors.shape[:2]
    m = M.tocoo()
    shape = (m.nnz, s, 3, 3)
    rows = np.broadcast_to(3 * m.row[:, None, None, None] + np.arange(3)[None, None, :, None], shape)
    cols = np.broadcast_to(3 * (m.col[:, None, None, None] * s + np.arange(s)[None, :, None, None])
                           + np.arange(3)[None, None, None, :], shape)
    data = m.data[:, None, None, None] * _skew(vectors)[m.row]
    keep = data != 0
    return sp.csr_matrix((data[keep], (rows[keep], cols[keep])), shape=(3 * f, M.shape[1] * s * 3))


def angular_rows(problem, angular: AngularFigures, start: np.ndarray, weight: float = ANGULAR_WEIGHT) -> list:
    """The body's angular momentum, to first order in the segments' displacements δ = x − start
    (AngularFigures: δL = Σ_j δ_j × b_j + a_j × δ̇_j, x = B c, δ̇ by the central differences of x at
    the frames, com.central_differences), as

    - "angular" (NormAtMost, --no-ground): in every frame |L − L_goal| is no larger than at the start;
    - "angular" (LeastSquares): weight · Σ_t |L − L_goal|² / H², H the target's height (L / H is in
      the momentum terms' kg·m/s).

    start: (F, S, 3) the COMs at δ = 0 in the problem's variables (about the travel path)."""
    from ..geometry.com import central_differences
    from ..solvers.convex import LeastSquares, NormAtMost

    op = problem.operator
    f = problem.frames
    diff = central_differences(op.seconds, op.periodic) @ op.B                  # δ̇ as the outside takes it
    R = (_cross_rows(op.B, -angular.b) + _cross_rows(diff.tocsr(), angular.a)).tocsr()
    gap = angular.start - angular.goal
    centre = (R @ op.coefficients(start).ravel()).reshape(f, 3) - gap      # L − L_goal = R c − centre
    rms = float(np.sqrt(max((angular.goal ** 2).sum(axis=1).mean(), (gap ** 2).sum(axis=1).mean(), 1e-18)))
    out = [NormAtMost("angular", "--no-ground", ("body",), (f, 1), R, np.linalg.norm(gap, axis=1),
                      np.full(f, ANGULAR_SCALE * rms), centre=centre)]
    if weight > 0:
        rate = np.sqrt(weight) / angular.height
        out.append(LeastSquares("angular", (R * rate).tocsr(), centre.ravel() * rate))
    return out


def with_angular_terms(problem, shot, angular: AngularFigures):
    """The problem with angular_rows: the bound among its constraints, the term among its terms."""
    start = problem.x0 - (np.asarray(shot.new_travel, np.float64) - shot.plan.target.offset())[:, None, :]
    bound, *term = angular_rows(problem, angular, start)
    return dataclasses.replace(problem, extra=tuple(problem.extra) + (bound,),
                               extra_terms=tuple(problem.extra_terms) + tuple(term))


def carry_field(shot, body, options):
    """The linear part of the carry onto the mesh (geometry.deformation.carry_field, --deform), made
    once: the ground's rows see each vertex through it, and the carry applies it."""
    from ..geometry.com import vertex_weights
    from ..geometry.deformation import carry_field as field_of

    target = shot.target
    tri = target.topology.triangles
    extra = {"rings": options.rings} if options.deform == "blend" else {"weights": vertex_weights(body.cubes, tri)}
    return field_of(target.points_m, tri, body.vertex_labels, shot.target_segments.count, options.deform, **extra)


def _refine_floor(problem, result, shot, field, solve):
    """Re-solve, up to FLOOR_REFINES times, with the vertices the floor's rows did not hold and the
    solution put under the floor (ground_terms.missed_floor: every vertex, through the field): the
    rows hold each frame's lowest vertices at the start, and a solution that turns a segment (the
    angular terms do) can bring another one down. Each re-solve starts from the last solution
    (and ADMM's duals) with the "floor_missed" block (ground_terms.missed_rows) added or grown;
    the result counts the iterations and seconds of every solve."""
    from . import ground_terms as _ground

    g, target = shot.ground, shot.target
    heights = _ground.up_coordinates(target.points_m, g.up)
    start_up = _ground.start_heights(problem, shot.plan.target.offset(), shot.new_travel, g.up)
    added = None
    for _ in range(FLOOR_REFINES):
        if not result.success:
            break
        missed = _ground.missed_floor(field, heights, g, start_up, np.asarray(result.x), target.meters_per_unit)
        if not missed[0].size:
            break
        added = missed if added is None else tuple(np.concatenate(pair) for pair in zip(added, missed))
        block = _ground.missed_rows(problem.operator, field, heights, g, start_up, target.meters_per_unit, added)
        problem = dataclasses.replace(problem, extra=tuple(c for c in problem.extra if c.name != block.name) + (block,))
        last = solve(problem, start=result)
        spent = {k: result.timings.get(k, 0.0) + last.timings.get(k, 0.0)
                 for k in sorted({*result.timings, *last.timings})}
        # the figures of the whole sequence: iterations, evaluations and seconds of every solve
        result = dataclasses.replace(last, nit=result.nit + last.nit, nfev=result.nfev + last.nfev,
                                     initial_fun=result.initial_fun, timings=spent)
    return problem, result


def with_ground_terms(shot, options, field=None):
    """The goal with the ground's constraints on the target's contacts, the sink term and the
    ballistic term (models.ground_terms.constraints, sink_term, ballistic_term), as the options
    ask. field: carry_field(...): the rows then see every vertex as the carry moves it
    (ground_terms.body_rows), and the sink term is made; without it, segments' lowest points.

    When the target has no contacts its flight frames and segment contacts are the source's,
    carried through the segment match (pipeline.shot.target_ground): skate then has no points to
    hold; penetration and the ballistic flight still apply."""
    from ..geometry.rigid import vertex_labels_from_triangles
    from . import ground_terms as _ground

    target, g, problem = shot.target, shot.ground, shot.goal
    vlab = vertex_labels_from_triangles(target.triangles, shot.target_segments.triangle_labels, target.vertex_count)
    heights = None if field is None else _ground.up_coordinates(target.points_m, g.up)
    cons = _ground.constraints(problem, g, target.points_m, vlab, path_before=shot.plan.target.offset(),
                               path_after=shot.new_travel, skate=options.skate, penetration=options.penetration,
                               balance=options.balance, skate_tolerance=options.skate_tolerance,
                               meters_per_unit=target.meters_per_unit, field=field, heights=heights)
    terms = [_ground.ballistic_term(problem, g, weight=options.ballistic_weight) if options.ballistic else None]
    cons = list(cons) + (_ground.flight_rows(problem, g) if options.ballistic else [])
    if np.allclose(shot.new_travel, shot.plan.target.offset()):
        # the travel kept: the start is the input, and no frame's momentum may get worse than its
        # (a changed travel moves the start's feet, and skate may need momentum to plant them)
        cons += _ground.momentum_rows(problem)
    if field is not None and options.penetration:
        start_up = _ground.start_heights(problem, shot.plan.target.offset(), shot.new_travel, g.up)
        terms.append(_ground.sink_term(problem, field, heights, g, start_up, target.meters_per_unit))
    if field is not None and options.skate:
        start = problem.x0 - (np.asarray(shot.new_travel, np.float64) - shot.plan.target.offset())[:, None, :]
        terms.append(_ground.slide_term(problem, field, target.points_m, g, start, target.meters_per_unit))
    return dataclasses.replace(problem, extra=tuple(cons), extra_terms=tuple(t for t in terms if t is not None))

"""The COM model (the paper's): free segment COMs under the momentum goal, with the ground's terms.

Its program is the goal's (models.momentum.MomentumProblem: the total and segment momentum
terms, the regulariser, the length, offset and speed bounds) plus, when the run has the target's
ground, the ground's constraints and the ballistic term (models.ground_terms.constraints,
ballistic_term). A solver of solvers.backends takes it or refuses it. The optimum is carried
onto the mesh by geometry.deformation.deform_to_coms.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..errors import OptionError
from ..solvers.backends import DEFAULT_METHOD, methods_for
from .base import Model, Solution


class ComModel(Model):
    name = "com"
    methods = (DEFAULT_METHOD, *(m for m in methods_for("momentum") if m != DEFAULT_METHOD))
    options = ("epsilon", "offset", "speed_factors", "deform", "rings", "solver", "time_limit", "skate",
               "penetration", "ballistic", "balance", "skate_tolerance", "ballistic_weight")

    def solve(self, shot, options, body) -> Solution:
        from ..solvers.backends import optimise

        field = None if shot.ground is None else carry_field(shot, body, options)
        problem = shot.goal if shot.ground is None else with_ground_terms(shot, options, field)
        try:
            result = optimise(problem, options.method, **options.solver_settings)
        except OptionError as exc:                 # a backend that cannot hold a term refuses
            raise exc if exc.path else OptionError(exc.what, shot.target.stage_path, shot.target.prim_path) from None
        return Solution(problem, result, variables=problem.size, state={"field": field})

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


def carry_field(shot, body, options):
    """The linear part of the carry onto the mesh (geometry.deformation.carry_field, --deform), made
    once: the ground's rows see each vertex through it, and the carry applies it."""
    from ..geometry.com import vertex_weights
    from ..geometry.deformation import carry_field as field_of

    target = shot.target
    tri = target.topology.triangles
    extra = {"rings": options.rings} if options.deform == "blend" else {"weights": vertex_weights(body.cubes, tri)}
    return field_of(target.points_m, tri, body.vertex_labels, shot.target_segments.count, options.deform, **extra)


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
    return dataclasses.replace(problem, extra=tuple(cons), extra_terms=tuple(t for t in terms if t is not None))

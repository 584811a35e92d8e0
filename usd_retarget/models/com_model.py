"""The COM model (the paper's): free segment COMs under the momentum goal, with the ground's terms.

Its program is the goal's (models.momentum.MomentumProblem: the total and segment momentum
terms, the regulariser, the length, offset and speed bounds) plus, when the run has the target's
ground, the ground's constraints and the ballistic term (models.ground_terms.constraints,
ballistic_term). A solver of solvers.backends takes it or refuses it. The optimum is carried
onto the mesh by geometry.deformation.deform_to_coms.
"""

from __future__ import annotations

import dataclasses

from ..errors import OptionError
from ..solvers.backends import DEFAULT_METHOD, methods_for
from .base import Model, Solution


class ComModel(Model):
    name = "com"
    methods = (DEFAULT_METHOD, *(m for m in methods_for("momentum") if m != DEFAULT_METHOD))
    options = ("epsilon", "offset", "speed_factors", "deform", "rings", "solver", "time_limit", "skate",
               "penetration", "ballistic", "balance", "skate_tolerance", "ballistic_weight")

    def solve(self, shot, options) -> Solution:
        from ..solvers.backends import optimise

        problem = shot.goal if shot.ground is None else with_ground_terms(shot, options)
        try:
            result = optimise(problem, options.method, **options.solver_settings)
        except OptionError as exc:                 # a backend that cannot hold a term refuses
            raise exc if exc.path else OptionError(exc.what, shot.target.stage_path, shot.target.prim_path) from None
        return Solution(problem, result, variables=problem.size)

    def carry(self, shot, solution, body, options):
        from ..geometry.com import body_moments, vertex_weights
        from ..geometry.deformation import deform_to_coms
        from ..geometry.mesh import body_height_m

        target, ini = shot.target, shot.initial
        tri = target.topology.triangles
        extra = {"rings": options.rings} if options.deform == "blend" else {"weights": vertex_weights(body.cubes, tri)}
        return deform_to_coms(target.points_m, tri, body.vertex_labels, shot.target_segments.count,
                              solution.result.x + shot.new_travel[:, None, :], ini.mass.masses, body.measure,
                              lambda pts: body_moments(pts, body.closed)[1], method=options.deform,
                              tolerance=1e-4 * body_height_m(target), start_com=ini.curves.com, **extra)


def with_ground_terms(shot, options):
    """The goal with the ground's constraints on the target's contacts and the ballistic term
    (models.ground_terms.constraints, ballistic_term), as the options ask.

    When the target has no contacts its flight frames and segment contacts are the source's,
    carried through the segment match (pipeline.shot.target_ground): skate then has no points to
    hold; penetration and the ballistic flight still apply."""
    from ..geometry.rigid import vertex_labels_from_triangles
    from . import ground_terms as _ground

    target, g, problem = shot.target, shot.ground, shot.goal
    vlab = vertex_labels_from_triangles(target.triangles, shot.target_segments.triangle_labels, target.vertex_count)
    cons = _ground.constraints(problem, g, target.points_m, vlab, path_before=shot.plan.target.offset(),
                               path_after=shot.new_travel, skate=options.skate, penetration=options.penetration,
                               balance=options.balance, skate_tolerance=options.skate_tolerance,
                               meters_per_unit=target.meters_per_unit)
    term = _ground.ballistic_term(problem, g, weight=options.ballistic_weight) \
        if options.ballistic else None
    return dataclasses.replace(problem, extra=tuple(cons), extra_terms=(term,) if term is not None else ())

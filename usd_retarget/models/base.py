"""What every model shares: a body's analysis, the travel plan, the shot a model is given, its
solution, and the Model interface (solve, carry, report, write)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..geometry.mesh import MeshAnimation
from ..segmentation.partition import Segmentation


def rms_norm(a) -> float:
    """sqrt(mean over frames of the squared norm) of (F, 3) vectors."""
    return float(np.sqrt((np.asarray(a) ** 2).sum(axis=-1).mean()))


def angular_goal_scale(source: "Analysis", target: "Analysis", source_height: float, target_height: float,
                       retime=None) -> float:
    """The factor from the source's angular momentum to the target's goal, by dynamic similarity:
    L ~ M H² on one timeline, M L^1.5 g^0.5 on a Froude-retimed one (retime.angular_factor,
    motion.retime)."""
    active = retime is not None and retime.active
    return (target.mass.total_mass / source.mass.total_mass) * (retime.angular_factor if active
                                                                else (target_height / source_height) ** 2)


@dataclass(frozen=True)
class Analysis:
    """A body's segments, masses and COM curves (the physical analysis of one animation)."""

    animation: MeshAnimation
    segmentation: Segmentation
    mass: object           # mass.MassModel
    curves: object         # kinematics.ComCurves


@dataclass(frozen=True)
class TravelPlan:
    """The travel of both bodies and the one the optimised target gets (m/s, kinematics.Travel)."""

    mode: str
    source: object
    target: object
    new_velocity: np.ndarray

    def summary(self, after_velocity) -> dict:
        def vec(v):
            v = np.asarray(v, np.float64)
            return {"velocity": [float(a) for a in v], "speed": float(np.linalg.norm(v))}
        return {"units": "m/s", "mode": self.mode, "source": vec(self.source.velocity),
                "target_before": vec(self.target.velocity), "requested": vec(self.new_velocity),
                "target_after": vec(after_velocity)}


@dataclass(frozen=True)
class Shot:
    """What a model is given: both bodies analysed, their match, the travel and the momentum goal.

    source, target: MeshAnimation; source_segments, target_segments: Segmentation
    source_analysis, initial: Analysis of the source and of the initial target
    target_to_source: (S,) the source segment of each target segment (−1: none)
    weights: (S,) the segment term's w_i; plan: TravelPlan; new_travel: (F, 3) m, the optimised
    target's travel path since frame 0
    goal: models.momentum.MomentumProblem, the paper's J on the target's COMs about its travel
        (goal momenta, masses, the initial COMs, the COM model's bounds)
    ground: the target's ground.Ground when the run takes the ground into account, else None
    source_ground: the source's ground.Ground with it (the stances the articulated model's
        contacts follow), else None
    match, pairing, pair_distance: how the segments were matched (segmentation.match.SegmentMatch, a
        sentence, the report's figure)
    retime: motion.retime.Retime, the run's timeline (source and target are on it)
    """

    source: MeshAnimation
    target: MeshAnimation
    source_segments: Segmentation
    target_segments: Segmentation
    source_analysis: Analysis
    initial: Analysis
    target_to_source: np.ndarray
    weights: np.ndarray
    plan: TravelPlan
    new_travel: np.ndarray
    goal: object
    ground: object = None
    match: object = None
    pairing: str = ""
    pair_distance: object = None
    source_ground: object = None
    retime: object = None


@dataclass
class Solution:
    """A model's answer on a shot.

    problem: the MomentumProblem whose figures the report reads (the goal, with the terms and
        constraints the model held); result: solvers.backends.OptimisationResult (x: the
        optimised COMs about the travel path, the solver's accounting); variables: how many the
        model solved for; state: the model's own; measured: what the model measured on the
        mesh as it carried the solution (before the points are converted to stage units)
    """

    problem: object
    result: object
    variables: int
    state: object = None
    measured: dict = field(default_factory=dict)


@dataclass(frozen=True)
class TargetBody:
    """The target mesh as a model carries a solution onto it: vertex_labels (V,), closed (the
    triangles of its mass step's closed surface), cubes (geometry.com.CarriedCubes of the COM
    rule) and measure(points_m) -> motion.curves.ComCurves of the points as the stage stores them."""

    vertex_labels: np.ndarray
    closed: np.ndarray
    cubes: object
    measure: object


class Model:
    """A model of the target's motion: what it solves for, and how its answer reaches the mesh.

    name: its --model value; methods: its solver methods, the default first; options: the
    RetargetOptions fields only it uses (pipeline.options refuses them for other models).
    """

    name: str = ""
    methods: tuple = ()
    options: tuple = ()

    def solve(self, shot: Shot, options, body: TargetBody) -> Solution:
        """Build the model's program from the shot and solve it with options.method (body: the
        target mesh as carry will move it)."""
        raise NotImplementedError

    def carry(self, shot: Shot, solution: Solution, body: TargetBody, options):
        """The target mesh moved by the solution (geometry.deformation.CarriedDeformation, metres),
        measured by body.measure as the stage will store it."""
        raise NotImplementedError

    def report(self, shot: Shot, solution: Solution, moved) -> dict:
        """The model's own report blocks (merged into the run's report)."""
        return {}

    def rig_joints(self, shot: Shot, solution: Solution):
        """(blend weights (V, S) sparse, parents (S,) −1 at a root, order (S,) parents first) for
        `--write rig` of our own: by default the articulated model's blend band on the target's
        segments and one root joint per segment (a flat skeleton); a model with a joint tree gives
        its own."""
        from ..geometry.deformation import blend_weights
        from ..geometry.mesh import body_height_m
        from ..geometry.rigid import vertex_labels_from_triangles
        from .articulated import BLEND_WIDTH

        target, seg = shot.target, shot.target_segments
        vlab = vertex_labels_from_triangles(target.triangles, seg.triangle_labels, target.vertex_count)
        blend = blend_weights(target.triangles, vlab, seg.count, points=target.frame_m(0),
                              width=BLEND_WIDTH * body_height_m(target))
        return blend, np.full(seg.count, -1), np.arange(seg.count)

    def write(self, layer, shot: Shot, solution: Solution, report: dict) -> None:
        """Author the model's own prims in the output layer (besides the points)."""

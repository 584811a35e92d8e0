"""The options of a run (`RetargetOptions`), the models and their methods, and the options each model uses."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from ..errors import OptionError
from ..models import articulated as _art
from ..geometry.deformation import DEFAULT_METHOD as DEFAULT_DEFORM
from ..motion.curves import DEFAULT_COM_METHOD
from ..models.momentum import DEFAULT_C, DEFAULT_EPSILON, DEFAULT_OFFSET, DEFAULT_SPEED_FACTORS
from ..models.registry import MODELS as _REGISTRY


#: --travel: what travel the optimised target has (kinematics.Travel)
TRAVEL_MODES = ("keep", "source", "none")


#: the models by name (models.registry), the default first
MODELS = tuple(_REGISTRY)
#: each model's solver methods, its default first
MODEL_METHODS = {name: model.methods for name, model in _REGISTRY.items()}
#: options only some models use: {RetargetOptions field: the models that use it}
_MODEL_ONLY = {}
for _model in _REGISTRY.values():
    for _name in _model.options:
        _MODEL_ONLY[_name] = _MODEL_ONLY.get(_name, ()) + (_model.name,)


def _flag(name: str, value) -> str:
    """The CLI flag of a RetargetOptions field as set (solver options are --time-limit)."""
    if name == "solver":
        return "--time-limit" if dict(value).keys() == {"time_limit"} else "solver options " + str(dict(value))
    flag = name.replace("_", "-")
    return f"--no-{flag}" if value is False else f"--{flag}"


@dataclass(frozen=True)
class RetargetOptions:
    """Every choice of `usd-retarget run`, with the documented defaults (frozen: one value per run).

    segments: K (None: automatic); c: weight of the segment term; epsilon: ε of the length band;
    offset: δ of the offset constraint (inf: off); speed_factors: (low, high) of the default
    speed bounds (objective.MomentumProblem.build); method: optimisation.METHODS key;
    goal: objective.GOAL_MODES; travel: TRAVEL_MODES — "keep" the target's own travel, "source"
    the source's scaled by the ratio of body heights, "none" in place; density kg/m³;
    voxel_size m (None: automatic); periodic: None (detect, in the co-moving frame), True/False;
    mapping: JSON path {target segment: source segment}; deform: deformation.METHODS key;
    rings: blend band half-width; com: kinematics.COM_METHODS key; resegment: ignore authored
    segment families; solver: extra options of the optimiser, as (name, value) pairs;
    delta_only: write only the overrides; allow_unconverged: write the layer even when the run
    did not converge. ground: the ground terms at all (ground.constraints): skate, penetration,
    ballistic each on by default when contacts are found, balance off; skate_tolerance m per
    frame; ballistic_weight of the free-fall term (ground.ballistic_term). The splitting takes
    the ground's blocks itself (splitting.solve_admm); small ground problems, and one it has not
    settled, go to the cone solver (optimisation._admm).
    model: "com" (free segment COMs, the default) or "articulated" (articulated module: joint
    rotations as the variables, with angular momentum); angular_weight, max_edge_change (relative),
    max_joint_change (rad), seam_weight, blend_width (of the body height) and joint_limits (a JSON
    path) are its options,
    documented there. The articulated model leaves the ground's constraints out.
    method: None takes the model's default (MODEL_METHODS: admm for com, lm for articulated).
    Options a model does not use (MODEL_OPTIONS) are refused (OptionError naming them) when they
    differ from their defaults, and so is a method the model has not.
    """

    segments: int | None = None
    c: float = DEFAULT_C
    epsilon: float = DEFAULT_EPSILON
    offset: float = DEFAULT_OFFSET
    speed_factors: tuple = DEFAULT_SPEED_FACTORS
    method: str | None = None
    goal: str = "velocity"
    travel: str = "keep"
    density: float = 1000.0
    voxel_size: float | None = None
    periodic: bool | None = None
    mapping: str | None = None
    deform: str = DEFAULT_DEFORM
    rings: int = 3
    com: str = DEFAULT_COM_METHOD
    resegment: bool = False
    solver: tuple = ()
    delta_only: bool = False
    allow_unconverged: bool = False
    ground: bool = True
    skate: bool = True
    penetration: bool = True
    ballistic: bool = True
    balance: bool = False
    skate_tolerance: float = 0.005
    ballistic_weight: float = 0.1
    model: str = "com"
    angular_weight: float = _art.DEFAULT_ANGULAR_WEIGHT
    joint_limits: str | None = None
    max_joint_change: float = _art.MAX_JOINT_CHANGE
    max_edge_change: float = _art.MAX_EDGE_CHANGE
    seam_weight: float = _art.SEAM_WEIGHT
    blend_width: float = _art.BLEND_WIDTH

    def __post_init__(self):
        from ..geometry.deformation import METHODS as DEFORM_METHODS
        from ..motion.curves import COM_METHODS
        from ..models.momentum import GOAL_MODES
        for name, value, allowed in (("goal", self.goal, GOAL_MODES),
                                     ("travel", self.travel, TRAVEL_MODES), ("com", self.com, COM_METHODS),
                                     ("deform", self.deform, tuple(DEFORM_METHODS)),
                                     ("model", self.model, MODELS)):
            if value not in allowed:
                raise ValueError(f"RetargetOptions: {name} must be one of {', '.join(allowed)}, got {value!r}")
        methods = MODEL_METHODS[self.model]
        if self.method is None:
            object.__setattr__(self, "method", methods[0])
        elif self.method not in methods:
            known = sorted({m for ms in MODEL_METHODS.values() for m in ms})
            if self.method not in known:
                raise ValueError(f"RetargetOptions: method must be one of {', '.join(known)}, got {self.method!r}")
            raise OptionError(f"--model {self.model} does not use --method {self.method}: its methods are "
                              f"{', '.join(methods)}")
        unused = [f.name for f in dataclasses.fields(self) if f.name in _MODEL_ONLY
                  and self.model not in _MODEL_ONLY[f.name] and getattr(self, f.name) != f.default]
        if unused:
            flags = ", ".join(_flag(name, getattr(self, name)) for name in unused)
            raise OptionError(f"--model {self.model} does not use {flags}: leave {'it' if len(unused) == 1 else 'them'} "
                              f"out, or use --model {' or '.join(m for m in MODELS if m != self.model)}")
        lo, hi = self.speed_factors
        if not (0 <= lo <= 1 <= hi):
            raise ValueError(f"RetargetOptions: speed_factors must be (low <= 1, high >= 1), got {self.speed_factors}")
        if isinstance(self.solver, dict):
            object.__setattr__(self, "solver", tuple(sorted(self.solver.items())))

    def replace(self, **changes) -> "RetargetOptions":
        import dataclasses

        return dataclasses.replace(self, **changes)

    def stamp(self) -> dict:
        """The options as stamped into the output layer (JSON values)."""
        import dataclasses

        out = dataclasses.asdict(self)
        out["speed_factors"] = list(self.speed_factors)
        out["solver"] = {k: v for k, v in self.solver}
        for k in ("offset", "epsilon", "c"):
            if not np.isfinite(out[k]):
                out[k] = str(out[k])
        return out

"""The options of a run: small frozen groups (segmentation, mass, model, solve, ground, output),
`RetargetOptions` holding one of each, the models and their methods, and the options each model
uses.

Every option has one name, used alike by the Python API (``RetargetOptions(segments=14)``,
``options.segments``), a batch manifest's "options", the stamp in the output layer and the
report, and, with dashes, the `run` flag (``--segments``). Each field's metadata holds its flag,
help and argparse form, so `usd-retarget run` makes its flags from the groups
(cli.run_cmd.add_args) and its help is the field's own.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from ..errors import OptionError
from ..geometry.deformation import DEFAULT_METHOD as DEFAULT_DEFORM
from ..geometry.deformation import METHODS as DEFORM_METHODS
from ..models import articulated as _art
from ..models.articulated_ground import MODES as _CONTACT_MODES
from ..models.ground_terms import BALLISTIC_WEIGHT as _BALLISTIC_WEIGHT
from ..models.momentum import DEFAULT_C, DEFAULT_EPSILON, DEFAULT_OFFSET, DEFAULT_SPEED_FACTORS, GOAL_MODES
from ..models.registry import MODELS as _REGISTRY
from ..motion.curves import COM_METHODS, DEFAULT_COM_METHOD
from ..motion.retime import RETIME_MODES

#: --travel: what travel the optimised target has (motion.loops.Travel)
TRAVEL_MODES = ("keep", "source", "none")
#: the models by name (models.registry), the default first
MODELS = tuple(_REGISTRY)
#: each model's solver methods, its default first
MODEL_METHODS = {name: model.methods for name, model in _REGISTRY.items()}
#: options only some models use: {option: the models that use it}
_MODEL_ONLY = {}
for _model in _REGISTRY.values():
    for _name in _model.options:
        _MODEL_ONLY[_name] = _MODEL_ONLY.get(_name, ()) + (_model.name,)


def option(default, help: str, flag: str | None = None, **argparse):
    """A field with its `run` flag (None: no flag), help and argparse keywords (`type` by name:
    positive_int, positive_float, non_negative_float; `action`, `choices`, `metavar`, `nargs`)."""
    return field(default=default, metadata={"help": help, "flag": flag, "argparse": argparse})


@dataclass(frozen=True)
class SegmentationOptions:
    """How both bodies are cut into segments and matched."""

    segments: int | None = option(None, "segments (default: automatic)", "--segments", type="positive_int",
                                  metavar="K")
    resegment: bool = option(False, "ignore authored retargetSegments families", "--resegment",
                             action="store_true")
    mapping: str | None = option(None, "{target segment: source segment or {source, weight}} overriding the "
                                       "match/weights", "--mapping", metavar="JSON")
    segment_names: str | None = option(None, "{segment name: new name} renaming both bodies' body-part names "
                                             "(trunk, head, fore_left_foot, ...)", "--segment-names", metavar="JSON")


@dataclass(frozen=True)
class MassOptions:
    """Masses and COM curves."""

    density: float = option(1000.0, "kg/m^3 for both bodies (default 1000)", "--density", type="positive_float")
    voxel_size: float | None = option(None, "voxel cube edge in metres (default: automatic)", "--voxel-size",
                                      type="positive_float", metavar="M")
    com: str = option(DEFAULT_COM_METHOD, "how segment COMs are measured in every frame: carried (the mass step's "
                                          "cubes carried with the mesh, default), voxel (every frame voxelised "
                                          "anew) or rigid (first-frame COMs carried by rigid fits)", "--com",
                      choices=COM_METHODS)
    periodic: bool | None = option(None, "whether the clips loop (None: detected, in the co-moving frame)")


@dataclass(frozen=True)
class ModelOptions:
    """The model and its goal: what is matched, the travel, and each model's own bounds and weights."""

    model: str = option("com", "com: free segment COMs (the paper's method, default); articulated: a joint tree "
                               "over the segments, with angular momentum and joint limits", "--model",
                        choices=MODELS)
    travel: str = option("keep", "the optimised target's travel: keep its own (default), the source's scaled by "
                                 "the body heights, or none (in place)", "--travel", choices=TRAVEL_MODES)
    retime: str = option("none", "the target's timing: none (the source's, frame for frame: the paper's rule; "
                                 "default) or froude (times scaled by k = sqrt(L_target / L_source), the goal "
                                 "with them: docs/method.md)", "--retime", choices=RETIME_MODES)
    froude_length: tuple | None = option(None, "with --retime froude: the source's and the target's lengths in "
                                               "metres (default: each body's height)", "--froude-length",
                                         type="positive_float", nargs=2, metavar=("SOURCE", "TARGET"))
    goal: str = option("velocity", "match COM velocities (source momentum scaled by M_t/M_s; default) or raw "
                                   "momentum", "--goal", choices=GOAL_MODES)
    c: float = option(DEFAULT_C, f"weight of the segment-momentum term (default {DEFAULT_C})", "--c",
                      type="non_negative_float")
    epsilon: float = option(DEFAULT_EPSILON, f"allowed relative change of adjacent COM distances (default "
                                             f"{DEFAULT_EPSILON})", "--epsilon", type="positive_float")
    offset: float = option(DEFAULT_OFFSET, f"allowed change of adjacent COMs' relative vector, fraction of their "
                                           f"distance (default {DEFAULT_OFFSET}; inf: the paper's constraints only)",
                           "--offset", type="positive_float", metavar="DELTA")
    speed_factors: tuple = option(DEFAULT_SPEED_FACTORS,
                                  f"speed bounds as factors of the goal's slowest and fastest COM speed per "
                                  f"segment (default {DEFAULT_SPEED_FACTORS[0]:g} {DEFAULT_SPEED_FACTORS[1]:g})",
                                  "--speed-factors", type="non_negative_float", nargs=2, metavar=("LOW", "HIGH"))
    angular_weight: float = option(_art.DEFAULT_ANGULAR_WEIGHT,
                                   "weight of the angular-momentum term, |dL|^2/H^2 against |dP|^2 "
                                   f"(default {_art.DEFAULT_ANGULAR_WEIGHT:g})", "--angular-weight",
                                   type="non_negative_float", metavar="A")
    joint_limits: str | None = option(None, 'per-joint limits {"joint": {"lower": [x,y,z], "upper": [x,y,z]}} in '
                                            "rad, overriding the defaults (the ranges both motions reach, widened)",
                                      "--joint-limits", metavar="JSON")
    max_edge_change: float = option(_art.MAX_EDGE_CHANGE,
                                    "the relative edge change the skinned mesh may take, to first order: each "
                                    "joint's bound on its change follows from its blend band (default "
                                    f"{_art.MAX_EDGE_CHANGE:g}; inf: --max-joint-change alone)", "--max-edge-change",
                                    type="positive_float", metavar="FRACTION")
    max_joint_change: float = option(_art.MAX_JOINT_CHANGE,
                                     "the most any joint rotation component may move from the input, whatever "
                                     f"--max-edge-change allows (default {_art.MAX_JOINT_CHANGE:g} rad)",
                                     "--max-joint-change", type="positive_float", metavar="RAD")
    seam_weight: float = option(_art.SEAM_WEIGHT, "weight of keeping adjacent segments' shared boundaries together "
                                                  f"(default {_art.SEAM_WEIGHT:g})", "--seam-weight",
                                type="non_negative_float", metavar="W")
    blend_width: float = option(_art.BLEND_WIDTH, "half-width of the skinning band across each boundary, of the "
                                                  f"body height (default {_art.BLEND_WIDTH:g})", "--blend-width",
                                type="positive_float", metavar="FRACTION")
    joints: str = option("ball", "each joint's freedom in the articulated model: ball (three axes, default) or "
                                 "fitted (a hinge, universal joint or ball, as the motions turn it: the report's "
                                 "skeleton.joint_freedoms)", "--joints", choices=("ball", "fitted"))
    contacts: str = option("none", "the target's ground in the articulated model (experimental, off by default): "
                                   "penetration (contact points no deeper than in the input, and every frame's lowest "
                                   "vertex on or above the ground) or stance (also stance feet held down, and their "
                                   "slides as a term); the feet then float more than in the input, unless --plant: "
                                   "docs/method.md",
                           "--contacts", choices=_CONTACT_MODES)
    max_stretch: float = option(0.0, "with --contacts: let each leg's length change by at most this strain "
                                     "(experimental, default 0: lengths fixed; the legs then bend the mesh more: "
                                     "docs/method.md)", "--max-stretch", type="non_negative_float",
                                metavar="FRACTION")
    float_weight: float = option(0.0, "weight of the stance float term (--contacts stance): each stance frame's "
                                      "lowest vertex above the ground, as the body's momentum were it to drop that "
                                      "height in a frame (default 0: off; the legs cannot carry it all, so it moves "
                                      "the body and costs momentum: docs/method.md)", "--float-weight",
                                 type="non_negative_float", metavar="W")
    plant: float | None = option(None, "with --contacts stance: plant the feet by deforming the legs after the solve, "
                                       "every leg on or above the ground and each stance frame's lowest leg at most "
                                       "this high above it, in metres, with the body COM held (experimental, default: "
                                       "off; docs/method.md)", "--plant", type="non_negative_float", metavar="M")


@dataclass(frozen=True)
class SolveOptions:
    """The solver: its method and settings."""

    method: str | None = option(None, "the solver: " + "; ".join(
        f"with --model {name}, {', '.join(ms)} (default {ms[0]})" for name, ms in MODEL_METHODS.items())
        + "; bfgs is the paper's, for its problem (with --no-ground)", "--method",
        choices=tuple(sorted({m for ms in MODEL_METHODS.values() for m in ms})))
    time_limit: float | None = option(None, "stop the optimiser after this long: an unfinished run writes nothing "
                                            "and says which constraint, segment and frames it was still working on",
                                      "--time-limit", type="positive_float", metavar="SECONDS")
    solver: tuple = option((), "more settings of the solver, as (name, value) pairs (solvers.backends.optimise)")


@dataclass(frozen=True)
class GroundOptions:
    """The ground's terms (on by default when the target touches the ground)."""

    ground: bool = option(True, "no ground terms, and a --target-rest transfer without grounding", "--no-ground",
                          action="store_false")
    skate: bool = option(True, "let stance contacts slide and lift (default: they slide within "
                               "--skate-tolerance, and no stance frame's lowest point rises)", "--no-skate",
                         action="store_false")
    penetration: bool = option(True, "let the mesh go below the ground (default: no vertex deeper than in the "
                                     "input, and frames under it lifted towards it)", "--no-penetration",
                               action="store_false")
    ballistic: bool = option(True, "no free-fall term for the body COM in flight frames (and no bound keeping "
                                   "each flight frame as near free fall as the input's)", "--no-ballistic",
                             action="store_false")
    balance: bool = option(False, "keep the body COM over the support polygon in frames with three or more "
                                  "support corners (walking; off by default, for gallops)", "--balance",
                           action="store_true")
    skate_tolerance: float = option(0.005, "how far a stance contact may slide per frame, in metres (default "
                                           "0.005)", "--skate-tolerance", type="positive_float", metavar="M")
    ballistic_weight: float = option(_BALLISTIC_WEIGHT, "weight of the free-fall term against the momentum terms: at 1 the "
                                          "momentum a flight frame gains from forces other than gravity counts like "
                                          f"a momentum error (default {_BALLISTIC_WEIGHT:g})", "--ballistic-weight",
                                     type="non_negative_float", metavar="W")


@dataclass(frozen=True)
class OutputOptions:
    """How the solution reaches the mesh, and what is written."""

    deform: str = option(DEFAULT_DEFORM, "how COM changes reach the vertices (default: smooth, exact segment means)",
                         "--deform", choices=tuple(sorted(DEFORM_METHODS)))
    rings: int = option(3, "blend band half-width, with --deform blend (default 3)", "--rings", type="positive_int")
    write: str = option("points", "what the layer holds: points (a point cache over the target, default), rig "
                                  "(a live UsdSkel rig: a skeleton, its animation and blend shapes that UsdSkel "
                                  "skins back into the points; onto a rigged target, its own rig driven by a new "
                                  "animation) or both (the rig beside the output, as NAME.rig.EXT)", "--write", choices=("points", "rig", "both"))
    delta_only: bool = option(False, "write only the overrides (no sublayer), to add to a shot's layer stack")
    allow_unconverged: bool = option(False, "write the layer even if not converged", "--allow-unconverged",
                                     action="store_true")


#: RetargetOptions' groups: {attribute: its class}
GROUPS = {"segmentation": SegmentationOptions, "mass": MassOptions, "model": ModelOptions,
          "solve": SolveOptions, "ground": GroundOptions, "output": OutputOptions}
#: every option's name -> its group's attribute
_GROUP_OF = {f.name: group for group, cls in GROUPS.items() for f in dataclasses.fields(cls)}
#: every option's name, in the groups' order
OPTION_NAMES = tuple(_GROUP_OF)


def option_fields():
    """(group attribute, dataclasses.Field) for every option, in the groups' order."""
    return [(group, f) for group, cls in GROUPS.items() for f in dataclasses.fields(cls)]


class RetargetOptions:
    """Every choice of `usd-retarget run`, in groups (GROUPS), frozen: one value per run.

    Build it from option names, ``RetargetOptions(segments=14, travel="source")``, or from groups,
    ``RetargetOptions(ground_options=GroundOptions(balance=True))``; read an option by its name
    (``options.epsilon``) or its group (``options.groups["ground"].skate``). The fields' help
    says what each means (option_fields). A few choices need others: `method` None takes the
    model's default (MODEL_METHODS: admm for com, lm for articulated); a model refuses
    (OptionError naming them) a method it has not and options it does not use (models.registry:
    each model's `options`) when they differ from their defaults.
    """

    __slots__ = ("groups",)

    def __init__(self, **values):
        given = {name[:-len("_options")]: values.pop(name) for name in list(values) if name.endswith("_options")
                 and name[:-len("_options")] in GROUPS}
        unknown = sorted(set(values) - set(_GROUP_OF))
        if unknown:
            raise TypeError(f"RetargetOptions: unknown option {unknown[0]!r}")
        groups = {}
        for group, cls in GROUPS.items():
            base = given.get(group, cls())
            changes = {k: v for k, v in values.items() if _GROUP_OF[k] == group}
            groups[group] = dataclasses.replace(base, **changes) if changes else base
        object.__setattr__(self, "groups", groups)
        self._check()

    def __getattr__(self, name):
        group = _GROUP_OF.get(name)
        if group is None:
            raise AttributeError(f"RetargetOptions has no option {name!r}")
        return getattr(object.__getattribute__(self, "groups")[group], name)

    def __setattr__(self, name, value):
        raise AttributeError("RetargetOptions is frozen: make another with replace()")

    def __repr__(self) -> str:
        return f"RetargetOptions({', '.join(f'{k}={v!r}' for k, v in self.values().items())})"

    def __eq__(self, other) -> bool:
        return isinstance(other, RetargetOptions) and self.groups == other.groups

    def __hash__(self) -> int:
        return hash(tuple(self.values().items()))

    def values(self) -> dict:
        """{option: value} of every option."""
        return {f.name: getattr(self.groups[group], f.name) for group, f in option_fields()}

    def _set(self, name: str, value) -> None:
        group = self.groups[_GROUP_OF[name]]
        self.groups[_GROUP_OF[name]] = dataclasses.replace(group, **{name: value})

    def _check(self) -> None:
        for name, allowed in (("goal", GOAL_MODES), ("travel", TRAVEL_MODES), ("com", COM_METHODS),
                              ("retime", RETIME_MODES), ("write", ("points", "rig", "both")),
                              ("deform", tuple(DEFORM_METHODS)), ("model", MODELS)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"RetargetOptions: {name} must be one of {', '.join(allowed)}, "
                                 f"got {getattr(self, name)!r}")
        self._set("speed_factors", tuple(self.speed_factors))
        if self.froude_length is not None:
            self._set("froude_length", tuple(float(v) for v in self.froude_length))
            if self.retime == "none":
                raise OptionError("--froude-length needs --retime froude")
        if self.retime != "none" and self.delta_only:
            raise OptionError("--retime froude cannot write a delta-only layer: the target's own samples are "
                              "retimed through the layer's sublayer offset, which a delta-only layer drops")
        lo, hi = self.speed_factors
        if not (0 <= lo <= 1 <= hi):
            raise ValueError(f"RetargetOptions: speed_factors must be (low <= 1, high >= 1), got {self.speed_factors}")
        if isinstance(self.solver, dict):
            self._set("solver", tuple(sorted(self.solver.items())))
        methods = MODEL_METHODS[self.model]
        if self.method is None:
            self._set("method", methods[0])
        elif self.method not in methods:
            known = sorted({m for ms in MODEL_METHODS.values() for m in ms})
            if self.method not in known:
                raise ValueError(f"RetargetOptions: method must be one of {', '.join(known)}, got {self.method!r}")
            raise OptionError(f"--model {self.model} does not use --method {self.method}: its methods are "
                              f"{', '.join(methods)}")
        unused = [f.name for _, f in option_fields() if f.name in _MODEL_ONLY
                  and self.model not in _MODEL_ONLY[f.name] and getattr(self, f.name) != f.default]
        if unused:
            flags = ", ".join(_flag(name, getattr(self, name)) for name in unused)
            raise OptionError(f"--model {self.model} does not use {flags}: leave {'it' if len(unused) == 1 else 'them'} "
                              f"out, or use --model {' or '.join(m for m in MODELS if m != self.model)}")
        if self.model == "articulated":             # its ground enters the program only with --contacts
            if self.contacts != "none" and not self.ground:
                raise OptionError(f"--contacts {self.contacts} needs the target's ground: leave out --no-ground")
            if self.max_stretch > 0 and self.contacts == "none":
                raise OptionError("--max-stretch needs --contacts (the legs' lengths serve the ground rows)")
            if self.float_weight > 0 and self.contacts != "stance":
                raise OptionError("--float-weight needs --contacts stance (the float term is a stance term)")
            if self.plant is not None and self.contacts != "stance":
                raise OptionError("--plant needs --contacts stance (it plants the stance feet)")
            if self.contacts == "none" and (not self.ballistic or self.ballistic_weight != _BALLISTIC_WEIGHT):
                raise OptionError("--no-ballistic and --ballistic-weight need --contacts with --model articulated "
                                  "(the ground enters its program only then)")

    @property
    def solver_settings(self) -> dict:
        """The solver's keyword settings: `solver` with `time_limit` when set."""
        out = dict(self.solver)
        if self.time_limit is not None:
            out["time_limit"] = self.time_limit
        return out

    def replace(self, **changes) -> "RetargetOptions":
        return RetargetOptions(**{**self.values(), **changes})

    def stamp(self) -> dict:
        """The options as stamped into the output layer and the report: {option: JSON value}."""
        out = self.values()
        out["speed_factors"] = list(self.speed_factors)
        if self.retime == "none":                # not stamped unless used: outputs as before the option
            del out["retime"], out["froude_length"]
        elif out["froude_length"] is not None:
            out["froude_length"] = list(out["froude_length"])
        if self.write == "points":
            del out["write"]
        out["solver"] = {k: v for k, v in self.solver}
        for k in ("offset", "epsilon", "c"):
            if not np.isfinite(out[k]):
                out[k] = str(out[k])
        return out


def _flag(name: str, value) -> str:
    """The CLI flag of an option as set (the field's own, else its name with dashes)."""
    f = next(f for _, f in option_fields() if f.name == name)
    return f.metadata["flag"] or f"{name} (the Python API's)"

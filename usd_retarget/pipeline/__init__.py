"""The pipeline: the stages (transfer, segment, analyse, ground), the run (`retarget`) and its report.

The stage-level calls are importable from here (and from ``usd_retarget``)."""

from .core import (  # noqa: F401
    MODEL_METHODS, MODELS, TRAVEL_MODES, RetargetOptions, RetargetResult, StageResult, analyse_animation,
    analyze_stage, ground_stage, momentum_problem_for, plotting_available, prepare_correspondence, retarget,
    segment_animation, segment_stage, transfer_stage,
)

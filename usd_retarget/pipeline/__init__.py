"""The pipeline: the options of a run, the stages (transfer, segment, analyse, ground), the run
(`retarget`) and its report.

The stage-level calls are importable from here (and from ``usd_retarget``)."""

from .options import MODEL_METHODS, MODELS, TRAVEL_MODES, RetargetOptions
from .run import RetargetResult, retarget
from .shot import build_shot, momentum_problem_for
from .stages import (StageResult, analyse_animation, analyze_stage, ground_stage, plotting_available,
                     prepare_correspondence, segment_animation, segment_stage, transfer_stage)

__all__ = ["MODEL_METHODS", "MODELS", "TRAVEL_MODES", "RetargetOptions", "RetargetResult", "retarget", "build_shot",
           "momentum_problem_for", "StageResult", "analyse_animation", "analyze_stage", "ground_stage",
           "plotting_available", "prepare_correspondence", "segment_animation", "segment_stage", "transfer_stage"]

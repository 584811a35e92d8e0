"""usd-retarget: retarget mesh animation between USD characters and make it physically plausible.

The package's layers, each a subpackage (docs/architecture.md):

  usd/          reading, writing (all authoring), UsdSkel input, the schema, atomic files
  geometry/     meshes, rigid fits, masses and volume moments, COMs, deformation
  motion/       splines, loops and travel, COM curves
  transfer/     deformation transfer (Sumner & Popović 2004) and its markers
  segmentation/ near-rigid segments (Lee, Wang & Chen 2006), their match and carrying
  ground/       the ground: contacts, flight, planting, figures
  models/       the COM model's problem, the articulated model, its skeleton, the ground's terms
  solvers/      terms and constraints, the backends that hold them (admm, socp, bfgs)
  pipeline/     options, the stages, the run and its report
  cli/, viz/    the command line; plots and previews

The stage-level calls are importable from here: ``usd_retarget.retarget``,
``usd_retarget.RetargetOptions``, ``usd_retarget.transfer_stage`` and the others of
:data:`PUBLIC` (imported on first use, so ``import usd_retarget`` stays light).
"""

from __future__ import annotations

import importlib

from .version import TOOL_NAME, __version__  # noqa: F401
from .usd import schema as _schema  # noqa: E402  (registers the plugin before any stage opens)

_schema.register()

#: name -> the module that defines it
PUBLIC = {
    **dict.fromkeys(("retarget", "RetargetOptions", "RetargetResult", "transfer_stage", "segment_stage",
                     "analyze_stage", "ground_stage", "segment_animation", "analyse_animation",
                     "momentum_problem_for", "MODELS", "MODEL_METHODS"), "usd_retarget.pipeline"),
    **dict.fromkeys(("read_animation", "read_rest"), "usd_retarget.usd.reading"),
    **dict.fromkeys(("RetargetError", "StageError", "OptionError", "OutputError"), "usd_retarget.errors"),
}
__all__ = ["TOOL_NAME", "__version__", *PUBLIC]


def __getattr__(name: str):
    if name in PUBLIC:
        return getattr(importlib.import_module(PUBLIC[name]), name)
    raise AttributeError(f"module 'usd_retarget' has no attribute {name!r}")

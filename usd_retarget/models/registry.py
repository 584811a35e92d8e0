"""The models a run can use, by their --model name (the default first)."""

from __future__ import annotations

from .articulated_model import ArticulatedModel
from .com_model import ComModel

MODELS = {model.name: model for model in (ComModel(), ArticulatedModel())}

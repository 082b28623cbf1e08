"""Scoring labels against ground truth."""

from mapsam.evaluation.config import EvalConfig
from mapsam.evaluation.confusion import (
    THESIS_RULE,
    UNKNOWN_RULES,
    ConfusionMatrix,
    UnknownRule,
)

__all__ = ["THESIS_RULE", "UNKNOWN_RULES", "ConfusionMatrix", "EvalConfig", "UnknownRule"]

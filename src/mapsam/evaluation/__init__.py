"""Scoring labels against ground truth."""

from mapsam.evaluation.confusion import ConfusionMatrix

__all__ = ["ConfusionMatrix"]

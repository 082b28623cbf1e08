"""Kimera's Bayesian label fusion, stored so that a hard label touches one number per voxel.

Kimera keeps per voxel the log-probabilities L_c (initialised to log(1/C)); a measurement of
class k adds log p to L_k and log(1-p) to every other class, unnormalised. Every measurement adds
log(1-p) to all classes alike, so we keep that common part in one float per voxel (``offset``)
and the rest in units of the log-odds lam = log(p / (1-p)) (``scores``):

    L_c = log(1/C) + offset + lam * scores_c

A hard label then adds exactly 1.0 to one score (counts stay exact integers, also in float16)
and log(1-p) to the offset; the posterior softmax(L) = softmax(lam * scores) needs no offset.
Soft probabilities q generalise the same confusion model: the likelihood of class c is
p q_c + (1-p)(1-q_c), which is p / 1-p for a one-hot q.
"""

from __future__ import annotations

import math

import torch

RENORM_AT = 1024.0
"""A score reaching this is shifted down (float16 holds integers exactly only up to 2048)."""
RENORM_SHIFT = 512.0
"""How far a voxel's scores are shifted; the shift moves into its offset, so L is unchanged."""
SCORE_FLOOR = -1024.0
"""Scores are clamped here after a shift: exp(-lam * 1500) is 0 in any float, so the posterior
and the argmax are unchanged (only the exact L of hopeless classes is lost)."""


class MeasurementModel:
    """The numbers of Kimera's update for one measurement probability and class count."""

    def __init__(self, probability: float, num_classes: int) -> None:
        self.probability = probability
        self.num_classes = num_classes
        self.log_miss = math.log(1.0 - probability)
        self.log_odds = math.log(probability / (1.0 - probability))
        self.log_prior = -math.log(num_classes)

    def soft_scores(self, probs: torch.Tensor) -> torch.Tensor:
        """Per-class score increments (..., C) of a soft measurement q (..., C), in lam units."""
        p = self.probability
        like = probs.float() * (2 * p - 1) + (1 - p)  # p q + (1-p)(1-q)
        return (like.log_() - self.log_miss).div_(self.log_odds)

    def log_probs(self, scores: torch.Tensor, offset: torch.Tensor) -> torch.Tensor:
        """Kimera's unnormalised log-probabilities (..., C) from scores (..., C) and offset."""
        return scores.float() * self.log_odds + (offset.float() + self.log_prior)[..., None]

    def posterior(self, scores: torch.Tensor) -> torch.Tensor:
        """Class posterior (..., C) = softmax of the log-probabilities."""
        return torch.softmax(scores.float() * self.log_odds, dim=-1)

    def label_and_confidence(self, scores: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Argmax NYU40 id (int64, ties to the lower id) and its posterior, from scores (N, C).

        Rows that were never measured (all zero) get label 0 and confidence 0.
        """
        s = scores.float()
        top, arg = s.max(dim=-1)
        conf = torch.exp((s - top[:, None]).mul_(self.log_odds)).sum(-1).reciprocal_()
        measured = (s != 0).any(-1)
        return torch.where(measured, arg + 1, 0), torch.where(measured, conf, 0)

"""Turning SAM masks into a label image (thesis 3.3 step 5, 4.3.7).

Each mask takes the majority pseudo-label class under it (unknown pixels do not vote), except
masks of direct-assign classes (``nWm``/``nWFm``), which take their prompt's class. Masks are
painted in one order for every strategy: direct-assign masks first, then the others, each group
from largest to smallest, so that later (smaller) masks win where masks overlap. That is the
thesis' rule for grid prompting and for direct assignment; for calculated prompting the thesis
gives no order, and the same largest-to-smallest rule keeps small objects on large surfaces.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mapsam import labels as nyu40
from mapsam.refinement.config import RefineConfig
from mapsam.refinement.prompts import PlannedPrompt
from mapsam.refinement.rejection import rejection_reason
from mapsam.refinement.segmenter import MaskBatch


@dataclass
class MaskDecision:
    """What became of one prompt's mask."""

    label: int
    """Class the mask paints (0: nothing to paint)."""
    area: int
    score: float
    share: float
    """Share of the known pseudo-label pixels under the mask that carry ``label``."""
    rejected: str | None = None
    """Why it is not painted (empty, no known label under it, or a rejection test)."""
    held_back: int = 0
    """Pixels of the mask the guard kept it from painting (see guard.py)."""

    @property
    def painted(self) -> bool:
        return self.rejected is None


def label_votes(pseudo: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Pixel count of each NYU40 id under ``mask`` (unknown zeroed)."""
    votes = np.bincount(pseudo[mask], minlength=nyu40.NUM_CLASSES + 1)
    votes[nyu40.UNKNOWN] = 0
    return votes


def decide(
    batch: MaskBatch, plans: list[PlannedPrompt], pseudo: np.ndarray, cfg: RefineConfig
) -> list[MaskDecision]:
    decisions = []
    for mask, score, plan in zip(batch.masks, batch.scores, plans, strict=True):
        area = int(np.count_nonzero(mask))
        votes = label_votes(pseudo, mask)
        known = int(votes.sum())
        label = plan.label if plan.direct else int(np.argmax(votes)) if known else 0
        share = votes[label] / known if known else 0.0
        decision = MaskDecision(label, area, float(score), float(share))
        if area == 0:
            decision.rejected = "empty mask"
        elif label == nyu40.UNKNOWN:
            decision.rejected = "no known pseudo-label under the mask"
        else:
            decision.rejected = rejection_reason(mask, float(score), plan, share, cfg)
        decisions.append(decision)
    return decisions


def paint_order(decisions: list[MaskDecision], plans: list[PlannedPrompt]) -> list[int]:
    """Indices of painted masks: direct-assign first, then by decreasing area (stable)."""
    painted = [i for i, d in enumerate(decisions) if d.painted]
    return sorted(painted, key=lambda i: (not plans[i].direct, -decisions[i].area))


def paint(
    masks: np.ndarray, decisions: list[MaskDecision], order: list[int], shape: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray]:
    """Painted labels (uint8, 0 where uncovered) and the index of the mask that won each pixel
    (int32, -1 where uncovered)."""
    labels = np.zeros(shape, np.uint8)
    winner = np.full(shape, -1, np.int32)
    for i in order:
        labels[masks[i]] = decisions[i].label
        winner[masks[i]] = i
    return labels, winner

"""Beyond the thesis (its future work): keep the map's label where SAM is unsure or disagrees.

Each test is a switch in :class:`~mapsam.refinement.config.RefineConfig`, off (``None``) by
default until measured. A rejected mask is simply not painted, so its pixels keep whatever
the fill gives them (the pseudo-label under ``erd``).
"""

from __future__ import annotations

import numpy as np

from mapsam.errors import InputError
from mapsam.refinement.config import RefineConfig
from mapsam.refinement.prompts import PlannedPrompt


def component_coverage(mask: np.ndarray, plan: PlannedPrompt) -> float | None:
    """Share of the prompting component's pixels the mask covers (None for grid prompts)."""
    comp = plan.component
    if comp is None:
        return None
    return float(np.count_nonzero(mask[comp.window] & comp.pixels)) / comp.area


def rejection_reason(
    mask: np.ndarray, score: float, plan: PlannedPrompt, share: float, cfg: RefineConfig
) -> str | None:
    """Why the mask is rejected, or None to keep it.

    ``share`` is the fraction of the known pseudo-label pixels under the mask that carry the
    label the mask would paint: a low share means the mask spans many labels.
    """
    if cfg.min_predicted_iou is not None and score < cfg.min_predicted_iou:
        return f"predicted IoU {score:.3f} < {cfg.min_predicted_iou}"
    if cfg.min_component_coverage is not None:
        coverage = component_coverage(mask, plan)
        if coverage is not None and coverage < cfg.min_component_coverage:
            return f"covers {coverage:.3f} of its component < {cfg.min_component_coverage}"
    if cfg.min_majority_share is not None and share < cfg.min_majority_share:
        return f"label share {share:.3f} of the pseudo-label under it < {cfg.min_majority_share}"
    return None


def check_confidence(confidence: np.ndarray, shape: tuple[int, int], what: str) -> np.ndarray:
    """The map's per-pixel confidence as float32, the pseudo-label's shape, finite."""
    confidence = np.asarray(confidence, dtype=np.float32)
    if confidence.shape != shape:
        raise InputError(
            f"{what}: confidence is {confidence.shape[1::-1]} but the pseudo-label is "
            f"{shape[1]}x{shape[0]} (width x height)"
            if confidence.ndim == 2
            else f"{what}: confidence must be an HxW image, got shape {confidence.shape}"
        )
    if not np.isfinite(confidence).all():
        raise InputError(f"{what}: confidence holds inf or NaN")
    return confidence


def gate_by_confidence(
    refined: np.ndarray, pseudo: np.ndarray, confidence: np.ndarray, threshold: float
) -> np.ndarray:
    """SAM's label where the map is unsure (confidence < threshold), the map's elsewhere."""
    return np.where(confidence < threshold, refined, pseudo).astype(np.uint8)

"""Smoothing a rendered frame: a Gaussian blur of the 40-class posterior before the argmax.

The thesis' ray-casting code blurs the rendered class probabilities (sigma 1 px) before it
takes each pixel's argmax, which removes isolated wrong pixels and straightens jagged class
borders. Here the blur runs on the full 40-class posterior (not a top-k summary of it), with
mirrored image borders; pixels where no labelled surface was hit carry a zero posterior, so
they pull nothing, and they stay unknown: smoothing re-decides labels, it never adds any.
"""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np

from mapsam.errors import InputError
from mapsam.mapping.config import check_sigma
from mapsam.mapping.raycast import RenderResult


def smooth_render(result: RenderResult, sigma: float) -> RenderResult:
    """``result`` with label and confidence taken from its posterior blurred by ``sigma`` px.

    Needs ``result.probs``; the returned probs are the blurred ones. ``sigma`` 0 returns
    ``result`` unchanged. Ties go to the lower NYU40 id, as the unsmoothed argmax does.
    """
    if check_sigma(sigma) == 0:
        return result
    if result.probs is None:
        raise InputError("smoothing needs the rendered posterior (render with_probs)")
    blurred = cv2.GaussianBlur(result.probs, (0, 0), sigma, borderType=cv2.BORDER_REFLECT_101)
    blurred = blurred.reshape(result.probs.shape)  # cv2 drops a trailing axis of length 1
    labelled = result.label > 0
    best = blurred.argmax(-1)
    top = np.take_along_axis(blurred, best[..., None], -1)[..., 0]
    total = blurred.sum(-1)
    label = np.where(labelled, best + 1, 0).astype(np.uint8)
    confidence = np.where(labelled, top / np.maximum(total, 1e-30), 0).astype(np.float32)
    return replace(result, label=label, confidence=confidence, probs=blurred)

"""Near-correct labels made from GT, as a coarse map or a grown object would get them wrong:
what refinement must repair without spoiling the rest (``mapsam bench refine-guard``, tests)."""

from __future__ import annotations

import cv2
import numpy as np
from scipy import ndimage

from mapsam import labels as nyu40

BACKGROUND = tuple(nyu40.ID[n] for n in ("wall", "floor", "ceiling"))
"""Classes the grown objects spread over in ``dilate10``, with the scene's most frequent one."""
DOWNSAMPLE = 16
GROW_PX = 10


def blocky(labels: np.ndarray, factor: int = 8) -> np.ndarray:
    """``labels`` downsampled by ``factor`` and upsampled back (nearest): a coarse pseudo-label."""
    h, w = labels.shape
    small = cv2.resize(
        labels, (max(1, w // factor), max(1, h // factor)), interpolation=cv2.INTER_NEAREST
    )
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_NEAREST)


def dilate_objects(
    gt: np.ndarray, radius: float = GROW_PX, background: tuple[int, ...] = BACKGROUND
) -> np.ndarray:
    """``gt`` with every ``background`` pixel within ``radius`` px of an object taking the
    nearest object pixel's class (objects: known classes other than ``background``)."""
    objects = (gt > 0) & ~np.isin(gt, background)
    if not objects.any():
        return gt.copy()
    dist, (rows, cols) = ndimage.distance_transform_edt(~objects, return_indices=True)
    grow = np.isin(gt, background) & (dist <= radius)
    return np.where(grow, gt[rows, cols], gt).astype(np.uint8)

"""Labels for pixels no SAM mask covers (thesis 4.3.2).

``erd`` ("ereditary") copies the pseudo-label, the thesis' choice. ``max`` gives each connected
uncovered region the majority of the mask labels on its one-pixel border; the thesis found it
worse, since SAM tends to leave object edges uncovered and their surroundings are the wrong
objects. A region with no labelled border keeps the pseudo-label.
"""

from __future__ import annotations

import cv2
import numpy as np

from mapsam import labels as nyu40


def fill_uncovered(
    painted: np.ndarray, covered: np.ndarray, pseudo: np.ndarray, method: str
) -> np.ndarray:
    """``painted`` labels where ``covered``, the ``method``'s labels elsewhere."""
    out = np.where(covered, painted, pseudo).astype(np.uint8)
    if method == "erd" or covered.all() or not covered.any():
        return out
    count, regions, stats, _ = cv2.connectedComponentsWithStats(
        (~covered).astype(np.uint8), connectivity=8
    )
    h, w = covered.shape
    ring_kernel = np.ones((3, 3), np.uint8)
    for k in range(1, count):
        x, y, bw, bh = stats[k, :4]
        window = (
            slice(max(y - 1, 0), min(y + bh + 1, h)),
            slice(max(x - 1, 0), min(x + bw + 1, w)),
        )
        region = (regions[window] == k).astype(np.uint8)
        ring = (cv2.dilate(region, ring_kernel) > 0) & covered[window]
        votes = np.bincount(painted[window][ring], minlength=nyu40.NUM_CLASSES + 1)
        votes[nyu40.UNKNOWN] = 0
        if votes.any():
            out[window][region > 0] = int(np.argmax(votes))
    return out

"""The colour check: a pixel SAM relabels keeps its new label only if it looks like it.

The guard (guard.py) decides from the pseudo-label's shapes which masks may repaint what; it
cannot see the photograph. On real photographs SAM's outline of one object often runs a few
pixels into a neighbour whose pseudo-label border was right (a bag of pipe cleaners over the
book leaning on it, a shelf mask over a box's dark side), and a share threshold that stops
those also stops the large corrections coarse labels need. The colour image settles it: a
relabelled pixel that is nearer in colour to the unchanged pixels of the class it had than to
those of the class it gets, both taken from a band around the change, goes back to the
pseudo-label. A border that SAM moved onto the object's real edge passes (the pixels it
gained look like the new class's pixels beside them); a mask that leaks over a neighbour does
not. No threshold is fitted: nearer is nearer. Where either class has too few unchanged
pixels near the change there is no evidence and SAM's label stands.
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from mapsam import labels as nyu40

MIN_REFERENCE = 10
"""Unchanged pixels of a class near a change below which the change is not judged."""
SAMPLES = 256
"""Reference pixels per class and change (a deterministic sample): enough for the colours of
a textured object, few enough for a fast nearest-neighbour query."""


def smoothed_lab(rgb: np.ndarray) -> np.ndarray:
    """The image in CIELAB (perceptual distances), lightly blurred against sensor noise."""
    lab = cv2.cvtColor(rgb, cv2.COLOR_RGB2LAB).astype(np.float32)
    return cv2.GaussianBlur(lab, (0, 0), 1.0)


def colour_supported(
    lab: np.ndarray, pseudo: np.ndarray, refined: np.ndarray, band: float
) -> np.ndarray:
    """``refined`` with every relabelled pixel whose colour is nearer its old class's unchanged
    pixels (within ``band`` px of the change) than its new class's set back to ``pseudo``.

    ``lab`` is :func:`smoothed_lab` of the frame at the labels' size. Unknown pixels on either
    side are not changes (filling a hole moves no border). Isolated reverted pixels are dropped
    (an opening by a 3x3 square), so the result has no speckle.
    """
    changed = (refined != pseudo) & (pseudo != nyu40.UNKNOWN) & (refined != nyu40.UNKNOWN)
    pieces, n = ndimage.label(changed)
    if not n:
        return refined
    radius = max(1, round(band))
    unchanged = ~changed
    revert = np.zeros(changed.shape, bool)
    rng = np.random.default_rng(0)
    h, w = changed.shape
    for k, box in enumerate(ndimage.find_objects(pieces), 1):
        win = (
            slice(max(box[0].start - radius, 0), min(box[0].stop + radius, h)),
            slice(max(box[1].start - radius, 0), min(box[1].stop + radius, w)),
        )
        piece = pieces[win] == k
        old, new = pseudo[win], refined[win]
        pairs = np.unique(old[piece].astype(np.int64) * 256 + new[piece])
        near = ndimage.binary_dilation(piece, iterations=radius) & unchanged[win]
        colours = lab[win]
        for pair in pairs:
            was, now = divmod(int(pair), 256)
            moved = piece & (old == was) & (new == now)
            refs = [near & (old == c) for c in (was, now)]
            if min(int(np.count_nonzero(r)) for r in refs) < MIN_REFERENCE:
                continue
            query = colours[moved]
            d_was, d_now = (_nearest(colours[r], query, rng) for r in refs)
            back = np.zeros_like(moved)
            back[moved] = d_was < d_now
            revert[win] |= back
    revert = ndimage.binary_opening(revert, structure=np.ones((3, 3), bool))
    if not revert.any():
        return refined
    out = refined.copy()
    out[revert] = pseudo[revert]
    return out


def _nearest(reference: np.ndarray, query: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    if len(reference) > SAMPLES:
        reference = reference[rng.choice(len(reference), SAMPLES, replace=False)]
    return cKDTree(reference).query(query)[0]

"""The guard: a mask may not repaint most of another object that it only partly covers.

Refining near-correct labels can make them worse: one large background mask, painted first,
runs over a thin object, and the object's own mask (painted later, so winning where the two
overlap) covers that object only in part; the rest of the object turns into background. The
pseudo-label cannot tell that from a mask correcting a label that bled over the background, so
the guard leaves the pseudo-label in charge of what it cannot judge: a mask keeps its hands off
every pseudo-label component of another class of which it would cover more than
``guard_share`` but less than ``guard_whole``. Below ``guard_share`` a mask only moves a
border; from ``guard_whole`` on it covers the component as a whole (a wrong blob inside the
mask's object), and repaints it. Held-back pixels are painted by other masks or filled as if
no mask covered them. Components are the ones calculated prompting aims at (the class's
pixels, grouped by the dilation), for either strategy.
"""

from __future__ import annotations

import numpy as np

from mapsam.refinement.components import find_components
from mapsam.refinement.config import RefineConfig
from mapsam.refinement.fusion import MaskDecision


class ComponentIndex:
    """Which pseudo-label component holds each pixel, and each component's class and area."""

    def __init__(self, pseudo: np.ndarray, dilation: int) -> None:
        comps = find_components(pseudo, dilation)
        self.ids = np.full(pseudo.shape, -1, np.int32)
        for k, comp in enumerate(comps):
            self.ids[comp.window][comp.pixels] = k
        self.labels = np.array([c.label for c in comps], np.int64)
        self.areas = np.array([c.area for c in comps], np.int64)

    def held_back(self, mask: np.ndarray, label: int, share: float, whole: float) -> np.ndarray:
        """The pixels of ``mask`` in the other-class components it covers a guarded share of."""
        covered = np.bincount(self.ids[mask] + 1, minlength=len(self.areas) + 1)[1:]
        fraction = covered / np.maximum(self.areas, 1)
        guarded = np.flatnonzero((fraction > share) & (fraction < whole) & (self.labels != label))
        if not guarded.size:
            return np.zeros_like(mask)
        return mask & np.isin(self.ids, guarded)


def guard_masks(
    masks: np.ndarray, decisions: list[MaskDecision], pseudo: np.ndarray, cfg: RefineConfig
) -> np.ndarray:
    """The masks as they will be painted (``masks`` itself when nothing is held back); counts
    each painted mask's held-back pixels in its decision."""
    if cfg.guard_share is None or not any(d.painted for d in decisions):
        return masks
    index = ComponentIndex(pseudo, cfg.dilation)
    out = masks
    for i, decision in enumerate(decisions):
        if not decision.painted:
            continue
        held = index.held_back(masks[i], decision.label, cfg.guard_share, cfg.guard_whole)
        decision.held_back = int(np.count_nonzero(held))
        if decision.held_back:
            if out is masks:
                out = masks.copy()
            out[i] &= ~held
    return out

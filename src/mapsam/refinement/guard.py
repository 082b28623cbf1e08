"""The guard: a mask may not repaint another object that it does not plainly correct.

Refining near-correct labels can make them worse, in ways seen on real and generated frames:
a large background mask, painted first, runs over part of a thin object that the object's own
mask (painted later, so winning where they overlap) covers only in part; a mask prompted by
one object takes the majority label of a neighbour it also covers (a bookshelf mask labelled
books, a blinds mask labelled window) and repaints the object; and a large mask that covers a
small object whole repaints it. The pseudo-label alone cannot tell these from corrections, so
the guard lets a mask labelled L repaint a pseudo-label component of another class only where
that is plainly a correction:

- the mask covers at most ``guard_share`` of the component: it moves a border; or
- the mask swallows the component: covers it whole (``guard_whole``), and the component is a
  minor part of the mask (at most ``guard_minor`` of its pixels), as a wrong blob inside the
  mask's object is. A component whose own prompt's mask did not swallow it (SAM, asked about
  it, kept it as an object of its own or as a large part of another) is never swallowed.

Otherwise the mask keeps off the component's pixels, which other masks may paint or the fill
labels as if no mask covered them. Components are the ones calculated prompting aims at (the
class's pixels, grouped by the dilation), for either strategy.
"""

from __future__ import annotations

import numpy as np

from mapsam.refinement.components import Component, find_components
from mapsam.refinement.config import RefineConfig
from mapsam.refinement.fusion import MaskDecision
from mapsam.refinement.prompts import PlannedPrompt


class ComponentIndex:
    """Which pseudo-label component holds each pixel, and each component's class and area."""

    def __init__(self, pseudo: np.ndarray, dilation: int) -> None:
        comps = find_components(pseudo, dilation)
        self.ids = np.full(pseudo.shape, -1, np.int32)
        for k, comp in enumerate(comps):
            self.ids[comp.window][comp.pixels] = k
        self.labels = np.array([c.label for c in comps], np.int64)
        self.areas = np.array([c.area for c in comps], np.int64)
        self.swallowable = np.ones(len(comps), bool)
        """False for components their own prompt's mask kept as an object (see the module)."""

    def id_of(self, comp: Component) -> int:
        xs, ys = comp.coordinates()
        return int(self.ids[ys[0], xs[0]])

    def coverage(self, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per component: the share of it under ``mask``, and its share of ``mask``'s pixels."""
        covered = np.bincount(self.ids[mask] + 1, minlength=len(self.areas) + 1)[1:]
        return covered / np.maximum(self.areas, 1), covered / max(int(np.count_nonzero(mask)), 1)

    def swallowed(self, mask: np.ndarray, cfg: RefineConfig) -> np.ndarray:
        """Per component: whether ``mask`` covers it whole as a minor part of the mask."""
        return _swallowed(*self.coverage(mask), cfg)

    def held_back(self, mask: np.ndarray, label: int, cfg: RefineConfig) -> np.ndarray:
        """The pixels of ``mask`` in the other-class components it may not repaint."""
        of_component, of_mask = self.coverage(mask)
        border = of_component <= cfg.guard_share
        swallowed = _swallowed(of_component, of_mask, cfg) & self.swallowable
        guarded = ~border & ~swallowed & (self.labels != label)
        held = np.zeros_like(mask)
        if guarded.any():
            held[mask] = np.concatenate([[False], guarded])[self.ids[mask] + 1]
        return held


def _swallowed(of_component: np.ndarray, of_mask: np.ndarray, cfg: RefineConfig) -> np.ndarray:
    return (of_component >= cfg.guard_whole) & (of_mask <= cfg.guard_minor)


def guard_masks(
    masks: np.ndarray,
    decisions: list[MaskDecision],
    plans: list[PlannedPrompt],
    pseudo: np.ndarray,
    cfg: RefineConfig,
) -> np.ndarray:
    """The masks as they will be painted (``masks`` itself when nothing is held back); counts
    each painted mask's held-back pixels in its decision."""
    if cfg.guard_share is None or not any(d.painted for d in decisions):
        return masks
    index = ComponentIndex(pseudo, cfg.dilation)
    for mask, decision, plan in zip(masks, decisions, plans, strict=True):
        # a voted label is SAM's evidence about the component it was aimed at
        if plan.component is not None and decision.painted and not plan.direct:
            k = index.id_of(plan.component)
            own = decision.label == plan.label
            index.swallowable[k] = not own and bool(index.swallowed(mask, cfg)[k])
    out = masks
    for i, decision in enumerate(decisions):
        if not decision.painted:
            continue
        held = index.held_back(masks[i], decision.label, cfg)
        decision.held_back = int(np.count_nonzero(held))
        if decision.held_back:
            if out is masks:
                out = masks.copy()
            out[i] &= ~held
    return out

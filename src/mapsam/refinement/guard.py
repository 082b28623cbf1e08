"""The guard: a mask may not repaint another object that it does not plainly correct.

Refining near-correct labels can make them worse, in ways seen on real and generated frames:
a large background mask, painted first, runs over part of a thin object that the object's own
mask (painted later, so winning where they overlap) covers only in part; a mask prompted by
one object takes the majority label of a neighbour it also covers (a bookshelf mask labelled
books, a blinds mask labelled window) and repaints the object; a large mask that covers a
small object whole repaints it; and a neighbour's mask that leaks a little onto a thin object
(a door mask over the bookshelf's side panel) repaints a strip of it, which is a small share of
the object but all of the panel. The pseudo-label alone cannot tell these from corrections, so
the guard lets a mask labelled L repaint a pseudo-label component of another class only where
that is plainly a correction:

- the mask covers at most ``guard_share`` of the component: it moves a border; or
- the mask swallows the component: covers it whole (``guard_whole``), and the component is a
  minor part of the mask (at most ``guard_minor`` of its pixels), as a wrong blob inside the
  mask's object is. A component whose own prompt's mask did not swallow it (SAM, asked about
  it, kept it as an object of its own or as a large part of another) is never swallowed.

Two limits on border moves, since a border move is only plain where SAM does not contradict it:

- a border moves only off the pixels that the component's own prompt's mask leaves out. Where
  that mask covers a pixel, SAM, asked about the component, took the pixel into its object; a
  second mask claiming it disagrees with that answer, and the pseudo-label settles it. Masks of
  direct-assign classes are no such answer (they take their class whatever they cover).
- a mask that took another label than its prompt's class moves no border at all: SAM's object
  under the prompt is mostly a neighbour, so which object it outlines is unclear.

Limits in pseudo-label pixels, from real frames, where the pseudo-label is
right but SAM's outlines of neighbouring objects disagree with it by a strip of a few pixels:

- with ``guard_depth`` (off by default), a border moves at most that many px into a component
  (from the pseudo-label's edges): a plain correction moves a border a little.
- with ``guard_rim`` (1 px by default), a mask that lies around a component (covers at least
  ``guard_whole`` of it, as the background's mask does when its prompt box spans the image)
  takes the component's unclaimed rim, ``guard_rim`` px deep, if the component's own mask
  took its class: SAM, asked about the component,
  outlined it without the rim, and the mask around it says what the rim is. Without this, a
  component that any mask covers whole keeps every pixel the pseudo-label gave it.

Otherwise the mask keeps off those pixels, which other masks may paint or the fill labels as
if no mask covered them. Components are the ones calculated prompting aims at (the class's
pixels, grouped by the dilation), for either strategy; grid prompts aim at none, so for them
only the share and swallow rules apply.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from mapsam.refinement.components import Component, find_components
from mapsam.refinement.config import RefineConfig
from mapsam.refinement.fusion import MaskDecision
from mapsam.refinement.prompts import PlannedPrompt


class ComponentIndex:
    """Which pseudo-label component holds each pixel, and each component's class and area."""

    def __init__(
        self,
        pseudo: np.ndarray,
        dilation: int,
        depth: float | None = None,
        rim: float | None = None,
    ) -> None:
        comps = find_components(pseudo, dilation)
        self.ids = np.full(pseudo.shape, -1, np.int32)
        for k, comp in enumerate(comps):
            self.ids[comp.window][comp.pixels] = k
        self.labels = np.array([c.label for c in comps], np.int64)
        self.areas = np.array([c.area for c in comps], np.int64)
        self.swallowable = np.ones(len(comps), bool)
        """False for components their own prompt's mask kept as an object (see the module)."""
        self.answered = np.zeros(len(comps), bool)
        """True for components whose own prompt's mask took their class: its outline is SAM's."""
        self.claimed = np.zeros(pseudo.shape, bool)
        """Pixels that their own component's prompt's mask covers: no border moves over them."""
        self.deep = _deeper_than(pseudo, depth)
        """Pixels farther than ``guard_depth`` from any other label: no border moves over them."""
        self.rim = rim
        self.past_rim = _deeper_than(pseudo, rim)
        """Pixels farther than ``guard_rim`` from any other label: no rim is taken there."""

    def id_of(self, comp: Component) -> int:
        xs, ys = comp.coordinates()
        return int(self.ids[ys[0], xs[0]])

    def claim(self, comp: Component, mask: np.ndarray) -> None:
        """Record that ``mask``, prompted by ``comp``, covers these of its pixels."""
        self.claimed[comp.window] |= comp.pixels & mask[comp.window]

    def coverage(self, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per component: the share of it under ``mask``, and its share of ``mask``'s pixels."""
        covered = np.bincount(self.ids[mask] + 1, minlength=len(self.areas) + 1)[1:]
        return covered / np.maximum(self.areas, 1), covered / max(int(np.count_nonzero(mask)), 1)

    def swallowed(self, mask: np.ndarray, cfg: RefineConfig) -> np.ndarray:
        """Per component: whether ``mask`` covers it whole as a minor part of the mask."""
        return _swallowed(*self.coverage(mask), cfg)

    def held_back(
        self, mask: np.ndarray, label: int, cfg: RefineConfig, moves_borders: bool = True
    ) -> np.ndarray:
        """The pixels of ``mask`` in other-class components that it may not repaint: those of
        components it neither swallows nor moves a border of, and claimed ones of the latter."""
        of_component, of_mask = self.coverage(mask)
        other = self.labels != label
        swallowed = _swallowed(of_component, of_mask, cfg) & self.swallowable
        border = (of_component <= cfg.guard_share) & other & ~swallowed & moves_borders
        # a component SAM outlined loses its unclaimed rim to a mask that lies around it
        around = of_component >= cfg.guard_whole
        rim = around & other & ~swallowed & ~border & self.answered & moves_borders
        if self.rim is None:
            rim[:] = False
        guarded = ~border & ~swallowed & ~rim & other
        ids = self.ids[mask] + 1  # 0: no component
        in_guarded = np.concatenate([[False], guarded])[ids]
        in_border = np.concatenate([[False], border])[ids]
        in_rim = np.concatenate([[False], rim])[ids]
        claimed = self.claimed[mask]
        held = np.zeros_like(mask)
        held[mask] = (
            in_guarded
            | (in_border & (claimed | self.deep[mask]))
            | (in_rim & (claimed | self.past_rim[mask]))
        )
        return held


def _deeper_than(labels: np.ndarray, depth: float | None) -> np.ndarray:
    """Pixels whose distance to the nearest pixel of another label exceeds ``depth`` (None:
    none)."""
    if depth is None:
        return np.zeros(labels.shape, bool)
    edge = np.zeros(labels.shape, bool)
    edge[1:] |= labels[1:] != labels[:-1]
    edge[:-1] |= labels[:-1] != labels[1:]
    edge[:, 1:] |= labels[:, 1:] != labels[:, :-1]
    edge[:, :-1] |= labels[:, :-1] != labels[:, 1:]
    if not edge.any():
        return np.ones(labels.shape, bool)
    return ndimage.distance_transform_edt(~edge) > depth


def _swallowed(of_component: np.ndarray, of_mask: np.ndarray, cfg: RefineConfig) -> np.ndarray:
    return (of_component >= cfg.guard_whole) & (of_mask <= cfg.guard_minor)


def guard_masks(
    masks: np.ndarray,
    decisions: list[MaskDecision],
    plans: list[PlannedPrompt],
    pseudo: np.ndarray,
    cfg: RefineConfig,
    label_scale: float = 1.0,
) -> np.ndarray:
    """The masks as they will be painted (``masks`` itself when nothing is held back); counts
    each painted mask's held-back pixels in its decision. ``pseudo`` is at the SAM size,
    ``label_scale`` times the pseudo-label's, in whose pixels ``guard_depth`` counts."""
    if cfg.guard_share is None or not any(d.painted for d in decisions):
        return masks
    depth, rim = (None if d is None else d * label_scale for d in (cfg.guard_depth, cfg.guard_rim))
    index = ComponentIndex(pseudo, cfg.dilation, depth, rim)
    for mask, decision, plan in zip(masks, decisions, plans, strict=True):
        # a voted label is SAM's evidence about the component it was aimed at
        if plan.component is not None and decision.painted and not plan.direct:
            k = index.id_of(plan.component)
            own = decision.label == plan.label
            index.swallowable[k] = not own and bool(index.swallowed(mask, cfg)[k])
            index.answered[k] = own
            index.claim(plan.component, mask)
    out = masks
    for i, (decision, plan) in enumerate(zip(decisions, plans, strict=True)):
        if not decision.painted:
            continue
        took_other = plan.component is not None and not plan.direct and decision.label != plan.label
        held = index.held_back(masks[i], decision.label, cfg, moves_borders=not took_other)
        decision.held_back = int(np.count_nonzero(held))
        if decision.held_back:
            if out is masks:
                out = masks.copy()
            out[i] &= ~held
    return out

"""Refining one pseudo-label: prompts -> masks -> fused labels -> fill, at the SAM input size.

Sizes: SAM sees the colour image resized to ``sam_size`` (default: the pseudo-label's size;
320x240 and ScanNet's full 1296x968 both work). The pseudo-label is resized (nearest) to that
size, prompts and masks live there, and the refined label comes back at the pseudo-label's own
size, so it drops in wherever the pseudo-label was used. The colour image and the pseudo-label
may differ in size only by a common scale (same aspect ratio within 1%).

:func:`prepare_frame` embeds a frame once; :func:`refine` may then run any number of strategies
and presets on the same :class:`FramePredictor`. Over a sequence of frames,
:func:`mapsam.refinement.encoder_pipeline.refine_frames` embeds the next frame while this one
decodes.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from mapsam import labels as nyu40
from mapsam.camera import Size, check_same_aspect, format_size
from mapsam.errors import InputError
from mapsam.refinement.calculated import calculated_prompts
from mapsam.refinement.colour_support import colour_supported, smoothed_lab
from mapsam.refinement.config import RefineConfig, StrategyOptions, preset_string
from mapsam.refinement.embedding_cache import EmbeddingCache
from mapsam.refinement.fill import fill_uncovered
from mapsam.refinement.fusion import MaskDecision, decide, paint, paint_order
from mapsam.refinement.grid import grid_prompts
from mapsam.refinement.guard import guard_masks
from mapsam.refinement.prompts import PlannedPrompt
from mapsam.refinement.rejection import check_confidence, gate_by_confidence
from mapsam.refinement.segmenter import FramePredictor, PromptableSegmenter, check_rgb


def _size_of(image: np.ndarray) -> Size:
    return (image.shape[1], image.shape[0])


def resize_rgb(rgb: np.ndarray, size: Size) -> np.ndarray:
    if _size_of(rgb) == size:
        return rgb
    shrink = size[0] < rgb.shape[1]
    return cv2.resize(rgb, size, interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


def resize_labels(labels: np.ndarray, size: Size) -> np.ndarray:
    if _size_of(labels) == size:
        return labels
    return cv2.resize(labels, size, interpolation=cv2.INTER_NEAREST)


def prepare_frame(
    segmenter: PromptableSegmenter,
    rgb: np.ndarray,
    size: Size | None = None,
    cache: EmbeddingCache | None = None,
) -> FramePredictor:
    """Embed ``rgb`` at ``size`` (default: as it is), through ``cache`` when given."""
    rgb = resize_rgb(check_rgb(rgb, "colour image"), size or _size_of(rgb))
    start = time.perf_counter()
    if cache is None:
        embedding, hit = segmenter.embed(rgb), False
    else:
        embedding, hit = cache.embed(segmenter, rgb)
    seconds = 0.0 if hit else time.perf_counter() - start
    return FramePredictor(segmenter, embedding, rgb, encoder_seconds=seconds)


@dataclass
class RefineResult:
    """A refined label image and everything needed to see how it came about."""

    labels: np.ndarray
    """uint8 NYU40 ids at the pseudo-label's size."""
    cfg: RefineConfig
    options: StrategyOptions
    """``cfg``'s preset and overrides, resolved."""
    plans: list[PlannedPrompt]
    decisions: list[MaskDecision]
    winner: np.ndarray
    """int32 at the SAM input size: index of the mask that labelled each pixel, -1 = fill."""
    seconds: dict[str, float] = field(default_factory=dict)
    """prompts, decoder, fusion; encoder too from :func:`refine_image` (0 on a cache hit)."""
    colour_reverted: int = 0
    """Pixels at the SAM size the colour check gave back to the pseudo-label."""

    def record(self) -> dict[str, Any]:
        """JSON-ready account of every prompt and mask, for debugging a frame."""
        won = np.bincount(self.winner.ravel() + 1, minlength=len(self.plans) + 1)
        prompts = []
        for i, (plan, d) in enumerate(zip(self.plans, self.decisions, strict=True)):
            comp = plan.component
            prompts.append(
                {
                    "index": i,
                    "class": nyu40.NAMES[plan.label] if plan.label else None,
                    "point": list(plan.prompt.point) if plan.prompt.point else None,
                    "box": list(plan.prompt.box) if plan.prompt.box else None,
                    "component_area": comp.area if comp is not None else None,
                    "direct": plan.direct,
                    "mask_area": d.area,
                    "score": round(d.score, 4),
                    "label": nyu40.NAMES[d.label],
                    "label_share": round(d.share, 4),
                    "rejected": d.rejected,
                    "held_back": d.held_back,
                    "pixels_won": int(won[i + 1]),
                }
            )
        return {
            "strategy": self.cfg.strategy,
            "options": preset_string(self.options),
            "sam_size": format_size(_size_of(self.winner)),
            "label_size": format_size(_size_of(self.labels)),
            "prompts": prompts,
            "pixels_from_masks": int(self.winner.size - won[0]),
            "pixels_filled": int(won[0]),
            "pixels_colour_reverted": self.colour_reverted,
            "ms": {k: round(1000 * v, 2) for k, v in self.seconds.items()},
        }


def plan_prompts(
    pseudo_sam: np.ndarray, cfg: RefineConfig, options: StrategyOptions
) -> list[PlannedPrompt]:
    if cfg.strategy == "calc":
        return calculated_prompts(pseudo_sam, cfg, options)
    return grid_prompts(_size_of(pseudo_sam), cfg.grid_spacing)


def refine(
    predictor: FramePredictor,
    pseudo: np.ndarray,
    cfg: RefineConfig,
    confidence: np.ndarray | None = None,
    options: StrategyOptions | None = None,
) -> RefineResult:
    """Refine ``pseudo`` with the frame embedded in ``predictor``.

    ``confidence`` (the map's per-pixel confidence at the pseudo-label's size) is used only
    with ``cfg.confidence_threshold``. ``options`` are ``cfg.options()``, resolved once by a
    caller that refines many frames (default: resolved here).
    """
    options = options or cfg.options()
    pseudo = nyu40.check_label_image(pseudo, "pseudo-label")
    size = predictor.size
    check_same_aspect(_size_of(pseudo), size, "pseudo-label and image")
    if cfg.sam_size is not None and tuple(cfg.sam_size) != size:
        raise InputError(
            f"sam_size {format_size(cfg.sam_size)}: the frame was embedded at {format_size(size)}"
        )
    if cfg.confidence_threshold is not None:
        if confidence is None:
            raise InputError("confidence_threshold is set but no confidence map was given")
        confidence = check_confidence(confidence, pseudo.shape, "pseudo-label")
    t0 = time.perf_counter()
    pseudo_sam = resize_labels(pseudo, size)
    plans = plan_prompts(pseudo_sam, cfg, options)
    t1 = time.perf_counter()
    decoded_before = predictor.decoder_seconds
    batch = predictor.predict([p.prompt for p in plans])
    t2 = time.perf_counter()
    decisions = decide(batch, plans, pseudo_sam, cfg)
    masks = guard_masks(batch.masks, decisions, plans, pseudo_sam, cfg, size[0] / pseudo.shape[1])
    painted, winner = paint(masks, decisions, paint_order(decisions, plans), pseudo_sam.shape)
    labels = fill_uncovered(painted, winner >= 0, pseudo_sam, options.fill)
    colour_reverted = 0
    if cfg.guard_colour is not None:
        checked = colour_supported(
            smoothed_lab(predictor.image), pseudo_sam, labels, cfg.guard_colour * size[0]
        )
        colour_reverted = int(np.count_nonzero(checked != labels))
        labels = checked
    labels = resize_labels(labels, _size_of(pseudo))
    if cfg.confidence_threshold is not None:
        labels = gate_by_confidence(labels, pseudo, confidence, cfg.confidence_threshold)
    t3 = time.perf_counter()
    seconds = {
        "prompts": t1 - t0,
        "decoder": predictor.decoder_seconds - decoded_before,
        "fusion": t3 - t2,
    }
    return RefineResult(labels, cfg, options, plans, decisions, winner, seconds, colour_reverted)


def embed_for_refining(
    segmenter: PromptableSegmenter,
    rgb: np.ndarray,
    pseudo: np.ndarray,
    cfg: RefineConfig,
    cache: EmbeddingCache | None = None,
) -> FramePredictor:
    """The frame embedded at the size ``refine`` will use for ``pseudo`` under ``cfg``."""
    rgb = check_rgb(rgb, "colour image")
    pseudo = nyu40.check_label_image(pseudo, "pseudo-label")
    check_same_aspect(_size_of(rgb), _size_of(pseudo), "colour image and pseudo-label")
    return prepare_frame(segmenter, rgb, cfg.sam_input_size(_size_of(pseudo)), cache)


def refine_image(
    segmenter: PromptableSegmenter,
    rgb: np.ndarray,
    pseudo: np.ndarray,
    cfg: RefineConfig,
    confidence: np.ndarray | None = None,
    cache: EmbeddingCache | None = None,
    options: StrategyOptions | None = None,
) -> RefineResult:
    """Embed and refine one frame (``cfg.sam_size`` or the pseudo-label's size)."""
    predictor = embed_for_refining(segmenter, rgb, pseudo, cfg, cache)
    result = refine(predictor, pseudo, cfg, confidence, options)
    result.seconds["encoder"] = predictor.encoder_seconds
    return result

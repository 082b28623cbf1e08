"""The colour check: relabelled pixels keep their new label only where the photograph agrees."""

from __future__ import annotations

import numpy as np

from mapsam import labels as nyu40
from mapsam.refinement import (
    ImageEmbedding,
    MaskBatch,
    PromptableSegmenter,
    RefineConfig,
    refine_image,
)
from mapsam.refinement.colour_support import colour_supported, smoothed_lab

BOOK, SHELF = nyu40.ID["books"], nyu40.ID["shelves"]
H, W, EDGE = 24, 48, 24
"""A red book left of column EDGE, a blue shelf right of it."""


class TwoMasks(PromptableSegmenter):
    """SAM that answers a prompt left of the edge with ``book`` and any other with its inverse."""

    model_id = "two-masks"

    def __init__(self, book: np.ndarray) -> None:
        self.book = book

    def embed(self, rgb: np.ndarray) -> ImageEmbedding:
        return ImageEmbedding(self.model_id, (rgb.shape[1], rgb.shape[0]), {"x": rgb[..., 0]})

    def predict(self, embedding, prompts) -> MaskBatch:
        def left(p) -> bool:
            return (p.point[0] if p.point is not None else (p.box[0] + p.box[2]) / 2) < EDGE

        masks = [self.book if left(p) else ~self.book for p in prompts]
        return MaskBatch(np.array(masks), np.full(len(prompts), 0.9, np.float32))


def photo() -> np.ndarray:
    rgb = np.zeros((H, W, 3), np.uint8)
    rgb[:, :EDGE] = (200, 30, 30)
    rgb[:, EDGE:] = (30, 30, 200)
    noise = np.random.default_rng(1).integers(-12, 13, rgb.shape)
    return np.clip(rgb.astype(int) + noise, 0, 255).astype(np.uint8)


def split(column: int) -> np.ndarray:
    lab = np.full((H, W), SHELF, np.uint8)
    lab[:, :column] = BOOK
    return lab


def test_a_border_moved_onto_the_edge_stays_and_one_moved_past_it_goes_back():
    lab = smoothed_lab(photo())
    pseudo = split(EDGE - 6)  # the book's label stops 6 px short of its edge
    onto_edge = colour_supported(lab, pseudo, split(EDGE), band=8)
    np.testing.assert_array_equal(onto_edge, split(EDGE))
    # a mask that leaks 6 px over the shelf: the red pixels stay book, the blue ones go back
    past_edge = colour_supported(lab, pseudo, split(EDGE + 6), band=8)
    np.testing.assert_array_equal(past_edge, split(EDGE))


def test_holes_and_changes_without_evidence_are_left_to_sam():
    lab = smoothed_lab(photo())
    pseudo = split(EDGE)
    pseudo[:, 30:34] = nyu40.UNKNOWN  # a hole in the shelf, filled as book: not a border move
    filled = pseudo.copy()
    filled[:, 30:34] = BOOK
    np.testing.assert_array_equal(colour_supported(lab, pseudo, filled, band=8), filled)
    # a shelf relabelled as a class with no unchanged pixel nearby: nothing to compare with
    lamp = split(EDGE)
    lamp[:, 40:] = nyu40.ID["lamp"]
    np.testing.assert_array_equal(colour_supported(lab, split(EDGE), lamp, band=8), lamp)


def test_refine_applies_the_check_to_a_leaking_mask_and_records_it():
    rgb, pseudo = photo(), split(EDGE - 6)
    leak = split(EDGE + 6) == BOOK  # SAM's book mask runs 6 px over the shelf
    runs = {}
    for name, colour in (("off", None), ("on", RefineConfig().guard_colour)):
        cfg = RefineConfig(guard_colour=colour, guard_share=None)
        runs[name] = refine_image(TwoMasks(leak), rgb, pseudo, cfg)
    np.testing.assert_array_equal(runs["off"].labels == BOOK, leak)
    np.testing.assert_array_equal(runs["on"].labels, split(EDGE))
    assert runs["on"].record()["pixels_colour_reverted"] == 6 * H
    assert runs["off"].record()["pixels_colour_reverted"] == 0

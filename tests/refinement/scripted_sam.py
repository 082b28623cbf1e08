"""What the refinement tests share: a scripted SAM that returns known masks, the classes they
use and a wall/floor room."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from mapsam import labels as nyu40
from mapsam.refinement import (
    ImageEmbedding,
    MaskBatch,
    Prompt,
    PromptableSegmenter,
    RefineConfig,
    refine_image,
)

WALL, FLOOR, CHAIR, TABLE, PICTURE, DOOR, LAMP, SHELF, BOOKS = (
    nyu40.ID[n]
    for n in ("wall", "floor", "chair", "table", "picture", "door", "lamp", "bookshelf", "books")
)

Respond = Callable[[Prompt, tuple[int, int]], tuple[np.ndarray, float]]


class ScriptedSegmenter(PromptableSegmenter):
    """Returns the masks ``respond`` scripts for each prompt; counts encoder calls."""

    model_id = "scripted"

    def __init__(self, respond: Respond) -> None:
        self.respond = respond
        self.embed_calls = 0
        self.prompts: list[Prompt] = []

    def embed(self, rgb: np.ndarray) -> ImageEmbedding:
        self.embed_calls += 1
        return ImageEmbedding(self.model_id, (rgb.shape[1], rgb.shape[0]), {"x": rgb[..., 0]})

    def predict(self, embedding: ImageEmbedding, prompts: Sequence[Prompt]) -> MaskBatch:
        self.prompts += prompts
        out = [self.respond(p, embedding.size) for p in prompts]
        return MaskBatch(np.array([m for m, _ in out]), np.array([s for _, s in out], np.float32))


def anchor(prompt: Prompt) -> tuple[int, int]:
    """The prompt's point, or its box centre."""
    if prompt.point is not None:
        return int(prompt.point[0]), int(prompt.point[1])
    x0, y0, x1, y1 = prompt.box
    return int((x0 + x1) // 2), int((y0 + y1) // 2)


def class_oracle(truth: np.ndarray, score: float = 0.9) -> Respond:
    """SAM that segments the true class region under the prompt (scaled to the SAM size)."""

    def respond(prompt: Prompt, size: tuple[int, int]) -> tuple[np.ndarray, float]:
        import cv2

        t = cv2.resize(truth, size, interpolation=cv2.INTER_NEAREST)
        x, y = anchor(prompt)
        return t == t[y, x], score

    return respond


def scripted(table: dict[int, np.ndarray], scores: dict[int, float] | None = None) -> Respond:
    """Masks looked up by the pseudo class under the prompt (via a label image set later)."""
    state: dict[str, np.ndarray] = {}

    def respond(prompt: Prompt, size: tuple[int, int]) -> tuple[np.ndarray, float]:
        x, y = anchor(prompt)
        label = int(state["pseudo"][y, x])
        return table[label], (scores or {}).get(label, 0.9)

    respond.state = state  # type: ignore[attr-defined]
    return respond


def rgb_for(labels: np.ndarray) -> np.ndarray:
    return nyu40.PALETTE[labels]


def run(pseudo, respond, **cfg_fields):
    # The image here is the pseudo-label's palette, in which every relabelled pixel looks like
    # its old class: the colour check (tested in test_colour_support.py) would undo them all.
    cfg_fields.setdefault("guard_colour", None)
    seg = ScriptedSegmenter(respond)
    if hasattr(respond, "state"):
        respond.state["pseudo"] = pseudo
    result = refine_image(seg, rgb_for(pseudo), pseudo, RefineConfig(**cfg_fields))
    return result, seg


# -- a wall/floor scene -------------------------------------------------------------------------
def room(h: int = 30, w: int = 40) -> np.ndarray:
    """Wall above row 12, floor below, a chair block on the floor."""
    lab = np.full((h, w), WALL, np.uint8)
    lab[12:] = FLOOR
    lab[18:26, 5:15] = CHAIR
    return lab

"""The promptable-segmenter interface every backend implements, and a frame's bound predictor.

The expensive part of SAM-family models is the image encoder; the prompt decoder is cheap. So
the interface splits the two: :meth:`PromptableSegmenter.embed` runs the encoder once per image
and returns a plain :class:`ImageEmbedding` (numpy arrays, so it can be cached in memory or on
disk), and :meth:`PromptableSegmenter.predict` decodes any number of prompts against it. Every
prompting strategy run on a frame takes the same :class:`FramePredictor`.
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from mapsam.camera import Size
from mapsam.errors import InputError


@dataclass(frozen=True)
class Prompt:
    """One prompt, in pixels of the embedded image (mapsam convention: integers at pixel centres).

    ``point`` is a foreground point (x, y); ``box`` is (x0, y0, x1, y1) with inclusive corners.
    SAM's "centroid + box" prompt sets both; at least one must be set.
    """

    point: tuple[float, float] | None = None
    box: tuple[float, float, float, float] | None = None

    def __post_init__(self) -> None:
        if self.point is None and self.box is None:
            raise InputError("a prompt needs a point, a box, or both")

    @property
    def kind(self) -> str:
        """'point+box', 'box' or 'point': backends batch prompts of one kind together."""
        if self.point is not None and self.box is not None:
            return "point+box"
        return "box" if self.box is not None else "point"


@dataclass
class ImageEmbedding:
    """The encoder's output for one image: backend arrays plus what they were computed from."""

    model_id: str
    size: Size
    """(width, height) of the embedded image: prompts and masks live in this pixel frame."""
    arrays: dict[str, np.ndarray]


@dataclass
class MaskBatch:
    """Masks for a batch of prompts, in prompt order."""

    masks: np.ndarray
    """(N, H, W) bool at the embedded image's size."""
    scores: np.ndarray
    """(N,) float32: the model's predicted IoU of each mask."""


class PromptableSegmenter(ABC):
    """A SAM-family model: embed an image once, then decode prompts against the embedding."""

    model_id: str
    """Names the model and its weights; part of every embedding cache key."""

    @abstractmethod
    def embed(self, rgb: np.ndarray) -> ImageEmbedding:
        """Run the image encoder on an HxWx3 uint8 RGB image."""

    @abstractmethod
    def predict(self, embedding: ImageEmbedding, prompts: Sequence[Prompt]) -> MaskBatch:
        """One mask and score per prompt, at ``embedding.size``."""


def check_rgb(rgb: np.ndarray, what: str = "image") -> np.ndarray:
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise InputError(f"{what}: expected an HxWx3 uint8 RGB image, got {rgb.dtype} {rgb.shape}")
    return rgb


@dataclass
class FramePredictor:
    """One frame's embedding bound to its segmenter, timing the decoder for the benchmark."""

    segmenter: PromptableSegmenter
    embedding: ImageEmbedding
    image: np.ndarray
    """The RGB frame as embedded (at ``size``), for the colour check."""
    encoder_seconds: float = 0.0
    """Time spent embedding this frame (0 when the embedding came from a cache)."""
    decoder_seconds: float = field(default=0.0)
    prompts_decoded: int = field(default=0)

    @property
    def size(self) -> Size:
        return self.embedding.size

    def predict(self, prompts: Sequence[Prompt]) -> MaskBatch:
        w, h = self.size
        if not prompts:
            return MaskBatch(np.zeros((0, h, w), bool), np.zeros(0, np.float32))
        start = time.perf_counter()
        batch = self.segmenter.predict(self.embedding, prompts)
        self.decoder_seconds += time.perf_counter() - start
        self.prompts_decoded += len(prompts)
        return batch

"""Refining a sequence of frames with the encoder one frame ahead of the decoder.

The image encoder is most of a refined frame's time. onnxruntime and torch release the GIL
while they compute, so a worker thread can load and embed frame i+1 while the caller's thread
decodes frame i's prompts, fuses its masks and writes its files: the wall time per frame drops
towards the larger of the two halves. Every frame is embedded and refined exactly as
:func:`~mapsam.refinement.refiner.refine_image` does it (the same functions on the same
inputs), so the results, and the label files written from them, are those of the sequential
loop. Only the worker touches the embedding cache.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from mapsam.refinement.config import RefineConfig, StrategyOptions
from mapsam.refinement.embedding_cache import EmbeddingCache
from mapsam.refinement.refiner import RefineResult, embed_for_refining, refine
from mapsam.refinement.segmenter import FramePredictor, PromptableSegmenter


@dataclass
class FrameInputs:
    """What refining one frame reads: its colour image, pseudo-label and (optional) confidence."""

    rgb: np.ndarray
    pseudo: np.ndarray
    confidence: np.ndarray | None = None


def refine_frames(
    segmenter: PromptableSegmenter,
    ids: Sequence[int],
    load: Callable[[int], FrameInputs],
    cfg: RefineConfig,
    cache: EmbeddingCache | None = None,
    options: StrategyOptions | None = None,
) -> Iterator[tuple[int, RefineResult]]:
    """``(id, result)`` for each of ``ids`` in order, ``load``-ing and embedding one frame ahead.

    ``load`` runs on the worker thread. ``result.seconds`` holds the frame's own encoder time
    (it overlaps the previous frame's decoding, so the parts add up to more than the wall time).
    ``options`` are ``cfg.options()``, resolved once by the caller (default: per frame).
    """

    def prepare(i: int) -> tuple[FrameInputs, FramePredictor]:
        inputs = load(i)
        return inputs, embed_for_refining(segmenter, inputs.rgb, inputs.pseudo, cfg, cache)

    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="sam-encoder") as worker:
        ahead: Future | None = worker.submit(prepare, ids[0]) if ids else None
        for k, i in enumerate(ids):
            inputs, predictor = ahead.result()
            ahead = worker.submit(prepare, ids[k + 1]) if k + 1 < len(ids) else None
            result = refine(predictor, inputs.pseudo, cfg, inputs.confidence, options)
            result.seconds["encoder"] = predictor.encoder_seconds
            yield i, result

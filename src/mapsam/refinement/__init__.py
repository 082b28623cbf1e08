"""SAM refinement of pseudo-labels (thesis 3.4, 4.3): calculated and grid prompting, fusion, fill.

Entry points: :func:`prepare_frame` (embed a frame once), :func:`refine` (one strategy on a
prepared frame), :func:`refine_image` (both in one call), :class:`RefineConfig` (strategy,
thesis preset, overrides and rejection switches) and the backends that
:class:`~mapsam.refinement.config.SamConfig` names and
:func:`~mapsam.refinement.backends.build_sam` builds: ``MinisamSegmenter`` (default, ONNX),
``MinisamTorchSegmenter`` (the same weights in torch at another encoder input size) and
``Sam2Segmenter`` (``sam2`` package, user-given weights).
"""

from mapsam.refinement.config import RefineConfig, StrategyOptions, parse_preset
from mapsam.refinement.embedding_cache import EmbeddingCache
from mapsam.refinement.refiner import RefineResult, prepare_frame, refine, refine_image
from mapsam.refinement.segmenter import (
    FramePredictor,
    ImageEmbedding,
    MaskBatch,
    Prompt,
    PromptableSegmenter,
)

__all__ = [
    "EmbeddingCache",
    "FramePredictor",
    "ImageEmbedding",
    "MaskBatch",
    "Prompt",
    "PromptableSegmenter",
    "RefineConfig",
    "RefineResult",
    "StrategyOptions",
    "parse_preset",
    "prepare_frame",
    "refine",
    "refine_image",
]

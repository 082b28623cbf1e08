"""What labels a scene's frames for the segment stage, and the one place that builds it.

DeepLabV3 from a checkpoint (:class:`~mapsam.segmentation.inference.Labeler`) or any network
exported to ONNX (:class:`~mapsam.segmentation.onnx_labeler.OnnxLabeler`): both yield labels
and confidence per batch of frames and say what a record should keep of them, so
:func:`mapsam.pipeline.stages.segment` and the commands that run it need not know which.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import Any, Protocol

import numpy as np

from mapsam.data.scannet import Scene
from mapsam.errors import InputError
from mapsam.segmentation.config import NetworkConfig, OnnxConfig


class FramePrediction(Protocol):
    labels: np.ndarray
    """(N,H,W) uint8 NYU40 ids."""

    @property
    def confidence(self) -> np.ndarray:
        """(N,H,W) float32: the probability of each pixel's label."""
        ...


class FrameLabeler(Protocol):
    def predict_scene(
        self, scene: Scene, frame_ids: Sequence[int], desc: str = "segment"
    ) -> Iterator[tuple[list[int], FramePrediction]]:
        """The frames' predictions, a batch at a time, with a progress bar."""
        ...

    def describe(self, scene: Scene) -> dict[str, Any]:
        """What a stage's record keeps of the network that labelled ``scene``."""
        ...


def build_labeler(network: NetworkConfig, onnx: OnnxConfig | None = None) -> FrameLabeler:
    """The labeler the settings name: the ONNX network when ``onnx.onnx`` is set, else DeepLab
    from ``network.checkpoint``; a missing or bad file fails here, before any work."""
    if onnx is not None and onnx.onnx is not None:
        if network.checkpoint is not None:
            raise InputError("give --checkpoint (DeepLab) or --onnx (another network), not both")
        from mapsam.segmentation.onnx_labeler import OnnxLabeler

        return OnnxLabeler(onnx)
    from mapsam.segmentation.inference import load_labeler

    return load_labeler(network)[0]

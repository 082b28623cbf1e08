"""Any segmentation network exported to ONNX, as the segment stage's labeler.

It yields predictions like :class:`~mapsam.segmentation.inference.Labeler` does, so
:func:`mapsam.pipeline.stages.segment` writes its labels and confidence unchanged. The input
normalisation and layout are :class:`~mapsam.segmentation.config.OnnxConfig`'s; the output's
channels become NYU40 ids through the class map (:mod:`mapsam.data.network_labels`).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from mapsam.camera import Size
from mapsam.data.network_labels import (
    channel_table,
    fuse_probabilities,
    read_class_map,
    resize_scores,
    softmax,
)
from mapsam.data.scannet import Scene
from mapsam.errors import InputError
from mapsam.progress import progress
from mapsam.segmentation.config import OnnxConfig


@dataclass
class OnnxPrediction:
    """Labels (N,H,W uint8 NYU40) and confidence (N,H,W float32) of N frames."""

    labels: np.ndarray
    confidence: np.ndarray


class OnnxLabeler:
    """An ONNX network with one image input (batch 1) and one score output."""

    def __init__(self, cfg: OnnxConfig, threads: int | None = None) -> None:
        from mapsam.onnx_runtime import available_cores, open_session

        if cfg.onnx is None or cfg.classes is None:
            raise InputError("--onnx MODEL needs --classes MAP (output channel -> NYU40)")
        for name, values in (("--mean", cfg.mean), ("--std", cfg.std)):
            if len(values) != 3:
                raise InputError(f"{name}: give 3 numbers (one per colour channel), got {values}")
        if not all(s > 0 for s in cfg.std) or not cfg.input_scale > 0:
            raise InputError("--std and --input-scale must be positive")
        self.cfg = cfg
        self.path = Path(cfg.onnx)
        if not self.path.is_file():
            raise InputError(f"{self.path}: ONNX model not found")
        self.class_map = read_class_map(Path(cfg.classes))
        self.session = open_session(self.path, threads or available_cores(), self.path)
        inputs = self.session.get_inputs()
        if len(inputs) != 1 or len(inputs[0].shape) != 4:
            shapes = [(i.name, i.shape) for i in inputs]
            raise InputError(f"{self.path}: expected one 4-D image input, found {shapes}")
        self.input_name = inputs[0].name
        channels = inputs[0].shape[3] if cfg.layout == "nhwc" else inputs[0].shape[1]
        if isinstance(channels, int) and channels != 3:
            other = "nchw" if cfg.layout == "nhwc" else "nhwc"
            raise InputError(
                f"{self.path}: its input {inputs[0].shape} has {channels} channels where "
                f"--layout {cfg.layout} puts the colour; it wants 3 (RGB): is it --layout "
                f"{other}, or not an RGB model?"
            )
        self.fixed_size = self._fixed_size(inputs[0].shape)
        self.device = self.session.get_providers()[0]
        self._nyu_of: list[int] | None = None

    def _fixed_size(self, shape: list) -> Size | None:
        """The model's own input (width, height) when its graph fixes them."""
        h, w = shape[1:3] if self.cfg.layout == "nhwc" else shape[2:4]
        return (w, h) if isinstance(w, int) and isinstance(h, int) else None

    def input_size(self, working: Size) -> Size:
        if self.fixed_size and self.cfg.input_size and self.fixed_size != self.cfg.input_size:
            raise InputError(
                f"{self.path}: its input is fixed at {self.fixed_size[0]}x{self.fixed_size[1]}; "
                f"--input-size {self.cfg.input_size[0]}x{self.cfg.input_size[1]} cannot be fed"
            )
        return self.fixed_size or self.cfg.input_size or working

    def to_input(self, rgb: np.ndarray, size: Size) -> np.ndarray:
        """One RGB uint8 frame as the network's normalised float32 batch of one."""
        if (rgb.shape[1], rgb.shape[0]) != tuple(size):
            shrink = size[0] < rgb.shape[1]
            interp = cv2.INTER_AREA if shrink else cv2.INTER_LINEAR
            rgb = cv2.resize(rgb, tuple(size), interpolation=interp)
        x = rgb[..., ::-1] if self.cfg.color_order == "bgr" else rgb
        x = (x.astype(np.float32) / self.cfg.input_scale - np.float32(self.cfg.mean)) / np.float32(
            self.cfg.std
        )
        return (x if self.cfg.layout == "nhwc" else x.transpose(2, 0, 1))[None]

    def predict(self, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Labels and confidence of one frame, at the frame's own size."""
        working = (rgb.shape[1], rgb.shape[0])
        out = self.session.run(
            None, {self.input_name: self.to_input(rgb, self.input_size(working))}
        )[0]
        if out.ndim != 4 or out.shape[0] != 1:
            raise InputError(f"{self.path}: expected a 1xCxHxW score output, got {out.shape}")
        scores = out[0] if self.cfg.layout == "nchw" else np.moveaxis(out[0], -1, 0)
        if not np.isfinite(scores).all():
            raise InputError(
                f"{self.path}: the network's output holds NaN or infinite scores "
                f"({int((~np.isfinite(scores)).sum())} of {scores.size}); check --mean, --std "
                "and --input-scale, or the model"
            )
        if self._nyu_of is None:
            where = f"{self.path} output"
            self._nyu_of = channel_table(self.class_map, len(scores), where, Path(self.cfg.classes))
        scores = resize_scores(scores.astype(np.float32), working)
        probs = softmax(scores) if self.cfg.scores == "logits" else scores
        return fuse_probabilities(probs, self._nyu_of)

    def describe(self, scene: Scene) -> dict[str, Any]:
        """The network file, its digest, the input settings and the class map, for records."""
        from mapsam.config import to_dict
        from mapsam.io import file_sha256

        return {
            "onnx": str(self.path),
            "onnx_sha256": file_sha256(self.path),
            "onnx_config": to_dict(self.cfg),
            "class_map": self.class_map,
            "device": self.device,
        }

    def predict_scene(
        self, scene: Scene, frame_ids: Sequence[int], desc: str = "segment"
    ) -> Iterator[tuple[list[int], OnnxPrediction]]:
        """Predictions for ``frame_ids``, one frame at a time, with a bar."""
        for i in progress(frame_ids, desc):
            labels, confidence = self.predict(scene.read_rgb(i))
            yield [i], OnnxPrediction(labels[None], confidence[None])

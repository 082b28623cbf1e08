"""Running DeepLabV3 (the :class:`Labeler`): batched over frames, on the chosen device.

Predictions come at the resolution of the images given (a Scene's working size): DeepLabV3
upsamples its logits to the input size. The segment stage (:mod:`mapsam.pipeline.stages`)
writes them as a label folder. "Labeler" names SAM (the promptable segmenter) only.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import nn

from mapsam import labels as nyu40
from mapsam.data.scannet import Scene
from mapsam.device import pick_device
from mapsam.errors import InputError
from mapsam.evaluation import ConfusionMatrix
from mapsam.progress import progress
from mapsam.segmentation.bn_domains import pick_domain, resolve_domain, using_bn
from mapsam.segmentation.checkpoint import Checkpoint, load_checkpoint
from mapsam.segmentation.config import NetworkConfig
from mapsam.segmentation.model import to_input

if TYPE_CHECKING:
    from mapsam.segmentation.dataset import LabelledFrame


@dataclass
class Prediction:
    """Network output for N frames: ``probs`` (N,40,H,W) float32 on the model's device
    (channel c = NYU40 id c + 1) and ``labels`` (N,H,W) uint8 NYU40 ids."""

    probs: torch.Tensor
    labels: np.ndarray

    @property
    def confidence(self) -> np.ndarray:
        """Probability of the predicted class, (N,H,W) float32."""
        return self.probs.amax(1).cpu().numpy()

    def probs_hwc(self, i: int) -> np.ndarray:
        """Frame ``i``'s probabilities as HxWx40 float32 numpy (the layout mapping reads)."""
        return self.probs[i].permute(1, 2, 0).cpu().numpy()


class Labeler:
    """DeepLabV3 in eval mode on a device, run in batches; fp16 autocast optional on CUDA.

    ``bn_domains`` are batch-norm statistics per domain
    (:mod:`mapsam.segmentation.bn_domains`); ``domain`` picks one by name, or with ``auto``
    :meth:`predict_scene` uses the scene's own domain when one is held.
    """

    def __init__(
        self,
        model: nn.Module,
        device: torch.device | str = "auto",
        fp16: bool = False,
        batch_size: int = NetworkConfig.batch_size,
        bn_domains: dict[str, dict[str, torch.Tensor]] | None = None,
        domain: str = "auto",
        origin: dict[str, Any] | None = None,
    ) -> None:
        self.origin = dict(origin or {})
        """Where the network came from (its checkpoint and backbone), for records."""
        self.device = pick_device(device) if isinstance(device, str) else device
        if fp16 and self.device.type != "cuda":
            raise InputError(f"fp16 inference needs a CUDA device, not {self.device}")
        if batch_size < 1:
            raise InputError(f"batch size must be >= 1, got {batch_size}")
        self.model = model.to(self.device).eval()
        self.fp16 = fp16
        self.batch_size = batch_size
        self.bn_domains = dict(bn_domains or {})
        self.domain = domain
        pick_domain(self.bn_domains, domain)  # an unknown name fails here, before any work

    def describe(self, scene: Scene) -> dict[str, Any]:
        """Where the network came from and how it runs on ``scene``, for the stage record."""
        return {
            **self.origin,
            "bn_domain": self.domain_for(scene),
            "device": str(self.device),
            "fp16": self.fp16,
            "batch_size": self.batch_size,
        }

    def domain_for(self, scene: Scene | None) -> str:
        """The batch-norm statistics used for ``scene`` (``source`` = the model's own)."""
        return resolve_domain(self.bn_domains, self.domain, scene)

    @torch.inference_mode()
    def predict(
        self, rgb: np.ndarray | Sequence[np.ndarray], scene: Scene | None = None
    ) -> Prediction:
        """Probabilities and labels of RGB uint8 images (N,H,W,3 or one H,W,3), batched, with
        the batch-norm statistics of ``domain`` (``auto``: of ``scene``'s domain, if held)."""
        images = np.asarray(rgb)
        if images.ndim == 3:
            images = images[None]
        probs = []
        with using_bn(self.model, pick_domain(self.bn_domains, self.domain, scene)):
            for start in range(0, len(images), self.batch_size):
                x = to_input(images[start : start + self.batch_size], self.device)
                with torch.autocast("cuda", torch.float16, enabled=self.fp16):
                    logits = self.model(x)["out"]
                probs.append(logits.float().softmax(1))
        p = torch.cat(probs)
        return Prediction(p, nyu40.channel_to_class(p.argmax(1).cpu().numpy()))

    def predict_scene(
        self, scene: Scene, frame_ids: Sequence[int] | None = None, desc: str = "segment"
    ) -> Iterator[tuple[list[int], Prediction]]:
        """Predictions for a scene's frames (default all), one batch at a time, with a bar."""
        ids = list(scene.frame_ids if frame_ids is None else frame_ids)
        batches = [ids[i : i + self.batch_size] for i in range(0, len(ids), self.batch_size)]
        for batch in progress(batches, desc, total=len(batches), unit="batch"):
            yield batch, self.predict(np.stack([scene.read_rgb(i) for i in batch]), scene)


def predictions(
    labeler: Labeler, samples: Sequence[LabelledFrame]
) -> Iterator[tuple[LabelledFrame, np.ndarray]]:
    """Each sample (LabelledFrame) with the network's labels for it, predicted in batches that
    stay within a scene (its domain picks the statistics)."""
    for _, run in itertools.groupby(samples, key=lambda s: s.scene):
        frames = list(run)
        for start in range(0, len(frames), labeler.batch_size):
            batch = frames[start : start + labeler.batch_size]
            rgb = np.stack([s.scene.read_rgb(s.frame_id) for s in batch])
            yield from zip(batch, labeler.predict(rgb, batch[0].scene).labels, strict=True)


def evaluate(labeler: Labeler, samples: Sequence) -> ConfusionMatrix:
    """Confusion matrix of the network over ``samples`` (LabelledFrame) against their labels."""
    from mapsam.segmentation.dataset import read_labels

    cm = ConfusionMatrix()
    for s, labels in predictions(labeler, samples):
        cm.update(labels, read_labels(s))
    return cm


def load_labeler(cfg: NetworkConfig) -> tuple[Labeler, Checkpoint]:
    """The labeler ``cfg`` describes (the one factory of DeepLab models that label frames) and
    the checkpoint it came from; a missing or bad checkpoint fails here, before any work."""
    if cfg.checkpoint is None:
        raise InputError("no DeepLab checkpoint given (--checkpoint CKPT)")
    ckpt = load_checkpoint(cfg.checkpoint, backbone=cfg.backbone, trusted=cfg.trust_checkpoint)
    origin = {"checkpoint": str(ckpt.path), "backbone": ckpt.backbone}
    labeler = Labeler(
        ckpt.model, cfg.device, cfg.fp16, cfg.batch_size, ckpt.bn_domains, cfg.bn_domain, origin
    )
    return labeler, ckpt

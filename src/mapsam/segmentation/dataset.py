"""Training samples: frames of Scene folders with their labels, and the augmentation.

A sample is a frame of a scene plus where its labels come from: the scene's GT (source
training) or a label folder (:mod:`mapsam.data.label_folder`: pseudo / refined labels for
adaptation), so source training and continual adaptation share one dataset. Augmentation
(Liu et al.'s: rotation +-10 deg, horizontal flip 0.5, colour jitter 0.3/0.3/0.3/0.05) moves
image and labels together (labels by nearest neighbour, 0 = ignored where rotation leaves no
pixel). Its randomness is drawn from (seed, epoch, sample index) alone, so the same run gives the
same images whatever the order, the worker count or a resume in between.

Two things serve self-training on labels that are partly wrong (adaptation): a per-pixel
``quality`` in [0, 1] that scales each pixel's loss (moved with the image, 0 where rotation
leaves no pixel), and ClassMix (Olsson et al., "ClassMix: Segmentation-Based Data Augmentation
for Semi-Supervised Learning"; as DACS mixes): half the classes of a second frame of the set,
with their pixels, labels and quality, pasted over the first, so that the network cannot lean on
the room's layout to place a class.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset
from torchvision.transforms import InterpolationMode
from torchvision.transforms.v2 import functional as TF

from mapsam import labels as nyu40
from mapsam.data.label_folder import label_path, read_label_image
from mapsam.data.scannet import Scene
from mapsam.data.selection import select_frames
from mapsam.errors import InputError
from mapsam.segmentation.config import AugmentConfig
from mapsam.segmentation.model import to_input

IGNORE_INDEX = -1
"""Target value of unknown pixels (NYU40 id 0) in the loss."""
Quality = Callable[["LabelledFrame", np.ndarray], np.ndarray]
"""(sample, its NYU40 labels) -> per-pixel weight (H,W) float32 in [0, 1] of those labels."""


@dataclass(frozen=True)
class LabelledFrame:
    """One training frame: ``labels`` is a NYU40 label PNG, or None for the scene's GT."""

    scene: Scene
    frame_id: int
    labels: Path | None = None


def scene_frames(
    scene: Scene,
    frame_ids: Sequence[int] | None = None,
    label_dir: str | Path | None = None,
) -> list[LabelledFrame]:
    """Samples of ``scene``: the given frames (default: its valid GT frames), labels from GT or
    from ``label_dir/<frame_id>.png``."""
    if frame_ids is None:
        frame_ids = select_frames(scene).valid
    folder = Path(label_dir) if label_dir is not None else None
    return [
        LabelledFrame(scene, i, label_path(folder, i) if folder is not None else None)
        for i in frame_ids
    ]


def read_labels(sample: LabelledFrame) -> np.ndarray:
    """NYU40 labels of a sample at its scene's working size."""
    if sample.labels is None:
        gt = sample.scene.read_gt(sample.frame_id)
        if gt is None:
            raise InputError(f"{sample.scene.root}: frame {sample.frame_id} has no GT labels")
        return gt
    labels = read_label_image(sample.labels)
    size = sample.scene.working_size
    if (labels.shape[1], labels.shape[0]) != size:
        raise InputError(
            f"{sample.labels}: labels are {labels.shape[1]}x{labels.shape[0]}, "
            f"the scene's working size is {size[0]}x{size[1]}"
        )
    return labels


def augment(
    rgb: torch.Tensor,
    labels: torch.Tensor,
    cfg: AugmentConfig,
    rng: np.random.Generator,
    quality: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """Augment a (3,H,W) uint8 image, its (H,W) uint8 labels and their (H,W) float quality with
    the same transform (the quality's randomness draws nothing: with or without it, the same
    image comes out)."""
    labels = labels[None]
    q = quality[None] if quality is not None else None
    if rng.random() < cfg.flip:
        rgb, labels = rgb.flip(-1), labels.flip(-1)
        q = q.flip(-1) if q is not None else None
    if cfg.rotate_deg > 0:
        angle = float(rng.uniform(-cfg.rotate_deg, cfg.rotate_deg))
        rgb = TF.rotate(rgb, angle, InterpolationMode.BILINEAR, fill=0)
        labels = TF.rotate(labels, angle, InterpolationMode.NEAREST, fill=nyu40.UNKNOWN)
        q = TF.rotate(q, angle, InterpolationMode.NEAREST, fill=0.0) if q is not None else None
    if cfg.crop < 1:
        h, w = labels.shape[-2:]
        ch, cw = max(1, round(h * cfg.crop)), max(1, round(w * cfg.crop))
        y0, x0 = int(rng.integers(0, h - ch + 1)), int(rng.integers(0, w - cw + 1))
        rgb, labels = rgb[:, y0 : y0 + ch, x0 : x0 + cw], labels[:, y0 : y0 + ch, x0 : x0 + cw]
        q = q[:, y0 : y0 + ch, x0 : x0 + cw] if q is not None else None
    # Like torchvision's ColorJitter: each factor drawn from its range, applied in random order.
    jitters = [
        (TF.adjust_brightness, 1 + rng.uniform(-cfg.brightness, cfg.brightness)),
        (TF.adjust_contrast, 1 + rng.uniform(-cfg.contrast, cfg.contrast)),
        (TF.adjust_saturation, 1 + rng.uniform(-cfg.saturation, cfg.saturation)),
        (TF.adjust_hue, rng.uniform(-cfg.hue, cfg.hue)),
    ]
    for k in rng.permutation(len(jitters)):
        fn, factor = jitters[k]
        rgb = fn(rgb, float(factor))
    return rgb, labels[0], q[0] if q is not None else None


def class_mix(
    first: tuple[torch.Tensor, torch.Tensor, torch.Tensor | None],
    second: tuple[torch.Tensor, torch.Tensor, torch.Tensor | None],
    rng: np.random.Generator,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """ClassMix: the pixels of half (rounded up) of the classes ``second``'s labels show, drawn
    by ``rng``, pasted with their labels and quality over ``first`` (image (3,H,W), labels
    (H,W), quality or None; both of one size)."""
    rgb, labels, quality = first
    classes = np.unique(second[1].numpy())
    classes = classes[classes != nyu40.UNKNOWN]
    if classes.size == 0:
        return first
    picked = rng.choice(classes, (classes.size + 1) // 2, replace=False)
    mask = torch.from_numpy(np.isin(second[1].numpy(), picked))
    rgb = torch.where(mask, second[0], rgb)
    labels = torch.where(mask, second[1], labels)
    if quality is not None and second[2] is not None:
        quality = torch.where(mask, second[2], quality)
    return rgb, labels, quality


class SegmentationDataset(Dataset):
    """Frames as (normalised image (3,H,W) float, target (H,W) int64 with -1 = ignore).

    ``cache`` keeps decoded frames in memory (230 kB per 320x240 frame), since decoding and
    resizing would otherwise be repeated every epoch. Call :meth:`set_epoch` before each epoch
    so that augmentation differs between epochs.

    With ``quality`` (see :data:`Quality`) a sample is (image, target, per-pixel weight);
    ``augmentation.classmix`` mixes a share of the samples with another of the first
    ``mix_pool`` samples (default: all), which shares its size (see :func:`class_mix`).
    """

    def __init__(
        self,
        samples: Sequence[LabelledFrame],
        augmentation: AugmentConfig | None = None,
        seed: int = 0,
        cache: bool = True,
        quality: Quality | None = None,
        mix_pool: int | None = None,
    ) -> None:
        if not samples:
            raise InputError("no training frames (no frame with labels was selected)")
        if augmentation is not None and not 0 < augmentation.crop <= 1:
            raise InputError(f"crop share {augmentation.crop}: must be in (0, 1]")
        if augmentation is not None and not 0 <= augmentation.classmix <= 1:
            raise InputError(f"classmix share {augmentation.classmix}: must be in [0, 1]")
        self.samples = list(samples)
        self.augmentation = augmentation
        self.seed = seed
        self.epoch = 0
        self.quality = quality
        self.mix_pool = len(self.samples) if mix_pool is None else mix_pool
        self._cache: dict[int, tuple[np.ndarray, ...]] | None = {} if cache else None

    def __len__(self) -> int:
        return len(self.samples)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def raw(self, index: int) -> tuple[np.ndarray, ...]:
        """RGB (H,W,3) uint8 and NYU40 labels (H,W) uint8, unaugmented; with ``quality``, the
        labels' per-pixel weight (H,W) float32 third."""
        if self._cache is not None and index in self._cache:
            return self._cache[index]
        s = self.samples[index]
        item: tuple[np.ndarray, ...] = (s.scene.read_rgb(s.frame_id), read_labels(s))
        if item[0].shape[:2] != item[1].shape:
            raise InputError(f"{s.scene.root}: frame {s.frame_id}: image and labels differ in size")
        if self.quality is not None:
            item = (*item, self.quality(s, item[1]))
        if self._cache is not None:
            self._cache[index] = item
        return item

    def class_pixels(self) -> np.ndarray:
        """Labelled pixels per NYU40 id (length 41) over all samples, unaugmented."""
        counts = np.zeros(nyu40.NUM_CLASSES + 1, dtype=np.int64)
        for i in range(len(self)):
            counts += np.bincount(self.raw(i)[1].ravel(), minlength=len(counts))
        return counts

    def __getitem__(self, index: int) -> tuple[torch.Tensor, ...]:
        rng = np.random.default_rng([self.seed, self.epoch, index])
        cfg = self.augmentation
        item = augmented(self.raw(index), cfg, rng)
        if index < self.mix_pool:  # own randomness: the unmixed frames stay as they were
            mix_rng = np.random.default_rng([self.seed, self.epoch, index, 4])
            item = class_mixed(item, index, self.mix_pool, self.raw, cfg, mix_rng)
        return network_pair(*item)


def class_mixed(
    item: tuple[torch.Tensor, torch.Tensor, torch.Tensor | None],
    index: int,
    count: int,
    raw: Callable[[int], tuple[np.ndarray, ...]],
    cfg: AugmentConfig | None,
    rng: np.random.Generator,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """``item`` (augmented sample ``index`` of ``count``), ClassMixed with probability
    ``cfg.classmix`` with another of them (``raw(j)``: sample j unaugmented), augmented alike;
    no randomness is drawn when ClassMix is off."""
    if cfg is None or cfg.classmix <= 0 or count < 2 or rng.random() >= cfg.classmix:
        return item
    other = int(rng.integers(0, count - 1))
    other += other >= index  # another frame, never the same
    return class_mix(item, augmented(raw(other), cfg, rng), rng)


def augmented(
    raw: tuple[np.ndarray, ...], cfg: AugmentConfig | None, rng: np.random.Generator
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """A raw sample (RGB (H,W,3), labels, quality or absent) as tensors (3,H,W), (H,W),
    (H,W) or None, augmented by ``cfg`` (None: as it is)."""
    image, target = torch.from_numpy(raw[0]).permute(2, 0, 1), torch.from_numpy(raw[1])
    quality = torch.from_numpy(raw[2]) if len(raw) > 2 else None
    if cfg is not None:
        return augment(image, target, cfg, rng, quality)
    return image, target, quality


def network_pair(
    image: torch.Tensor, labels: torch.Tensor, quality: torch.Tensor | None = None
) -> tuple[torch.Tensor, ...]:
    """Image (3,H,W) uint8 and NYU40 labels -> normalised image and target (H,W) int64 with -1
    = ignore (what the loss takes), and the quality as float32 when given."""
    channels = torch.from_numpy(nyu40.class_to_channel(labels.numpy()))
    pair = (to_input(image.permute(1, 2, 0))[0], channels)
    return pair if quality is None else (*pair, quality.float())

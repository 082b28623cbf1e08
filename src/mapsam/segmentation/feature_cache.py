"""Frozen-encoder features computed once per frame, for training the DeepLab head many epochs.

On a CPU most of a training step is the encoder's forward and backward pass (about 5x the
head's at 320x240 with EfficientNet-Lite0). With the ImageNet encoder frozen, its output for a
frame never changes, so :func:`build_feature_cache` runs it once per frame and per variant (the
frame itself and its horizontal flip) and stores the features as float16 in a memory-mapped
array beside the labels; the head then trains for many epochs on :class:`FeatureDataset` at a
fraction of the cost, and a short fine-tuning of the whole network follows (see
:func:`mapsam.segmentation.train.train_source`).

The cache folder holds ``features.npy`` (N, V, C, h, w), ``labels.npy`` (N, H, W) NYU40 ids and
``cache.json``: the key (backbone, encoder weights hash, size, variants, frame fingerprints)
and how many frames are done, so an interrupted build continues where it stopped and a cache
made for another backbone, size or frame set is refused rather than silently mixed.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.data import Dataset

from mapsam import labels as nyu40
from mapsam.errors import InputError
from mapsam.evaluation import ConfusionMatrix
from mapsam.io import read_json, write_json
from mapsam.progress import progress
from mapsam.segmentation.dataset import LabelledFrame, read_labels
from mapsam.segmentation.model import to_input

CACHE_FILE = "cache.json"
VARIANTS = ("original", "flip")
"""What variant v of a frame is: the frame itself, then its horizontal flip."""


def weights_hash(module: nn.Module) -> str:
    """sha256 over a module's parameters and buffers: which encoder made the features."""
    h = hashlib.sha256()
    for name, t in module.state_dict().items():
        h.update(name.encode())
        h.update(t.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def frames_fingerprint(samples: Sequence[LabelledFrame]) -> str:
    """sha256 over each frame's scene, id and the size and mtime of its colour and label files,
    so a frame replaced in place invalidates the cache."""
    h = hashlib.sha256()
    for s in samples:
        h.update(f"{s.scene.root.resolve()}|{s.frame_id}|{s.labels}".encode())
        for path in (s.scene.color_path(s.frame_id), s.labels or s.scene.gt_path(s.frame_id)):
            if path is not None and Path(path).exists():
                st = Path(path).stat()
                h.update(f"|{st.st_size}|{st.st_mtime_ns}".encode())
    return h.hexdigest()


@dataclass
class FeatureCache:
    """Encoder features (N, V, C, h, w) float16 and labels (N, H, W) uint8, memory-mapped."""

    folder: Path
    features: np.ndarray
    labels: np.ndarray

    def __len__(self) -> int:
        return len(self.labels)

    @property
    def variants(self) -> int:
        return self.features.shape[1]

    def item(self, index: int, variant: int) -> tuple[torch.Tensor, np.ndarray]:
        """Features (C, h, w) float32 and NYU40 labels (H, W) of one frame's variant."""
        feats = torch.from_numpy(self.features[index, variant].astype(np.float32))
        labels = self.labels[index]
        return feats, np.ascontiguousarray(
            labels[:, ::-1] if VARIANTS[variant] == "flip" else labels
        )


def _key(
    backbone: str, encoder: nn.Module, size: tuple[int, int], variants: int, samples
) -> dict[str, Any]:
    return {
        "backbone": backbone,
        "encoder_sha256": weights_hash(encoder),
        "size": list(size),
        "variants": variants,
        "frames": len(samples),
        "frames_sha256": frames_fingerprint(samples),
    }


def _refusal(folder: Path, saved: dict[str, Any], key: dict[str, Any]) -> str:
    names = {
        "backbone": "another backbone",
        "encoder_sha256": "other encoder weights",
        "size": "another image size",
        "variants": "another number of variants",
        "frames": "another frame set",
        "frames_sha256": "other (or changed) frames",
    }
    diff = [k for k in names if saved.get(k) != key[k]]
    what = ", ".join(f"{names[k]} ({saved.get(k)} here, {key[k]} asked)" for k in diff[:1])
    return (
        f"{folder}: a feature cache made for {what}; give another --cache-dir "
        "or delete this folder to rebuild it"
    )


@torch.inference_mode()
def build_feature_cache(
    encoder: nn.Module,
    backbone: str,
    samples: Sequence[LabelledFrame],
    folder: str | Path,
    size: tuple[int, int],
    variants: int = 2,
    device: torch.device | str = "cpu",
    batch_size: int = 8,
    desc: str = "cache features",
) -> FeatureCache:
    """Run ``encoder`` (eval mode) once per frame and variant into ``folder``; reuse a complete
    cache with the same key, continue an interrupted one, refuse one with another key."""
    if not samples:
        raise InputError("no frames to cache features of")
    if not 1 <= variants <= len(VARIANTS):
        raise InputError(f"variants {variants}: choose 1 (frames) or 2 (frames and flips)")
    folder = Path(folder)
    key = _key(backbone, encoder, size, variants, samples)
    meta_path = folder / CACHE_FILE
    meta = read_json(meta_path, "feature cache record") if meta_path.exists() else None
    if meta is not None and meta.get("key") != key:
        raise InputError(_refusal(folder, meta.get("key", {}), key))
    if folder.exists() and meta is None and any(folder.iterdir()):
        raise InputError(f"{folder}: not empty and not a feature cache; give another --cache-dir")
    encoder = encoder.to(device).eval()
    w, h = size
    feat_path, label_path = folder / "features.npy", folder / "labels.npy"
    done = int(meta["done"]) if meta is not None else 0
    if meta is None:
        folder.mkdir(parents=True, exist_ok=True)
        probe = encoder(to_input(np.zeros((1, h, w, 3), np.uint8), device))["out"]
        shape = (len(samples), variants, *probe.shape[1:])
        np.lib.format.open_memmap(feat_path, "w+", np.float16, shape).flush()
        np.lib.format.open_memmap(label_path, "w+", np.uint8, (len(samples), h, w)).flush()
        write_json(meta_path, {"key": key, "done": 0, "shape": list(shape)})
    feats = np.load(feat_path, mmap_mode="r+")
    labels = np.load(label_path, mmap_mode="r+")
    starts = range(done, len(samples), batch_size)
    for start in progress(starts, desc, total=len(starts), unit="batch"):
        batch = samples[start : start + batch_size]
        rgb = np.stack([s.scene.read_rgb(s.frame_id) for s in batch])
        if rgb.shape[1:3] != (h, w):
            raise InputError(
                f"{batch[0].scene.root}: frames are {rgb.shape[2]}x{rgb.shape[1]}, "
                f"the cache is for {w}x{h}"
            )
        x = to_input(rgb, device)
        for v in range(variants):
            xv = x.flip(-1) if VARIANTS[v] == "flip" else x
            feats[start : start + len(batch), v] = encoder(xv)["out"].cpu().numpy()
        labels[start : start + len(batch)] = np.stack([read_labels(s) for s in batch])
        feats.flush()
        labels.flush()
        write_json(meta_path, {"key": key, "done": start + len(batch), "shape": list(feats.shape)})
    return open_feature_cache(folder)


def open_feature_cache(folder: str | Path) -> FeatureCache:
    """A complete cache, read-only and memory-mapped."""
    folder = Path(folder)
    meta = read_json(folder / CACHE_FILE, "feature cache record")
    labels = np.load(folder / "labels.npy", mmap_mode="r")
    if int(meta.get("done", -1)) != len(labels):
        raise InputError(f"{folder}: feature cache incomplete ({meta.get('done')}/{len(labels)})")
    return FeatureCache(folder, np.load(folder / "features.npy", mmap_mode="r"), labels)


class FeatureDataset(Dataset):
    """Cached frames as (features (C,h,w), target (H,W) int64, -1 = ignore); each epoch draws
    one variant per frame, and with ``crop`` < 1 a random window of that share of the feature
    map's width and height with the labels under it, from (seed, epoch, index) alone, so a
    resume sees the same samples. The head's cost is proportional to the window's area, and
    the encoder saw the whole frame, so a crop keeps the features' full context."""

    def __init__(self, cache: FeatureCache, seed: int = 0, crop: float = 1.0) -> None:
        if not 0 < crop <= 1:
            raise InputError(f"feature crop share {crop}: must be in (0, 1]")
        self.cache = cache
        self.seed = seed
        self.crop = crop
        self.epoch = 0

    def __len__(self) -> int:
        return len(self.cache)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def class_pixels(self) -> np.ndarray:
        counts = np.zeros(nyu40.NUM_CLASSES + 1, dtype=np.int64)
        for i in range(len(self.cache)):
            counts += np.bincount(self.cache.labels[i].ravel(), minlength=len(counts))
        return counts

    def __getitem__(self, index: int) -> tuple[torch.Tensor, torch.Tensor]:
        rng = np.random.default_rng([self.seed, self.epoch, index])
        feats, labels = self.cache.item(index, int(rng.integers(self.cache.variants)))
        if self.crop < 1:
            (h, w), (H, W) = feats.shape[-2:], labels.shape
            ch, cw = max(1, round(h * self.crop)), max(1, round(w * self.crop))
            y0, x0 = int(rng.integers(0, h - ch + 1)), int(rng.integers(0, w - cw + 1))
            feats = feats[:, y0 : y0 + ch, x0 : x0 + cw]
            # The pixels under the window; one size for every window, so batches stack.
            lh, lw = round(ch * H / h), round(cw * W / w)
            ly, lx = min(round(y0 * H / h), H - lh), min(round(x0 * W / w), W - lw)
            labels = labels[ly : ly + lh, lx : lx + lw]
        return feats, torch.from_numpy(nyu40.class_to_channel(labels))


def head_logits(model: nn.Module, features: torch.Tensor) -> torch.Tensor:
    """The DeepLab head on encoder features: logits at feature resolution (the loss and
    :func:`evaluate_cached` upsample them to the labels' size, as DeepLabV3 does)."""
    return model.classifier(features)


def upsample(logits: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Bilinear upsampling of logits to (H, W), exactly as torchvision's DeepLabV3 forward."""
    if tuple(logits.shape[-2:]) == tuple(size):
        return logits
    return F.interpolate(logits, size=size, mode="bilinear", align_corners=False)


@torch.inference_mode()
def evaluate_cached(
    model: nn.Module,
    cache: FeatureCache,
    indices: Sequence[int] | None = None,
    batch_size: int = 16,
) -> ConfusionMatrix:
    """Confusion matrix of the head over cached frames (variant 0), in eval mode: equal to
    running the whole model on the images, up to the features' float16 storage."""
    was_training = model.training
    model.eval()
    device = next(model.parameters()).device
    idx = list(range(len(cache)) if indices is None else indices)
    cm = ConfusionMatrix()
    for start in range(0, len(idx), batch_size):
        part = idx[start : start + batch_size]
        feats = torch.stack([cache.item(i, 0)[0] for i in part]).to(device)
        size = cache.labels.shape[1:]
        pred = upsample(head_logits(model, feats), size).argmax(1).cpu().numpy()
        for k, i in enumerate(part):
            cm.update(nyu40.channel_to_class(pred[k]), cache.labels[i])
    model.train(was_training)
    return cm

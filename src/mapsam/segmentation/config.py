"""The segmentation stage's settings, as dataclasses (CLI flags and run records come from these).

Kept free of torchvision and model code so that registering CLI commands stays fast.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from mapsam.camera import Size
from mapsam.config import DEVICE_HELP, check_device_name, option
from mapsam.errors import InputError

BACKBONES = ("efficientnet_lite0", "mobilenet_v3_large", "resnet101")
DEFAULT_BACKBONE = "efficientnet_lite0"
"""The only backbone with pretrained (ImageNet) weights obtainable here."""


@dataclass
class NetworkConfig:
    """The source-domain network that labels every frame."""

    checkpoint: Path | None = option(
        None, "DeepLabV3 checkpoint (mapsam, torchvision or Lightning)"
    )
    backbone: str | None = option(
        None, "backbone of a plain state dict whose keys do not tell it (default: inferred)"
    )
    labels_from: Path | None = option(
        None,
        "reuse the labels of an earlier `mapsam segment`: its --out folder, or a folder of one "
        "such folder per scene (the network is then not run; no checkpoint needed)",
    )
    trust_checkpoint: bool = option(
        False, "allow a checkpoint that holds pickled Python objects (only files you trust)"
    )
    batch_size: int = option(
        8,
        "frames per forward pass (memory grows with it; `mapsam bench segment --no-train "
        "--batch-size N` times one on your machine)",
    )
    bn_domain: str = option(
        "auto",
        "batch-norm statistics of an adapted checkpoint: auto (the scene's domain when the "
        "checkpoint holds it, else the source's), source, or a domain name",
    )
    fp16: bool = option(False, "half precision inference (CUDA only)")
    device: str = option("auto", "torch device: auto (CUDA when present), cpu, cuda, cuda:1")

    def validate(self) -> NetworkConfig:
        """Raise InputError for a device or batch size no network runs with."""
        check_device_name(self.device)
        if self.batch_size < 1:
            raise InputError(f"batch_size must be >= 1, got {self.batch_size}")
        return self


@dataclass
class OnnxConfig:
    """Another network, exported to ONNX, run instead of DeepLab (``mapsam segment --onnx``).

    Each frame, at the working size (or the model's fixed input size), goes in as one image
    (batch 1) of float32 ``(pixel / input_scale - mean) / std`` per channel, in ``layout``; the
    output must be class scores of the same layout, one channel per class."""

    onnx: Path | None = option(None, "ONNX segmentation network (needs --classes)")
    classes: Path | None = option(
        None,
        "class map: one 'CHANNEL NYU40' pair a line for every output channel (NYU40 as id or "
        "name; 0 = unknown), or a JSON object",
    )
    layout: Literal["nchw", "nhwc"] = option(
        "nchw", "input and output layout: nchw (PyTorch's export) or nhwc (TensorFlow's)"
    )
    color_order: Literal["rgb", "bgr"] = option("rgb", "channel order of the input image")
    input_scale: float = option(
        255.0, "pixel values (0..255) are divided by this first (1: the network takes 0..255)"
    )
    mean: list[float] = option(
        [0.485, 0.456, 0.406], "per-channel mean subtracted after scaling (ImageNet's)"
    )
    std: list[float] = option(
        [0.229, 0.224, 0.225], "per-channel std divided by after the mean (1 1 1: none)"
    )
    input_size: Size | None = option(
        None,
        "WIDTHxHEIGHT the frame is resized to for the network (default: the model's fixed "
        "input size, else the working size); scores are resized back to the working size",
    )
    scores: Literal["logits", "probabilities"] = option(
        "logits", "what the output holds; logits get a softmax over the channels"
    )


@dataclass
class AugmentConfig:
    """Geometric and photometric augmentation of training frames (Liu et al.'s settings)."""

    rotate_deg: float = option(10.0, "random rotation range +- degrees (0 = off)")
    flip: float = option(0.5, "probability of a horizontal flip")
    brightness: float = option(0.3, "colour jitter: brightness factor range +-")
    contrast: float = option(0.3, "colour jitter: contrast factor range +-")
    saturation: float = option(0.3, "colour jitter: saturation factor range +-")
    hue: float = option(0.05, "colour jitter: hue shift range +- (fraction of the hue circle)")
    crop: float = option(
        1.0,
        "train on random crops of this share of width and height (1 = whole frames); "
        "0.5 makes steps ~4x cheaper on a CPU while objects keep their size in pixels",
    )
    classmix: float = option(
        0.0,
        "share of training frames mixed with another frame of the set by ClassMix (half of "
        "its classes pasted over, labels carried along; 0 = off)",
    )


LossKind = Literal["balanced", "plain"]
"""Cross entropy weighted by class share, or unweighted."""


@dataclass
class TrainConfig:
    """How the network is optimised."""

    epochs: int = option(8, "passes over the training frames")
    batch_size: int = option(8, "frames per step (>= 2: the ASPP pooling branch has batch norm)")
    lr: float = option(1e-3, "peak learning rate (decays with the poly schedule)")
    optimizer: Literal["adam", "sgd"] = option("adam", "optimizer (sgd: momentum 0.9)")
    weight_decay: float = option(1e-4, "weight decay")
    poly_power: float = option(0.9, "poly schedule: lr * (1 - step / steps) ** power")
    warmup_steps: int = option(0, "steps of linear learning-rate warm-up before the poly decay")
    loss: LossKind = option(
        "balanced", "cross entropy weighted by 1 / ln(1.02 + class share), or unweighted"
    )
    freeze_bn: bool = option(
        False, "keep batch-norm statistics fixed (fine-tuning on few, small batches)"
    )
    seed: int = option(0, "seed of initialisation, order and augmentation")
    device: str = option("auto", DEVICE_HELP)
    workers: int = option(0, "data loader processes (0 = in the training process)")


RUNTIME_FIELDS = ("device", "workers")
"""TrainConfig fields that do not change what a run computes, so a resume may change them."""


@dataclass
class HeadStageConfig:
    """The cached-features stage before source training: the ImageNet encoder frozen and run
    once per frame (and its flip), the DeepLab head trained many epochs on its stored output;
    the whole network is then fine-tuned for ``epochs`` with the ``train`` settings."""

    cache_features: bool = option(False, "train the head on cached frozen-encoder features first")
    cache_dir: str | None = option(
        None, "feature cache folder (default: CKPT's name + .features beside it)"
    )
    cache_variants: int = option(2, "cached variants per frame: 1 = the frame, 2 = and its flip")
    head_epochs: int = option(20, "epochs of the head on cached features")
    head_lr: float = option(1e-3, "peak learning rate of the head stage")
    head_batch_size: int = option(16, "frames per step of the head stage")
    head_warmup_steps: int = option(100, "warm-up steps of the head stage")
    head_crop: float = option(
        0.5,
        "train the head on random windows of this share of the feature map's width and "
        "height (the head's cost is proportional to the area; 1 = whole maps)",
    )


@dataclass
class SourceConfig:
    """Source training: which model, at which size, on which frames, and how it is trained."""

    backbone: str = option(DEFAULT_BACKBONE, "network backbone", choices=BACKBONES)
    size: Size = option((320, 240), "working resolution WIDTHxHEIGHT of training and validation")
    every: int = option(1, "take every k-th frame of each scene")
    pretrained: bool = option(True, "start from the embedded ImageNet weights (efficientnet)")
    init: str | None = option(
        None,
        "start from this checkpoint's weights instead (a warm restart: training goes on with a "
        "fresh schedule; no head stage)",
    )
    half: bool = option(False, "store the final weights as float16 (half the file size)")
    train_eval: int = option(
        0, "also score this many training frames (spread evenly) every epoch (0 = off)"
    )
    head: HeadStageConfig = dataclasses.field(default_factory=HeadStageConfig)
    train: TrainConfig = dataclasses.field(default_factory=TrainConfig)
    augment: AugmentConfig = dataclasses.field(default_factory=AugmentConfig)

"""Settings of a pipeline run: one dataclass tree, saved as ``RUN/config.json``."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from mapsam.camera import Size
from mapsam.config import option
from mapsam.data.scannet import DEFAULT_SIZE
from mapsam.evaluation.config import EvalConfig
from mapsam.mapping.config import MapConfig, RenderConfig
from mapsam.refinement.backends import SegmenterConfig
from mapsam.refinement.config import RefineConfig


@dataclass
class FramesConfig:
    """Which frames each stage sees (evaluation: the first 80% of valid frames, as the thesis)."""

    size: Size = option(DEFAULT_SIZE, "working resolution of every image, WIDTHxHEIGHT")
    label_map: Path | None = option(None, "ScanNet's scannetv2-labels.combined.tsv (raw-id GT)")
    every: int = option(1, "render, refine and evaluate every k-th frame (quick sweeps)")
    integrate_every: int = option(1, "integrate every k-th frame into the map (Kimera: 10)")


@dataclass
class NetworkConfig:
    """The source-domain network that labels every frame."""

    checkpoint: Path | None = option(
        None, "DeepLabV3 checkpoint (mapsam, torchvision or Lightning)"
    )
    labels_from: Path | None = option(
        None,
        "reuse the labels of an earlier `mapsam segment`: its --out folder, or a folder of one "
        "such folder per scene (the network is then not run; no checkpoint needed)",
    )
    trust_checkpoint: bool = option(
        False, "allow a checkpoint that holds pickled Python objects (only files you trust)"
    )
    batch_size: int = option(8, "frames per forward pass")
    bn_domain: str = option(
        "auto",
        "batch-norm statistics of an adapted checkpoint: auto (the scene's domain when the "
        "checkpoint holds it, else the source's), source, or a domain name",
    )
    fp16: bool = option(False, "half precision inference (CUDA only)")
    device: str = option("auto", "torch device: auto (CUDA when present), cpu, cuda, cuda:1")


@dataclass
class RunConfig:
    frames: FramesConfig = field(default_factory=FramesConfig)
    network: NetworkConfig = field(default_factory=NetworkConfig)
    map: MapConfig = field(default_factory=MapConfig)
    render: RenderConfig = field(default_factory=RenderConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)
    sam: SegmenterConfig = field(default_factory=SegmenterConfig)
    evaluation: EvalConfig = field(default_factory=EvalConfig)
    seed: int = option(0, "seed of every random choice")

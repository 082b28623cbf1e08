"""Settings of continual adaptation (``mapsam adapt``) and of the online loop (``mapsam online``).

Defaults are the published ones: the thesis code's fine-tuning (Adam 1e-5, batch 4, 10 epochs,
no schedule, no weight decay) and, for the sequential mode, Liu et al.'s replay (a buffer of 100
frames spread evenly over earlier scenes plus 10% of the source set, mixed 1:1 with the current
scene's frames), with source training's augmentation. The independent mode keeps each
scene's network half-way between the source and the trained weights (WiSE-FT's default share):
measured, it kept far more of the source score for a little less gain on the target.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from mapsam.camera import Size
from mapsam.config import option
from mapsam.data.scannet import DEFAULT_SIZE
from mapsam.errors import InputError
from mapsam.mapping.config import MapConfig
from mapsam.refinement.backends import SegmenterConfig
from mapsam.refinement.config import RefineConfig
from mapsam.segmentation.config import AugmentConfig, TrainConfig

LabelSource = Literal["refined", "pseudo"]


AdaptMode = Literal["sequential", "independent"]
BNMode = Literal["domain", "adapt", "frozen"]
TrainedParams = Literal["all", "bn"]


def _adapt_train() -> TrainConfig:
    """The thesis code's fine-tuning: Adam 1e-5, batch 4, 10 epochs, no schedule, no decay."""
    return TrainConfig(epochs=10, batch_size=4, lr=1e-5, weight_decay=0.0, poly_power=0.0)


@dataclass
class ReplayConfig:
    """What is mixed into each scene's training frames so that earlier knowledge stays."""

    replay: int = option(100, "replay buffer size: frames spread evenly over earlier scenes")
    source_fraction: float = option(
        0.1, "share of the source training frames added to the replay pool (0 = none)"
    )
    mix: float | None = option(
        None,
        "replay frames drawn per current-scene frame (1 = Liu et al.'s 1:1; 0 = no replay; "
        "default: the mode's, 1 when sequential, 0 when independent as in the thesis code, "
        "which given there replays source frames only)",
    )

    def validate(self) -> ReplayConfig:
        if self.replay < 0 or (self.mix or 0) < 0 or not 0 <= self.source_fraction <= 1:
            raise InputError(
                f"replay {self.replay}, mix {self.mix}, source fraction {self.source_fraction}: "
                "need replay >= 0, mix >= 0 and a source fraction in [0, 1]"
            )
        return self


@dataclass
class AdaptConfig:
    """Fine-tuning DeepLabV3 scene after scene on its own pseudo or refined labels."""

    mode: AdaptMode = option(
        "sequential",
        "sequential: each scene starts from the weights adapted so far, with replay; "
        "independent: each scene from the source checkpoint, no replay unless --mix is given (the "
        "thesis code)",
    )
    bn: BNMode = option(
        "domain",
        "batch norm: domain = statistics adapted per domain and stored beside the source's, "
        "picked by the scene at inference; adapt = one set that follows training; "
        "frozen = the source statistics throughout",
    )
    train_params: TrainedParams = option(
        "all",
        "which weights a scene trains: all; bn = only batch norm's scale and shift, kept per "
        "domain beside its statistics (with --bn domain, no replay), so nothing the source "
        "domain uses changes",
    )
    bn_lr: float = option(
        1e-3,
        "learning rate of --train-params bn (TENT's Adam 1e-3; the whole network's 1e-5 "
        "barely moves batch norm's few weights)",
    )
    merge: float | None = option(
        None,
        "share of the way from a scene's starting weights to its trained ones that the adapted "
        "network keeps (weight-space ensembling, WiSE-FT; 1 = the trained weights; default: "
        "1 sequential or with --train-params bn, else 0.5 as measured)",
    )
    labels: LabelSource = option("refined", "train on the pipeline's refined or pseudo labels")
    labels_from: Path | None = option(
        None,
        "a finished `mapsam run` folder whose label folders are used (default: label each "
        "scene here with the model as adapted so far, by the full pipeline)",
    )
    pipeline_config: Path | None = option(
        None, "RUN/config.json of `mapsam run` giving map/refine settings when labelling here"
    )
    size: Size = option(DEFAULT_SIZE, "working resolution WIDTHxHEIGHT of training and scoring")
    label_map: Path | None = option(
        None, "ScanNet's scannetv2-labels.combined.tsv, for scenes whose GT holds raw ScanNet ids"
    )
    train: TrainConfig = field(default_factory=_adapt_train)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    replay: ReplayConfig = field(default_factory=ReplayConfig)

    def replay_mix(self) -> float:
        """Replay frames per scene frame: the one given, else the mode's default."""
        if self.replay.mix is not None:
            return self.replay.mix
        return 1.0 if self.mode == "sequential" else 0.0

    def merge_share(self) -> float:
        """The share of the trained weights kept: the one given, else the default: 1 when
        sequential or when only batch norm trains (merging keeps the source, and then nothing
        the source uses moves), else 0.5."""
        if self.merge is not None:
            return self.merge
        return 1.0 if self.mode == "sequential" or self.train_params == "bn" else 0.5


@dataclass
class OnlineConfig:
    """The streaming loop: what happens to each incoming frame, and when training runs."""

    integrate_every: int = option(3, "integrate every k-th frame into the map")
    keyframe_every: int = option(6, "render and refine every k-th frame into a training label")
    train_every: int = option(30, "start a training round after this many new frames")
    round_steps: int = option(10, "optimizer steps per training round")
    min_keyframes: int = option(4, "keyframes needed before the first round")
    buffer: int = option(200, "keyframes kept for training (oldest dropped first)")
    labels: LabelSource = option("refined", "train on refined (SAM) or pseudo (map) labels")
    background: bool = option(
        True, "train in a background thread (off: interleaved, each round runs inside push)"
    )
    eval_every: int = option(10, "score the live model on every k-th frame that has GT")
    train: TrainConfig = field(default_factory=_adapt_train)
    augment: AugmentConfig = field(default_factory=AugmentConfig)

    def validate(self) -> OnlineConfig:
        periods = {
            "integrate_every": self.integrate_every,
            "keyframe_every": self.keyframe_every,
            "train_every": self.train_every,
            "round_steps": self.round_steps,
            "buffer": self.buffer,
            "eval_every": self.eval_every,
        }
        bad = [f"{k} {v}" for k, v in periods.items() if v < 1]
        if bad:
            raise InputError(f"{', '.join(bad)}: must be >= 1")
        return self


@dataclass
class OnlineRunConfig:
    """Everything ``mapsam online`` is told: the loop, the map, refinement and SAM."""

    online: OnlineConfig = field(default_factory=OnlineConfig)
    map: MapConfig = field(default_factory=MapConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)
    sam: SegmenterConfig = field(default_factory=SegmenterConfig)

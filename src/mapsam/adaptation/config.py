"""Settings of continual adaptation (``mapsam adapt``) and of the online loop (``mapsam online``).

``mapsam adapt`` runs a named recipe (:data:`RECIPES`), nerfstudio-style: each recipe is a
whole :class:`AdaptConfig` whose protocol, batch norm, trained parameters, merging, replay and
augmentation work together, and a flag given overrides the recipe's value. The default,
``bn-domain``, is the setting measured best (docs/adaptation.md): every scene from the source
model, only batch norm's scale and shift trained and kept per domain, so the source domain runs
the source network. Training otherwise follows the thesis code (Adam, batch 4, 10 epochs, no
schedule, no weight decay) and, for the sequential recipe, Liu et al.'s replay (a buffer of 100
frames spread over earlier scenes plus 10% of the source set, mixed 1:1 with the current
scene's frames).
"""

from __future__ import annotations

import argparse
import copy
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, get_args

from mapsam.config import option
from mapsam.data.rosbag.options import BagSync, BagTopics
from mapsam.data.scene_config import SceneConfig
from mapsam.errors import InputError
from mapsam.mapping.config import MapConfig
from mapsam.refinement.config import RefineConfig, SamConfig
from mapsam.segmentation.bn_domains import SOURCE
from mapsam.segmentation.config import AugmentConfig, LossKind, TrainConfig

TrainingLabels = Literal["refined", "pseudo"]
"""Which of the pipeline's label folders a network adapts on."""


AdaptMode = Literal["sequential", "independent"]
BNMode = Literal["blend", "domain", "adapt", "frozen"]
OnlineBN = Literal["blend", "domain"]
PER_DOMAIN_BN = ("blend", "domain")
"""The batch-norm modes that keep a set per domain beside the source's."""
TrainedParams = Literal["all", "bn", "bn-head"]
PixelWeight = Literal["none", "confidence"]
"""How much each label pixel teaches: equally, or by the map's confidence in it."""


def _adapt_train(loss: LossKind = "plain") -> TrainConfig:
    """The thesis code's fine-tuning: Adam 1e-5, batch 4, 10 epochs, no schedule, no decay."""
    return TrainConfig(
        epochs=10, batch_size=4, lr=1e-5, weight_decay=0.0, poly_power=0.0, loss=loss
    )


@dataclass
class ReplayConfig:
    """What is mixed into each scene's training frames so that earlier knowledge stays."""

    replay: int = option(100, "replay buffer size: frames spread evenly over earlier scenes")
    source_fraction: float = option(
        0.1, "share of the source training frames added to the replay pool (0 = none)"
    )
    mix: float = option(
        0.0,
        "replay frames drawn per current-scene frame (1 = Liu et al.'s 1:1; 0 = no replay; in "
        "the independent mode source frames only)",
    )

    def validate(self) -> ReplayConfig:
        if self.replay < 0 or self.mix < 0 or not 0 <= self.source_fraction <= 1:
            raise InputError(
                f"replay {self.replay}, mix {self.mix}, source fraction {self.source_fraction}: "
                "need replay >= 0, mix >= 0 and a source fraction in [0, 1]"
            )
        return self


RECIPE_SUMMARIES: dict[str, str] = {
    "bn-domain": (
        "each scene from the source model, only batch norm's scale and shift trained and kept "
        "per domain, half crops, unweighted loss, half the frames ClassMixed with another of "
        "the scene: the measured best (ClassMix: +9.9 against +8.1 on the mean of nine unseen "
        "scenes, more on eight; nothing lost on the source)"
    ),
    "bn-blend": (
        "as bn-domain, but batch norm's statistics set once half-way from the source's to the "
        "scene's and held while scale and shift train: the safer choice where the source "
        "model is already good for the place (measured: fewer scenes lost, less gain where "
        "the source model is weak)"
    ),
    "head-domain": (
        "as bn-domain, and the decoder head trained and kept per domain too (takes in more of "
        "the labels, their mistakes too: measured below bn-domain)"
    ),
    "thesis": (
        "the thesis code's protocol: each scene from the source model, every weight trained, "
        "kept half-way to the source (WiSE-FT), batch norm per domain"
    ),
    "sequential-replay": (
        "scene after scene from the weights adapted so far, every weight trained, earlier "
        "scenes and source frames replayed 1:1, batch norm per domain"
    ),
}
"""Each recipe of :data:`RECIPES` in a sentence (``mapsam adapt --help``)."""
DEFAULT_RECIPE = "bn-domain"
RECIPE_FIELDS = (
    "mode", "bn", "train_params", "merge", "mix", "crop", "loss", "pixel_weight", "classmix",
    "holdout", "l2sp",
)  # fmt: skip
"""The settings the recipes differ in, named as their flags; a contradiction among them names
where each value came from."""


BN_LR, HEAD_LR = 1e-3, 1e-4
"""Adam rates of the per-domain parameters, shared by `adapt` and `online`."""
BN_LR_HELP = (
    "learning rate of batch norm's scale and shift when only per-domain parameters train "
    "(TENT's Adam 1e-3; the whole network's 1e-5 barely moves so few weights)"
)
HEAD_LR_HELP = "learning rate of the decoder head under --train-params bn-head"


def _recipe_help() -> str:
    """Every recipe in a sentence, for the help of ``--recipe``."""
    return "; ".join(f"{name}: {summary}" for name, summary in RECIPE_SUMMARIES.items())


@dataclass
class AdaptConfig:
    """Fine-tuning DeepLabV3 scene after scene on its own pseudo or refined labels.

    The defaults are the default recipe's; every recipe of :data:`RECIPES` is a whole instance
    (:func:`recipe` gives a copy to change), and ``recipe`` names the one a config started
    from."""

    recipe: str = option(
        DEFAULT_RECIPE, "the recipe the other flags start from: " + _recipe_help(),
        choices=tuple(RECIPE_SUMMARIES),
    )  # fmt: skip
    mode: AdaptMode = option(
        "independent",
        "sequential: each scene starts from the weights adapted so far, with replay; "
        "independent: each scene from the source checkpoint, no replay unless --mix is given "
        "(the thesis code)",
    )
    bn: BNMode = option(
        "domain",
        "batch norm: blend = statistics estimated once on the scene's training frames, taken "
        "--stats-share of the way from the source's and held while training; domain = "
        "statistics that follow the training batches; both stored per domain beside the "
        "source's and picked by the scene at inference; adapt = one set that follows "
        "training; frozen = the source statistics throughout",
    )
    stats_share: float = option(
        0.5,
        "under --bn blend: the share of the way from the source's batch-norm statistics to "
        "the scene's own (0 = the source's, 1 = the scene's alone, as AdaBN)",
    )
    train_params: TrainedParams = option(
        "bn",
        "which weights a scene trains: all; bn = only batch norm's scale and shift, kept per "
        "domain beside its statistics; bn-head = those and the decoder head, kept per domain "
        "(both need --bn blend or domain and no replay, so nothing the source domain uses "
        "changes)",
    )
    bn_lr: float = option(BN_LR, BN_LR_HELP)
    head_lr: float = option(HEAD_LR, HEAD_LR_HELP)
    l2sp: float = option(
        0.0,
        "L2-SP: weight of the pull of the per-domain weights other than batch norm's (the "
        "decoder head under --train-params bn-head) towards the source's, sum of squared "
        "differences (0 = off)",
    )
    pixel_weight: PixelWeight = option(
        "none",
        "how much each label pixel teaches: none = all alike; confidence = its loss scaled by "
        "the map's confidence in the pixel's class (the rendered posterior; a pixel SAM "
        "relabelled takes --relabelled-weight), so pixels the map is unsure of teach less",
    )
    relabelled_weight: float = option(
        1.0, "under --pixel-weight confidence: the weight of a pixel refinement relabelled"
    )
    holdout: float = option(
        0.0,
        "share of a scene's labelled training frames held out (the last ones, a gap of "
        "--holdout-gap frames before them) to choose, without GT, the epoch the scene keeps: "
        "the one whose network agrees best with the held-out labels beyond chance (0 = train "
        "on all, keep the last epoch)",
    )
    fallback: bool = option(
        False,
        "under --holdout: keep the network the scene started from unless an epoch agrees "
        "better with the held-out labels by --select-margin. Measured to keep the start on "
        "scenes that gain: the labels were made from the starting network's own predictions, "
        "so it agrees with them more than any network trained on them",
    )
    holdout_gap: int = option(
        2, "labelled frames left out between the training and the held-out frames"
    )
    select_margin: float = option(
        0.5,
        "under --fallback: mIoU points beyond chance by which an epoch must agree better with "
        "the held-out labels than the starting network to be kept",
    )
    merge: float = option(
        1.0,
        "share of the way from a scene's starting weights to its trained ones that the adapted "
        "network keeps (weight-space ensembling, WiSE-FT; 1 = the trained weights)",
    )
    rounds: int = option(
        1,
        "relabelling rounds per scene: after a scene adapts, the pipeline labels it again "
        "with the adapted network and the scene adapts again from its start on the new labels "
        "(the labelling runs here with the --labels-from run's settings, ~6 min per 300-frame "
        "scene on 2 cores). Measured on five seeds, a second round adds +0.56 to the mean gain "
        "and deepens the losses of a scene the first round lowered, so 1 (adapt once on the "
        "first labels) is the default",
    )
    labels: TrainingLabels = option("refined", "train on the pipeline's refined or pseudo labels")
    labels_from: Path | None = option(
        None,
        "a finished `mapsam run` folder whose label folders are used (default: label each "
        "scene here with the model as adapted so far, by the full pipeline)",
    )
    pipeline_config: Path | None = option(
        None, "RUN/config.json of `mapsam run` giving map/refine settings when labelling here"
    )
    scene: SceneConfig = field(default_factory=SceneConfig)
    train: TrainConfig = field(default_factory=_adapt_train)
    augment: AugmentConfig = field(default_factory=lambda: AugmentConfig(crop=0.5, classmix=0.5))
    replay: ReplayConfig = field(default_factory=ReplayConfig)

    def recipe_values(self) -> dict[str, object]:
        """The settings the recipes differ in (:data:`RECIPE_FIELDS`), by flag name."""
        return {
            "mode": self.mode, "bn": self.bn, "train_params": self.train_params,
            "merge": self.merge, "mix": self.replay.mix, "crop": self.augment.crop,
            "loss": self.train.loss, "pixel_weight": self.pixel_weight,
            "classmix": self.augment.classmix, "holdout": self.holdout, "l2sp": self.l2sp,
        }  # fmt: skip

    def validate(self) -> AdaptConfig:
        """The settings checked together; a contradiction names both flags and whether each
        value was given or came with ``recipe``."""
        value = self.recipe_values()
        start = recipe(self.recipe).recipe_values()

        def describe(name: str) -> str:
            shown = f"{value[name]:g}" if isinstance(value[name], float) else value[name]
            origin = f"from --recipe {self.recipe}" if value[name] == start[name] else "given"
            return f"--{name.replace('_', '-')} {shown} ({origin})"

        self.replay.validate()
        per_domain = value["train_params"] != "all"
        if per_domain and value["bn"] not in PER_DOMAIN_BN:
            raise InputError(
                f"{describe('train_params')} keeps the trained parameters per domain: it needs "
                f"--bn blend or domain, not {describe('bn')}"
            )
        if not 0 <= self.stats_share <= 1:
            raise InputError(f"--stats-share {self.stats_share:g}: must be in [0, 1]")
        if per_domain and value["mix"] > 0:
            raise InputError(
                f"{describe('train_params')} trains only per-domain parameters, and "
                f"{describe('mix')} replays other domains' frames, which would train nothing "
                "they use; give --mix 0, or --train-params all (e.g. --recipe thesis)"
            )
        if not 0 <= value["merge"] <= 1:
            raise InputError(
                f"{describe('merge')}: the share of the trained weights must be in [0, 1]"
            )
        if not 0 < value["crop"] <= 1:
            raise InputError(f"{describe('crop')}: the crop share must be in (0, 1]")
        own = self.train.batch_size / (1 + value["mix"])
        if value["bn"] == "domain" and value["mix"] > 0 and own < 2:
            raise InputError(
                f"--batch-size {self.train.batch_size} with {describe('mix')} and "
                f"{describe('bn')}: a batch holds {own:.1f} of the scene's own frames, and batch "
                "norm needs 2 to adapt the scene's statistics; use --batch-size "
                f">= {math.ceil(2 * (1 + value['mix']))} or a smaller --mix"
            )
        if self.rounds < 1:
            raise InputError(f"--rounds {self.rounds}: must be >= 1")
        if self.pipeline_config is not None and self.labels_from is not None and self.rounds == 1:
            raise InputError(
                f"--pipeline-config {self.pipeline_config}: it sets how scenes are labelled here, "
                "and with --labels-from and one round none is; drop it, or give --rounds 2"
            )
        if not 0 <= value["holdout"] < 1 or self.holdout_gap < 0:
            raise InputError(
                f"{describe('holdout')}, --holdout-gap {self.holdout_gap}: need a share in "
                "[0, 1) and a gap >= 0"
            )
        if not 0 <= value["classmix"] <= 1:
            raise InputError(f"{describe('classmix')}: the share must be in [0, 1]")
        if value["l2sp"] < 0 or self.relabelled_weight < 0:
            raise InputError(
                f"{describe('l2sp')}, --relabelled-weight {self.relabelled_weight:g}: must be >= 0"
            )
        return self


def _no_classmix() -> AugmentConfig:
    return AugmentConfig(crop=0.5, classmix=0.0)


RECIPES: dict[str, AdaptConfig] = {
    "bn-domain": AdaptConfig(),
    "bn-blend": AdaptConfig(recipe="bn-blend", bn="blend", augment=_no_classmix()),
    "head-domain": AdaptConfig(
        recipe="head-domain", train_params="bn-head", augment=_no_classmix()
    ),
    "thesis": AdaptConfig(
        recipe="thesis", train_params="all", merge=0.5, augment=_no_classmix(),
        train=_adapt_train("balanced"),
    ),
    "sequential-replay": AdaptConfig(
        recipe="sequential-replay", mode="sequential", train_params="all",
        replay=ReplayConfig(mix=1.0), augment=_no_classmix(), train=_adapt_train("balanced"),
    ),
}  # fmt: skip
"""The named recipes, each a whole config (:data:`RECIPE_SUMMARIES` says what each is for)."""
assert tuple(RECIPES) == tuple(RECIPE_SUMMARIES)


def recipe(name: str) -> AdaptConfig:
    """A copy of the recipe ``name``, to change with flags or ``dataclasses.replace``."""
    if name not in RECIPES:
        raise InputError(f"--recipe {name}: unknown (one of {', '.join(RECIPES)})")
    return copy.deepcopy(RECIPES[name])


@dataclass
class OnlineConfig:
    """The streaming loop: what happens to each incoming frame, and when training runs."""

    integrate_every: int = option(3, "integrate every k-th frame into the map")
    keyframe_every: int = option(6, "render and refine every k-th frame into a training label")
    train_every: int = option(30, "start a training round after this many new frames")
    round_steps: int = option(10, "optimizer steps per training round")
    min_keyframes: int = option(4, "keyframes needed before the first round")
    buffer: int = option(200, "keyframes kept for training (oldest dropped first)")
    labels: TrainingLabels = option("refined", "train on refined (SAM) or pseudo (map) labels")
    background: bool = option(
        True, "train in a background thread (off: interleaved, each round runs inside push)"
    )
    eval_every: int = option(
        10, "score the live and the source model on every k-th frame that has GT"
    )
    train_params: TrainedParams = option(
        "bn",
        "which weights the rounds train: all (the live model takes every trained weight, at "
        "--lr); bn = only batch norm's scale and shift, bn-head = those and the decoder head, "
        "kept as the stream's domain's own set beside the source's (the live model's own "
        "weights stay the source's; as `mapsam adapt`'s default recipe)",
    )
    bn: OnlineBN = option(
        "domain",
        "batch norm: domain = statistics follow the rounds' training batches; blend = at each "
        "round's start, estimated on the whole keyframe buffer, taken --stats-share of the way "
        "from the starting model's, and held while the round trains",
    )
    stats_share: float = option(0.5, "under --bn blend: the share of the way to the buffer's")
    bn_lr: float = option(BN_LR, BN_LR_HELP)
    head_lr: float = option(HEAD_LR, HEAD_LR_HELP)
    domain: str = option(
        "online",
        "the domain a bag's stream adapts and model.pt stores its set under (a scene folder's "
        "is its own: the domain of its mapsam.json, else its folder name)",
    )
    train: TrainConfig = field(default_factory=lambda: _adapt_train("balanced"))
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
        if not 0 <= self.augment.classmix <= 1:
            raise InputError(f"--classmix {self.augment.classmix:g}: the share must be in [0, 1]")
        if self.train.batch_size < 2 or self.min_keyframes < 2:
            raise InputError(
                f"--batch-size {self.train.batch_size}, --min-keyframes {self.min_keyframes}: a "
                "round trains on batches of 2 or more keyframes (batch norm's statistics need 2)"
            )
        if self.train_params not in get_args(TrainedParams):
            raise InputError(
                f"train_params {self.train_params!r}: one of {', '.join(get_args(TrainedParams))}"
            )
        if self.bn not in get_args(OnlineBN) or not 0 <= self.stats_share <= 1:
            raise InputError(
                f"bn {self.bn!r}, stats share {self.stats_share:g}: need one of "
                f"{', '.join(get_args(OnlineBN))} and a share in [0, 1]"
            )
        if not self.domain or self.domain == SOURCE:
            raise InputError(
                f"domain {self.domain!r}: the stream needs a name of its own (not {SOURCE!r})"
            )
        return self


@dataclass
class OnlineRunConfig:
    """Everything ``mapsam online`` is told: the model it starts from, the loop, the map,
    refinement and SAM, and how the stream is read (a scene's size, a bag's topics)."""

    checkpoint: Path | None = option(None, "the model to start from", required=True)
    bn_domain: str = option(
        "auto",
        "per-domain set of an adapted checkpoint to start from: auto (the stream's domain when "
        "the checkpoint holds it, else the source's), source, or a domain name",
    )
    online: OnlineConfig = field(default_factory=OnlineConfig)
    map: MapConfig = field(default_factory=MapConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)
    sam: SamConfig = field(default_factory=SamConfig)
    scene: SceneConfig = field(default_factory=SceneConfig)
    topics: BagTopics = field(default_factory=BagTopics)
    sync: BagSync = field(default_factory=BagSync)

    def validate(self) -> OnlineRunConfig:
        """The loop's and the map's settings checked, before any frame is read."""
        self.online.validate()
        self.map.validate()  # a stream has no scene to choose --voxel auto from
        return self


def add_online_arguments(p: argparse.ArgumentParser, out_required: bool = True) -> None:
    """The stream, the output and every setting of :class:`OnlineRunConfig` as flags (``mapsam
    online`` and ``mapsam bench online``)."""
    from mapsam.config import add_arguments

    p.add_argument("source", help="scene folder (ScanNet layout) or ROS 1 / ROS 2 bag")
    p.add_argument("--out", required=out_required, help="folder for model.pt, map and online.json")
    p.add_argument("--max-frames", type=int, default=None, help="stop after this many frames")
    p.add_argument(
        "--rerun", action="store_true",
        help="stream the loop to the Rerun viewer (frames, live labels, the map growing, both "
        "mIoU curves); needs the view extra: pip install 'mapsam[view]'",
    )  # fmt: skip
    p.add_argument(
        "--rerun-save", type=Path, default=None, metavar="FILE.rrd",
        help="as --rerun, into a recording to open later (`rerun FILE.rrd`)",
    )  # fmt: skip
    # a stream has no epochs and no known length for a learning-rate schedule
    skip = ("epochs", "workers", "poly_power", "warmup_steps")
    add_arguments(p, OnlineRunConfig, skip=skip)

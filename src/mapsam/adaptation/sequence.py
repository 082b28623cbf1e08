"""``adapt_sequence``: fine-tune DeepLabV3 on each scene in turn; score gain and forgetting.

A run is a loop over scenes (``independent``: each from the source model; ``sequential``: each
from the weights adapted so far, with replay) around one step, :func:`adapt_scene`: find the
scene's labels (pseudo or refined, never GT), train on the frames before its validation part,
keep the trained or merged network and the domain's own parameters, score it against GT on the
validation frames (the last 20% of its valid frames, which the evaluation protocol keeps out of
the pseudo-label study), and, for ``--rounds`` > 1, label the scene again through the pipeline
with the network just adapted and train again from the scene's start on those labels. With
``--holdout``, the last labelled training frames are kept out of training and choose, without
GT, the epoch a scene keeps (with ``--fallback``, or the network it started from when training
does not make it agree better with those labels; ``kept`` in the record). Each
training writes its checkpoint as it goes, so a killed run resumes where it stopped and ends
with the same weights.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any, Protocol

import torch
from torch import nn

from mapsam.adaptation.config import PER_DOMAIN_BN, AdaptConfig
from mapsam.adaptation.label_quality import confidence_quality
from mapsam.adaptation.labelling import SceneLabeller, labels_from_run, parallel_labelling
from mapsam.adaptation.layout import (
    MODEL_FILE,
    MODELS_DIR,
    RECORD_FILE,
    checkpoint_path,
    round_model_path,
)
from mapsam.adaptation.replay import mixed_plan, replay_pool
from mapsam.adaptation.scores import agreement, score, score_teacher, summarize
from mapsam.adaptation.weight_merge import merge_state
from mapsam.config import to_dict
from mapsam.data.fingerprint import HASH_CACHE, hashed_digest, scene_id
from mapsam.data.label_folder import LABEL_SUFFIX, label_path
from mapsam.data.scannet import COLOR_DIR, Scene
from mapsam.data.selection import select_frames, split_valid
from mapsam.device import pick_device, seed_everything
from mapsam.errors import InputError
from mapsam.io import write_json
from mapsam.pipeline.executor import ExecutorConfig, execute
from mapsam.segmentation.bn_domains import (
    SOURCE,
    BNRouting,
    BNState,
    apply_bn_state,
    bn_state,
    domain_parameters,
    domain_rates,
    scene_domain,
    settle_statistics,
    train_domain_only,
    using_bn,
)
from mapsam.segmentation.checkpoint import (
    Checkpoint,
    load_checkpoint,
    read_file,
    save_checkpoint,
)
from mapsam.segmentation.config import TrainConfig
from mapsam.segmentation.dataset import LabelledFrame, SegmentationDataset, scene_frames
from mapsam.segmentation.model import image_batches
from mapsam.segmentation.train import Selection, fit, l2_sp, selected_epoch


@dataclass
class SceneSplit:
    """A scene's frames for adaptation: ``train`` (labelled, before validation) and ``val`` (GT)."""

    scene: Scene
    train: list[int]
    val: list[int]


def split_scene(scene: Scene, label_dir: Path) -> SceneSplit:
    """Train on labelled frames before the validation part; validate on the last 20% of valid
    frames (no GT: the last 20% of tracked frames are left out and nothing is scored)."""
    sel = select_frames(scene)
    if sel.validation:
        val = sel.validation
        region = [i for i in sel.frames if i < val[0]]
    else:
        val, region = [], split_valid(sel.frames)[0]
    train = [i for i in region if label_path(label_dir, i).is_file()]
    return SceneSplit(scene, train, val)


def hold_out(train: list[int], share: float, gap: int) -> tuple[list[int], list[int]]:
    """The training frames to train on and those held out to choose by: the last ``share``
    of them (nearest the validation part, and apart from the rest in time, so in view),
    with ``gap`` frames between the two left out, since neighbouring frames see alike."""
    held = round(len(train) * share)
    if held == 0:
        return train, []
    return train[: max(0, len(train) - held - gap)], train[len(train) - held :]


def recorded_scenes(given: Sequence[str | Path] | None, record: dict, key: str) -> list[Path]:
    """The scenes given, else those the checkpoint's training record names that exist here
    (``mapsam train-source`` records its training and validation scenes)."""
    if given is not None:
        return [Path(p) for p in given]
    named = [Path(p) for p in record.get(key, [])]
    found = [p for p in named if p.is_dir()]
    if len(found) < len(named):
        print(
            f"notice: {len(named) - len(found)} of the checkpoint's {key} are not on this machine",
            file=sys.stderr,
        )
    return found


def replay_routing(
    n_current: int,
    pool: Sequence[LabelledFrame],
    source: set[LabelledFrame],
    domain: str,
    stored: dict[str, BNState],
) -> BNRouting:
    """Batch norm per frame of the scene's training set (its ``n_current`` frames, then the
    replay ``pool``): the trained ``domain``'s batch statistics for its own frames, the
    ``stored`` statistics of their domain for the others (``source`` frames: the source's; a
    domain not adapted yet: the source's too)."""

    def state(frame: LabelledFrame) -> BNState | None:
        own = SOURCE if frame in source else scene_domain(frame.scene)
        return None if own == domain else stored.get(own, stored[SOURCE])

    return BNRouting((None,) * n_current + tuple(state(f) for f in pool))


@dataclass
class AdaptRun:
    """What every step of one run shares: settings, the network, the source's data and state."""

    root: Path
    cfg: AdaptConfig
    """Checked (:meth:`AdaptConfig.validate`)."""
    ckpt: Checkpoint
    device: torch.device
    source_weights: dict[str, torch.Tensor]
    params: list[str]
    """The parameters each domain keeps its own of (empty: every weight is shared)."""
    source_bn: BNState
    source_frames: list[LabelledFrame]
    source_val: list[LabelledFrame]
    val_sets: dict[str, list[LabelledFrame]]
    labeller: SceneLabeller | None
    label_dirs: list[Path] | None
    domain_bn: dict[str, BNState] = field(default_factory=dict)

    @property
    def model(self) -> nn.Module:
        return self.ckpt.model

    def train_config(self) -> TrainConfig:
        """Training settings: the recipe's learning rate for per-domain parameters."""
        cfg = self.cfg
        lr = cfg.bn_lr if self.params else cfg.train.lr
        held = cfg.bn in ("frozen", "blend")  # statistics stay as they are while training
        return dataclasses.replace(cfg.train, freeze_bn=held, lr=lr)

    def learning_rates(self) -> dict[str, float]:
        """``--bn-lr`` and, under ``--train-params bn-head``, the decoder head's own rate."""
        return domain_rates(self.model, self.params, self.cfg.bn_lr, self.cfg.head_lr)

    def penalty(self) -> Callable[[], torch.Tensor] | None:
        """``--l2sp``'s pull of the trained weights other than batch norm's towards the
        source's (batch norm's scale and shift are per domain and few: left free)."""
        if not self.cfg.l2sp:
            return None
        bn = set(domain_parameters(self.model, "bn"))
        trained = self.params or [n for n, p in self.model.named_parameters() if p.requires_grad]
        names = [n for n in trained if n not in bn]
        return l2_sp(self.model, names, self.source_weights, self.cfg.l2sp) if names else None

    def labels_for(self, k: int, scene: Scene, weights: Path, round_: int) -> Path:
        """Scene ``k``'s label folder for round ``round_``: the first from ``--labels-from`` or
        the pipeline with the network as it stands; later ones by the pipeline, with the
        network the previous round kept (the model as it is now)."""
        if round_ == 0 and self.label_dirs is not None:
            return self.label_dirs[k]
        if round_ == 0 and self.cfg.labels_from is not None:
            return labels_from_run(self.cfg.labels_from, scene, self.cfg.labels)
        if self.labeller is None:
            self.labeller = SceneLabeller(self.root, self.cfg, self.device)
        return self.labeller(scene.root, self.model, weights, round_)


def trained_settings(cfg: AdaptConfig) -> dict[str, Any]:
    """What a scene's checkpoint records of ``cfg``, so that only a run of the same settings
    resumes it. Merging comes after training, so the share is not part of what trains: a run
    at another --merge reuses these checkpoints (copy the run folder) and only scores. The
    scene settings stay flat, as checkpoints held them before adapt.json nested them under
    ``scene``, and settings that change nothing (:func:`unused_settings`) are left out, so
    that the checkpoints of earlier runs still resume."""
    settings: dict[str, Any] = {}
    for name, value in to_dict(cfg).items():
        if name == "scene":
            settings.update(value)
        elif name not in ("merge", "rounds", *unused_settings(cfg)):
            settings[name] = value
    if not cfg.augment.classmix:
        del settings["augment"]["classmix"]
    return settings


def unused_settings(cfg: AdaptConfig) -> list[str]:
    """Settings that change nothing under ``cfg`` (the statistics share but under --bn blend,
    the hold-out's gap and margin without a hold-out, ...): left out of the checkpoints'
    record, so that the checkpoints of runs made before they existed still resume."""
    unused = [] if cfg.bn == "blend" else ["stats_share"]
    if not cfg.holdout:
        unused += ["holdout", "holdout_gap", "fallback", "select_margin"]
    elif not cfg.fallback:
        unused += ["select_margin"]
    if cfg.pixel_weight == "none":
        unused += ["pixel_weight", "relabelled_weight"]
    return unused + ([] if cfg.l2sp else ["l2sp"])


def chosen(history: Sequence[dict[str, Any]], held_frames: int) -> dict[str, Any]:
    """What a scene's training kept and why, for its record: ``kept`` is ``adapted`` (the last
    epoch, or the one agreeing best with the held-out labels) or ``start`` (no epoch agreed
    better than the network training started from: the scene keeps that network)."""
    epoch = selected_epoch(history)
    if epoch is None:
        return {"kept": "adapted", "held_out_frames": 0}
    scores = [h["select_score"] for h in history]
    return {
        "kept": "start" if epoch == 0 else "adapted",
        "held_out_frames": held_frames,
        "selected_epoch": epoch,
        "held_out_agreement": scores,
        "held_out_agreement_start": history[0].get("select_start"),
    }


class Mode(Protocol):
    """How scenes follow one another (``--mode``): what a scene starts from, what it replays,
    in which order it trains, and where its network is kept."""

    scores_each_scene_on_the_source: bool
    """Each scene's own network is scored on the source validation frames (forgetting)."""

    def begin(self, run: AdaptRun, scene: Scene, checkpoint: Path, weights: Path) -> Path:
        """Set the network up for ``scene``; returns the weights file it starts from."""
        ...

    def replayed(self, earlier: list[list[LabelledFrame]]) -> list[list[LabelledFrame]]: ...

    def order_seed(self, k: int) -> int: ...

    def keep(self, run: AdaptRun, step: dict[str, Any], scene: Scene, adapted: Adapted) -> None:
        """Score and save what the scene ends with, into its ``step``."""
        ...

    def finish(self, run: AdaptRun, record: dict[str, Any], scenes: list[Scene]) -> None:
        """After the last scene: what the run as a whole ends with."""
        ...


@dataclass
class Adapted:
    """What a scene's last round left: its domain's own parameters and the run record that
    keys its checkpoint."""

    domain: str
    bn: BNState | None
    run_record: dict[str, Any]


class Independent:
    """Every scene from the source model, alone: trained as it would be if it came first, its
    network scored on the source and kept as ``models/<scene>.pt``."""

    scores_each_scene_on_the_source = True

    def begin(self, run: AdaptRun, scene: Scene, checkpoint: Path, weights: Path) -> Path:
        run.model.load_state_dict(run.source_weights)
        return checkpoint

    def replayed(self, earlier: list[list[LabelledFrame]]) -> list[list[LabelledFrame]]:
        return []

    def order_seed(self, k: int) -> int:
        return 0  # the order adapting the scene alone would train in

    def keep(self, run: AdaptRun, step: dict[str, Any], scene: Scene, adapted: Adapted) -> None:
        model, device = run.model, run.device
        step["source_val_after"] = score(model, run.source_val, device)
        if adapted.bn is not None:  # the same run under --bn adapt: adapted statistics
            step["source_val_after_adapted_bn"] = score(model, run.source_val, device, adapted.bn)
        kept = {adapted.domain: adapted.bn} if adapted.bn else {}
        path = save_model(run.root / MODELS_DIR / f"{scene.name}.pt", model, run.ckpt.backbone,
                          {**adapted.run_record, "merge": run.cfg.merge}, kept)  # fmt: skip
        step["model"] = str(path.relative_to(run.root))

    def finish(self, run: AdaptRun, record: dict[str, Any], scenes: list[Scene]) -> None:
        pass


class Sequential:
    """Each scene from the network adapted on the scenes before it (a domain's own parameters
    from where that domain left them), earlier scenes replayed; at the end every scene is
    scored again (forgetting) and the one network is kept as ``model.pt``."""

    scores_each_scene_on_the_source = False

    def begin(self, run: AdaptRun, scene: Scene, checkpoint: Path, weights: Path) -> Path:
        if run.cfg.bn in PER_DOMAIN_BN:  # go on from this domain's so far
            apply_bn_state(run.model, run.domain_bn.get(scene_domain(scene), run.source_bn))
        return weights

    def replayed(self, earlier: list[list[LabelledFrame]]) -> list[list[LabelledFrame]]:
        return earlier

    def order_seed(self, k: int) -> int:
        return k

    def keep(self, run: AdaptRun, step: dict[str, Any], scene: Scene, adapted: Adapted) -> None:
        pass

    def finish(self, run: AdaptRun, record: dict[str, Any], scenes: list[Scene]) -> None:
        model, device = run.model, run.device
        record["final"] = {
            "scenes": {
                s.name: score(model, run.val_sets[s.name], device,
                              run.domain_bn.get(scene_domain(s)))
                for s in scenes
            },
            "source_val": score(model, run.source_val, device),
        }  # fmt: skip
        save_model(run.root / MODEL_FILE, model, run.ckpt.backbone, record["config"],
                   run.domain_bn)  # fmt: skip


MODES: dict[str, Mode] = {"independent": Independent(), "sequential": Sequential()}


def adapt_scene(
    run: AdaptRun, k: int, scene: Scene, earlier: list[list[LabelledFrame]], weights: Path
) -> tuple[dict[str, Any], list[LabelledFrame], Path]:
    """Adapt on scene ``k`` for ``cfg.rounds`` rounds; returns its record step, the training
    frames of its last round (for later scenes' replay) and the weights file it ends with."""
    cfg, mode = run.cfg, MODES[run.cfg.mode]
    start = time.perf_counter()
    domain = scene_domain(scene)
    start_state = {n: v.clone() for n, v in run.model.state_dict().items()}
    val = run.val_sets[scene.name]
    before = score(run.model, val, run.device)
    rounds: list[dict[str, Any]] = []
    adapted = Adapted(domain, None, {})
    for r in range(cfg.rounds):
        if r:  # relabel with the network just kept, then train again from the scene's start
            with using_bn(run.model, adapted.bn):
                label_dir = run.labels_for(k, scene, weights, r)
            run.model.load_state_dict(start_state)
        else:
            label_dir = run.labels_for(k, scene, weights, r)
        one, current, split, adapted = train_round(
            run, mode, k, scene, r, label_dir, earlier, weights, before, start_state
        )
        rounds.append(one)
        if r + 1 < cfg.rounds:  # the kept network's file keys the next round's labels
            kept = {domain: adapted.bn} if adapted.bn else {}
            weights = save_model(round_model_path(run.root, k, scene.name, r), run.model,
                                 run.ckpt.backbone, adapted.run_record, kept)  # fmt: skip
    last = rounds[-1]
    step = {
        "scene": scene.name, "scene_id": scene_id(scene), "position": k,
        "labels": last["labels"], "train_frames": last["train_frames"],
        "replay_frames": last["replay_frames"], "val_frames": len(split.val),
        "label_miou": last["label_miou"],
        "teacher_margin_covered": last["teacher_margin_covered"], "domain": domain,
        "before": before, "after": last["after"], "loss": last["loss"],
        "train_seconds": sum(one["train_seconds"] for one in rounds),
        "seconds": time.perf_counter() - start, "checkpoint": last["checkpoint"],
        "merge": cfg.merge, "trained": last["trained"], "kept": last["kept"],
        "rounds": [{k: v for k, v in one.items() if k not in ROUND_ONLY} for one in rounds],
    }  # fmt: skip
    mode.keep(run, step, scene, adapted)
    return step, current, checkpoint_path(run.root, k, scene.name, cfg.rounds - 1)


ROUND_ONLY = ("replay_frames", "train_seconds")
"""What a round hands to its scene's step but does not record itself."""


def train_round(
    run: AdaptRun,
    mode: Mode,
    k: int,
    scene: Scene,
    r: int,
    label_dir: Path,
    earlier: list[list[LabelledFrame]],
    weights: Path,
    before: float | None,
    start_state: dict[str, torch.Tensor],
) -> tuple[dict[str, Any], list[LabelledFrame], SceneSplit, Adapted]:
    """One round of scene ``k`` on the labels of ``label_dir``: train (resuming its
    checkpoint), keep the domain's parameters, score; returns the round's record, its training
    frames, the scene's split and what it adapted."""
    cfg, model, device = run.cfg, run.model, run.device
    train_cfg = run.train_config()
    per_domain = cfg.bn in PER_DOMAIN_BN
    domain = scene_domain(scene)
    split = split_scene(scene, label_dir)
    trained_ids, held_ids = hold_out(split.train, cfg.holdout, cfg.holdout_gap)
    if len(trained_ids) < train_cfg.batch_size:
        raise InputError(
            f"{scene.root}: {len(trained_ids)} labelled training frames in {label_dir} "
            f"(frames before the validation part, {len(held_ids)} more held out); adapting "
            f"needs at least {train_cfg.batch_size} (the batch size)"
        )
    current = scene_frames(scene, trained_ids, label_dir)
    held = scene_frames(scene, held_ids, label_dir)
    teacher = score_teacher(model, current, device)  # the network as this round starts
    pool = replay_pool(mode.replayed(earlier), run.source_frames, cfg.replay)
    quality = None
    if cfg.pixel_weight == "confidence":
        quality = confidence_quality(label_dir, cfg.relabelled_weight)
    dataset = SegmentationDataset(current + pool, cfg.augment, seed=train_cfg.seed,
                                  quality=quality, mix_pool=len(current))  # fmt: skip
    if cfg.bn == "blend":  # the scene's statistics, once, on its full training frames
        images = [dataset.raw(i)[0] for i in range(len(current))]  # unaugmented
        batches = image_batches(images, train_cfg.batch_size, device)
        settle_statistics(model, batches, cfg.stats_share)
    plan = mixed_plan(len(current), len(pool), cfg.replay.mix, train_cfg.seed, mode.order_seed(k))
    target = checkpoint_path(run.root, k, scene.name, r)
    run_record = {
        "adapt": trained_settings(cfg),
        "position": k,
        "scene": str(scene.root.resolve()),
        "scene_id": scene_id(scene),
        "labels": str(label_dir.resolve()),
        "init": str(weights.resolve()),
        "replay_frames": len(pool),
    }
    if r:
        run_record["round"] = r + 1
    run_record.update(trained_on(scene, label_dir, target))
    drop_if_stale(target, run_record)
    routing = None
    if per_domain and pool:  # replay frames keep their own domain's statistics
        stored = {SOURCE: run.source_bn, **run.domain_bn}
        routing = replay_routing(len(current), pool, set(run.source_frames), domain, stored)
    selection = None
    if held:  # choose by agreement with the held-out labels (GT-free)
        selection = Selection(partial(agreement, samples=held, device=device),
                              cfg.select_margin, cfg.fallback)  # fmt: skip
    result = fit(model, dataset, train_cfg, run.ckpt.backbone, target, plan=plan,
                 run_config=run_record, routing=routing,
                 learning_rates=run.learning_rates(), penalty=run.penalty(),
                 selection=selection)  # fmt: skip
    trained = None
    if cfg.merge < 1:  # score the trained end too, then keep the network part of the way
        trained = {"after": score(model, run.val_sets[scene.name], device)}
        if mode.scores_each_scene_on_the_source:
            own = run.source_bn if per_domain else None
            trained["source_val_after"] = score(model, run.source_val, device, own)
        model.load_state_dict(merge_state(start_state, model.state_dict(), cfg.merge))
    adapted_bn = None
    if per_domain:  # keep the domain's own set, give the model back the source's
        adapted_bn = run.domain_bn[domain] = bn_state(model, run.params)
        apply_bn_state(model, run.source_bn)
    after = score(model, run.val_sets[scene.name], device, adapted_bn)
    label_miou = teacher["label_miou"]
    one = {
        "round": r + 1,
        "labels": str(label_dir),
        "train_frames": len(current),
        **teacher,
        "teacher_margin": None if None in (label_miou, before) else label_miou - before,
        "after": after,
        "gain": None if None in (after, before) else after - before,
        "loss": [h["loss"] for h in result.history],
        "checkpoint": str(target.relative_to(run.root)),
        "trained": trained,
        **chosen(result.history, len(held)),
        "replay_frames": len(pool),
        "train_seconds": sum(h["train_seconds"] for h in result.history),
    }
    return one, current, split, Adapted(domain, adapted_bn, run_record)


CONTENT_KEYS = ("labels_content", "images_content")
"""What a scene's training checkpoint records of what it was trained on, by content."""


def trained_on(scene: Scene, label_dir: Path, checkpoint: Path) -> dict[str, str]:
    """The content digests of the label images and the colour images a scene trains on: part
    of its checkpoint's key, so that a rerun on labels or images that changed trains again (and
    one that wrote the same labels again, with a new stage record beside them, does not)."""
    cache = checkpoint.parent / f".{checkpoint.stem}{HASH_CACHE}"
    return {
        "labels_content": hashed_digest(label_dir, suffix=LABEL_SUFFIX),
        "images_content": hashed_digest(scene.root / COLOR_DIR, cache),
    }


def drop_if_stale(checkpoint: Path, record: dict[str, Any]) -> None:
    """Delete ``checkpoint`` (this run's own file) when it was trained on other labels or
    images than ``record`` names, so that the scene trains again instead of reporting the new
    labels' scores beside a network taught by the old ones. A checkpoint from before these
    digests were kept resumes as before."""
    if not checkpoint.is_file():
        return
    saved = read_file(checkpoint).get("config", {})
    stale = [k for k in CONTENT_KEYS if k in saved and saved[k] != record[k]]
    if not stale:
        if not all(k in saved for k in CONTENT_KEYS):
            for k in CONTENT_KEYS:
                record.pop(k)
        return
    what = " and ".join(k.split("_")[0] for k in stale)
    print(f"notice: {checkpoint}: trained on {what} that changed since; training again",
          file=sys.stderr)  # fmt: skip
    checkpoint.unlink()


def adapt_sequence(
    scene_dirs: Sequence[str | Path],
    checkpoint: str | Path,
    out: str | Path,
    cfg: AdaptConfig,
    source_train: Sequence[str | Path] | None = (),
    source_val: Sequence[str | Path] | None = (),
    on_scene: Callable[[dict[str, Any]], None] | None = None,
    executor: ExecutorConfig | None = None,
) -> dict[str, Any]:
    """Adapt ``checkpoint`` on ``scene_dirs`` in order; writes ``OUT/adapt.json`` (see module).

    ``cfg`` is checked first (:meth:`AdaptConfig.validate`). ``source_train``
    feeds replay and ``source_val`` scores forgetting; None takes the scenes the checkpoint's
    record names. ``executor`` labels the scenes (see :func:`parallel_labelling`)."""
    root = Path(out)
    cfg = cfg.validate()
    executor = (executor or ExecutorConfig()).validate()
    parallel = parallel_labelling(cfg, executor)
    if len(scene_dirs) == 0:
        raise InputError("no scenes to adapt on")

    scenes = [cfg.scene.open(d) for d in scene_dirs]
    names = [s.name for s in scenes]
    if len(set(names)) != len(names):
        raise InputError(f"scene folder names must be unique, got {names}")
    device = pick_device(cfg.train.device)
    seed_everything(cfg.train.seed)
    ckpt = load_checkpoint(checkpoint, device=device)
    model = ckpt.model
    params = train_domain_only(model, cfg.train_params)
    source_train = recorded_scenes(source_train, ckpt.config, "scenes")
    source_val = recorded_scenes(source_val, ckpt.config, "val_scenes")
    sources = [cfg.scene.open(d) for d in source_train]
    val_sets = {s.name: scene_frames(s, select_frames(s).validation) for s in scenes}
    run = AdaptRun(
        root=root,
        cfg=cfg,
        ckpt=ckpt,
        device=device,
        source_weights={n: v.clone() for n, v in model.state_dict().items()},
        params=params,
        source_bn=bn_state(model, params),
        source_frames=[f for s in sources for f in scene_frames(s, select_frames(s).valid)],
        source_val=[f for s in map(cfg.scene.open, source_val) for f in scene_frames(s)],
        val_sets=val_sets,
        labeller=None,
        label_dirs=None,
    )
    if parallel:  # every scene's teacher is the source model: label them all up front
        run.labeller = SceneLabeller(root, cfg, device)
        job = dataclasses.replace(
            run.labeller.job, checkpoint=Path(checkpoint), device=cfg.train.device
        )
        run.label_dirs = execute(job, [s.root for s in scenes], executor)
    record: dict[str, Any] = {
        "recipe": cfg.recipe,
        "config": to_dict(cfg),
        "checkpoint": str(Path(checkpoint).resolve()),
        "scenes": [str(s.root.resolve()) for s in scenes],
        "source_train": [str(s.root.resolve()) for s in sources],
        "source_val": [str(Path(d).resolve()) for d in source_val],
        "baseline": {
            "scenes": {n: score(model, v, device) for n, v in val_sets.items()},
            "source_val": score(model, run.source_val, device),
        },
        "steps": [],
    }
    earlier: list[list[LabelledFrame]] = []
    weights = Path(checkpoint)
    mode = MODES[cfg.mode]
    for k, scene in enumerate(scenes):
        weights = mode.begin(run, scene, Path(checkpoint), weights)
        step, current, weights = adapt_scene(run, k, scene, earlier, weights)
        record["steps"].append(step)
        record["summary"] = summarize(record)
        write_json(root / RECORD_FILE, record)
        if on_scene is not None:
            on_scene(step)
        earlier.append(current)
    mode.finish(run, record, scenes)
    record["summary"] = summarize(record)
    write_json(root / RECORD_FILE, record)
    return record


def save_model(
    path: Path,
    model: nn.Module,
    backbone: str,
    config: dict,
    domains: dict[str, BNState],
    metrics: dict | None = None,
) -> Path:
    """The adapted network as ``segment``/``run``/``online`` take it: the model's own (source)
    batch-norm statistics in its weights, the adapted ones per domain beside them."""
    save_checkpoint(path, model, backbone, {"adapt": config}, metrics, bn_domains=domains)
    return path

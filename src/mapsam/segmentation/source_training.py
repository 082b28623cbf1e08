"""Source training: DeepLabV3 on the GT of source scenes, optionally its head first on cached
encoder features, resumable, as ``mapsam train-source`` runs it (the training loop itself is
:func:`mapsam.segmentation.train.fit`)."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from torch import nn

from mapsam import labels as nyu40
from mapsam.config import to_dict
from mapsam.data.scannet import Scene
from mapsam.data.selection import select_frames, spread
from mapsam.device import pick_device, seed_everything
from mapsam.errors import InputError
from mapsam.io import read_json, write_json
from mapsam.segmentation.checkpoint import load_checkpoint, save_checkpoint
from mapsam.segmentation.config import SourceConfig, TrainConfig
from mapsam.segmentation.dataset import LabelledFrame, SegmentationDataset, scene_frames
from mapsam.segmentation.feature_cache import (
    FeatureDataset,
    build_feature_cache,
    evaluate_cached,
    head_logits,
    weights_hash,
)
from mapsam.segmentation.inference import Labeler, evaluate
from mapsam.segmentation.model import build_model
from mapsam.segmentation.train import Evaluator, TrainResult, fit, summary_path, write_summary


def next_run(earlier: list[dict[str, Any]]) -> int:
    """The ``run`` number of a training run that goes on from the epochs ``earlier``."""
    return 1 + max((e.get("run", 0) for e in earlier), default=-1)


def source_samples(
    scenes: Sequence[Scene], every: int, val_scenes: Sequence[Scene] = ()
) -> tuple[list[LabelledFrame], list[LabelledFrame]]:
    """Training and validation frames: with ``val_scenes``, all valid frames of each side;
    without, each scene's first 80% of valid frames train and the last 20% validate."""
    train, val = [], []
    for scene in scenes:
        sel = select_frames(scene, every=every)
        train += scene_frames(scene, sel.valid if val_scenes else sel.evaluation)
        if not val_scenes:
            val += scene_frames(scene, sel.validation)
    for scene in val_scenes:
        val += scene_frames(scene, select_frames(scene, every=every).valid)
    return train, val


def earlier_epochs(init: Path, metrics: dict[str, Any]) -> list[dict[str, Any]]:
    """Every epoch that made the checkpoint a warm restart starts from, oldest first, each
    tagged with its ``run`` (0 = the first), from its record (``CKPT.json``) or, without one,
    the history the checkpoint holds; so the curve of a chain of restarts shows all of it."""
    path = summary_path(init)
    record = read_json(path, "training record") if path.is_file() else metrics
    chain = list(record.get("earlier_history", []))
    run = next_run(chain)
    chain += [{**h, "stage": "head", "run": run} for h in record.get("head_history", [])]
    return chain + [{**h, "run": run} for h in record.get("history", [])]


def stage_path(checkpoint: Path, stage: str) -> Path:
    """Where a stage of source training keeps its own checkpoint: ``model.head.pt``."""
    return checkpoint.with_name(f"{checkpoint.stem}.{stage}{checkpoint.suffix}")


def _head_record(record: dict[str, Any], stage_cfg: TrainConfig) -> dict[str, Any]:
    """What determines the head stage: everything but the fine-tuning's own settings, so that
    those can change after the head is trained without training it again."""
    source = {k: v for k, v in record["source"].items() if k not in ("train", "augment")}
    return {**record, "source": source, "stage": "head", "train": to_dict(stage_cfg)}


def train_head(
    model: nn.Module,
    train_samples: Sequence[LabelledFrame],
    val_samples: Sequence[LabelledFrame],
    cfg: SourceConfig,
    out: Path,
    record: dict[str, Any],
    on_epoch: Callable[[dict[str, Any]], None] | None = None,
) -> TrainResult:
    """The cached-features stage: the encoder frozen, its features computed once per frame
    and variant, the head trained ``cfg.head.head_epochs`` on them (resumable at
    ``model.head.pt``). Scores every epoch come from cached features too."""
    head = cfg.head
    device = pick_device(cfg.train.device)
    cache_root = Path(head.cache_dir) if head.cache_dir else out.with_name(out.stem + ".features")
    train_cache = build_feature_cache(
        model.backbone,
        cfg.backbone,
        train_samples,
        cache_root / "train",
        cfg.size,
        head.cache_variants,
        device,
        desc="cache train features",
    )
    evaluators: dict[str, Evaluator] = {}
    if val_samples:
        val_cache = build_feature_cache(
            model.backbone,
            cfg.backbone,
            val_samples,
            cache_root / "val",
            cfg.size,
            1,
            device,
            desc="cache val features",
        )
        evaluators["val"] = lambda m: evaluate_cached(m, val_cache)
    if cfg.train_eval:
        subset = spread(range(len(train_cache)), cfg.train_eval)
        evaluators["train"] = lambda m: evaluate_cached(m, train_cache, subset)
    stage_cfg = dataclasses.replace(
        cfg.train,
        epochs=head.head_epochs,
        lr=head.head_lr,
        batch_size=head.head_batch_size,
        warmup_steps=head.head_warmup_steps,
        freeze_bn=False,
    )
    for p in model.backbone.parameters():
        p.requires_grad_(False)
    try:
        return fit(
            model,
            FeatureDataset(train_cache, seed=cfg.train.seed, crop=head.head_crop),
            stage_cfg,
            cfg.backbone,
            checkpoint=stage_path(out, "head"),
            run_config=_head_record(record, stage_cfg),
            on_epoch=None if on_epoch is None else lambda e: on_epoch({**e, "stage": "head"}),
            logits=lambda feats: head_logits(model, feats),
            evaluators=evaluators,
        )
    finally:
        for p in model.backbone.parameters():
            p.requires_grad_(True)


def train_source(
    scenes: Sequence[str | Path],
    out: str | Path,
    cfg: SourceConfig,
    val_scenes: Sequence[str | Path] = (),
    label_map: str | Path | None = None,
    on_epoch: Callable[[dict[str, Any]], None] | None = None,
) -> TrainResult:
    """Train the source model on GT of ``scenes``; validate on ``val_scenes`` (or held-out
    frames); resumable at ``out``, whose record ``out.json`` (:func:`summary_path`) holds every
    epoch for the curve (:func:`mapsam.report.training.training_curve`). With
    ``cfg.head.cache_features`` the head first trains on cached encoder features
    (:func:`train_head`) and ``cfg.train.epochs`` (may be 0) then fine-tune the whole network
    from there."""
    out = Path(out)
    train_scenes = [Scene(p, size=cfg.size, label_map=label_map) for p in scenes]
    val = [Scene(p, size=cfg.size, label_map=label_map) for p in val_scenes]
    train_samples, val_samples = source_samples(train_scenes, cfg.every, val)
    record = {
        "source": to_dict(cfg),
        "scenes": [str(s.root.resolve()) for s in train_scenes],
        "val_scenes": [str(s.root.resolve()) for s in val],
        "train_frames": len(train_samples),
        "val_frames": len(val_samples),
        "classes": nyu40.NUM_CLASSES,
    }
    seed_everything(cfg.train.seed)
    if cfg.init is not None:
        if cfg.head.cache_features:
            raise InputError(
                "--init and --cache-features exclude each other: the head stage trains a head on "
                "ImageNet features, a warm restart goes on from a trained network"
            )
        start = load_checkpoint(cfg.init, cfg.backbone)
        model = start.model
        record["init_sha256"] = weights_hash(model)
        earlier = earlier_epochs(Path(cfg.init), start.metrics)
    else:
        model = build_model(cfg.backbone, pretrained=cfg.pretrained)
        earlier = []
    head_history: list[dict[str, Any]] = []
    if cfg.head.cache_features:
        head = train_head(model, train_samples, val_samples, cfg, out, record, on_epoch)
        head_history = [{**h, "stage": "head"} for h in head.history]
        if cfg.train.epochs == 0:
            save_checkpoint(
                out,
                model,
                cfg.backbone,
                record,
                {"history": head_history, "validation": head.validation},
                half=cfg.half,
            )
            write_summary(out, cfg.backbone, record, head_history, head.validation, True)
            return TrainResult(model, head_history, head.validation)
    dataset = SegmentationDataset(train_samples, cfg.augment, seed=cfg.train.seed)
    evaluators: dict[str, Evaluator] = {}
    if cfg.train_eval:
        device = pick_device(cfg.train.device)
        subset = spread(train_samples, cfg.train_eval)
        evaluators["train"] = lambda m: evaluate(
            Labeler(m, device, batch_size=cfg.train.batch_size), subset
        )
    result = fit(
        model,
        dataset,
        cfg.train,
        cfg.backbone,
        checkpoint=out,
        val_samples=val_samples,
        run_config=record,
        on_epoch=on_epoch,
        save_half=cfg.half,
        evaluators=evaluators,
    )
    summary = read_json(summary_path(out), "training record")
    if head_history or earlier:
        summary = {**summary, "head_history": head_history, "earlier_history": earlier}
        write_json(summary_path(out), summary)
    return result

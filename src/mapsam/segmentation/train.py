"""Training DeepLabV3: one loop (:func:`fit`) for source training and for later adaptation.

:func:`fit` trains a model on any :class:`SegmentationDataset` (GT, pseudo or refined labels)
in the order a ``plan`` gives (default: a seeded shuffle per epoch; adaptation passes one that
mixes replay frames in), with a poly learning-rate schedule, plain or class-balanced cross
entropy ignoring unknown pixels, and validation mIoU after every epoch. After each epoch the
checkpoint holds weights, optimizer, schedule and RNG state, so a killed run resumes at the last
finished epoch and ends with the same weights as an uninterrupted one. The resolved config and
the history are written beside it as JSON. Source training (``mapsam train-source``) is
:mod:`mapsam.segmentation.source_training`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from contextlib import AbstractContextManager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.data import DataLoader

from mapsam.config import to_dict
from mapsam.device import pick_device, seed_everything
from mapsam.errors import InputError
from mapsam.evaluation import ConfusionMatrix
from mapsam.io import write_json
from mapsam.progress import progress
from mapsam.segmentation.bn_domains import BNRouting, bn_layers
from mapsam.segmentation.checkpoint import (
    load_weights,
    read_file,
    save_checkpoint,
)
from mapsam.segmentation.config import RUNTIME_FIELDS, TrainConfig
from mapsam.segmentation.dataset import (
    IGNORE_INDEX,
    LabelledFrame,
    SegmentationDataset,
)
from mapsam.segmentation.feature_cache import (
    upsample,
)
from mapsam.segmentation.inference import Labeler, evaluate

Plan = Callable[[int], Sequence[int]]
"""epoch -> the dataset indices to visit in that epoch, in order."""
Evaluator = Callable[[nn.Module], ConfusionMatrix]
"""model -> its confusion matrix on some frames, recorded per epoch as ``<name>_miou``."""


@dataclass(frozen=True)
class Selection:
    """Keep the weights of the epoch that scores best (early stopping), or, with
    ``include_start``, those training started from unless an epoch beats them.

    ``score`` is asked after every epoch (and of the starting weights); an epoch replaces the
    best so far only when it scores above it, and the start counts ``margin`` above its score,
    so training must beat it by that much to be kept. The best weights ride in the
    checkpoint's resume state, so a killed run ends with the same choice."""

    score: Callable[[nn.Module], float]
    margin: float = 0.0
    include_start: bool = True


@dataclass
class TrainResult:
    model: nn.Module
    history: list[dict[str, Any]] = field(default_factory=list)
    validation: dict[str, Any] | None = None
    """The last epoch's validation confusion summary (ConfusionMatrix.to_dict)."""
    resumed_from: int = 0
    """Epochs already done when this call started; ``cfg.epochs`` when the checkpoint was
    complete and nothing was trained."""


def class_weights(class_pixels: np.ndarray) -> torch.Tensor:
    """ENet's class balancing, 1 / ln(1.02 + share): bounded (<= 50), unlike median frequency,
    so a class seen in a handful of pixels cannot dominate the loss. Absent classes get 0."""
    counts = np.asarray(class_pixels[1:], dtype=np.float64)
    share = counts / max(counts.sum(), 1)
    weights = np.where(counts > 0, 1 / np.log(1.02 + share), 0.0)
    return torch.tensor(weights, dtype=torch.float32)


def shuffled_plan(n: int, seed: int) -> Plan:
    """A fresh permutation of the n samples each epoch, from (seed, epoch) only."""
    return lambda epoch: np.random.default_rng([seed, epoch, 1]).permutation(n).tolist()


def _comparable(config: dict[str, Any]) -> dict[str, Any]:
    return {
        k: _comparable(v) if isinstance(v, dict) else v
        for k, v in config.items()
        if k not in RUNTIME_FIELDS
    }


def _batches(indices: Sequence[int], batch_size: int) -> list[list[int]]:
    """Full batches only: a last batch of one image would break batch norm in train mode."""
    idx = list(indices)
    return [idx[i : i + batch_size] for i in range(0, len(idx) - batch_size + 1, batch_size)]


def train_mode(model: nn.Module, cfg: TrainConfig) -> None:
    """``model.train()``, with batch norm left in eval mode when ``cfg.freeze_bn``: batches of
    4 frames from one room would otherwise pull the running statistics to that room."""
    model.train()
    if cfg.freeze_bn:
        for m in bn_layers(model):
            m.eval()


def lr_factor(step: int, total: int, cfg: TrainConfig) -> float:
    """Linear warm-up over ``cfg.warmup_steps``, then the poly decay over the remaining steps."""
    if step < cfg.warmup_steps:
        return (step + 1) / cfg.warmup_steps
    rest = max(1, total - cfg.warmup_steps)
    return max(0.0, 1 - (step - cfg.warmup_steps) / rest) ** cfg.poly_power


def make_optimizer(
    model: nn.Module, cfg: TrainConfig, learning_rates: Mapping[str, float] | None = None
) -> torch.optim.Optimizer:
    """``cfg.optimizer`` over the trainable parameters (``fit`` and the online trainer);
    ``learning_rates`` gives the parameters it names their own rate (the others: ``cfg.lr``)."""
    rates = learning_rates or {}
    groups: dict[float, list[nn.Parameter]] = {}
    for name, p in model.named_parameters():
        if p.requires_grad:
            groups.setdefault(rates.get(name, cfg.lr), []).append(p)
    params = [{"params": ps, "lr": lr} for lr, ps in groups.items()]
    if cfg.optimizer == "sgd":
        return torch.optim.SGD(params, cfg.lr, momentum=0.9, weight_decay=cfg.weight_decay)
    return torch.optim.Adam(params, cfg.lr, weight_decay=cfg.weight_decay)


def train_step(
    forward: Callable[[torch.Tensor], torch.Tensor],
    optimizer: torch.optim.Optimizer,
    inputs: torch.Tensor,
    targets: torch.Tensor,
    weights: torch.Tensor | None,
    parts: Sequence[tuple[list[int], Callable[[], AbstractContextManager]]] | None = None,
    quality: torch.Tensor | None = None,
    penalty: Callable[[], torch.Tensor] | None = None,
) -> float | None:
    """One optimizer step of (weighted) cross entropy, unknown pixels ignored, on logits
    upsampled to the targets; None, and no step, when no pixel of the batch is labelled.

    ``quality`` (N,H,W) scales each pixel's loss (the mean still over the labelled pixels, so
    that a frame of doubtful labels teaches less, as DACS / DAFormer weigh pseudo-labels);
    ``penalty`` adds a regulariser (e.g. L2-SP) to the step, not to the loss returned.
    ``parts`` forwards the batch in groups, each inside its own context (how
    :class:`mapsam.segmentation.bn_domains.BNRouting` normalises replay frames by their own
    domain's statistics); the loss is still the whole batch's mean."""
    valid = targets != IGNORE_INDEX
    if not valid.any():
        return None
    optimizer.zero_grad(set_to_none=True)
    norm = weights[targets[valid]].sum() if weights is not None else valid.sum()

    def summed(out: torch.Tensor, target: torch.Tensor, q: torch.Tensor | None) -> torch.Tensor:
        if q is None:
            return F.cross_entropy(
                out, target, weight=weights, ignore_index=IGNORE_INDEX, reduction="sum"
            )
        pixel = F.cross_entropy(
            out, target, weight=weights, ignore_index=IGNORE_INDEX, reduction="none"
        )
        return (pixel * q).sum()

    if parts is None:
        out = upsample(forward(inputs), targets.shape[-2:])
        if quality is None:
            loss = F.cross_entropy(out, targets, weight=weights, ignore_index=IGNORE_INDEX)
        else:
            loss = summed(out, targets, quality) / norm
        (loss + penalty() if penalty is not None else loss).backward()
        optimizer.step()
        return loss.item()
    total = 0.0
    for positions, context in parts:
        part = targets[positions]
        if not (part != IGNORE_INDEX).any():
            continue
        with context():  # backward inside: the context's statistics are autograd's inputs
            out = upsample(forward(inputs[positions]), part.shape[-2:])
            loss = summed(out, part, quality[positions] if quality is not None else None)
            (loss / norm).backward()
        total += loss.item() / float(norm)
    if penalty is not None:
        penalty().backward()
    optimizer.step()
    return total


def l2_sp(
    model: nn.Module, names: Sequence[str], reference: Mapping[str, torch.Tensor], weight: float
) -> Callable[[], torch.Tensor]:
    """L2-SP (Li et al., "Explicit Inductive Bias for Transfer Learning with Convolutional
    Networks"): ``weight`` times the squared distance of the parameters ``names`` from their
    ``reference`` values, so that fine-tuning on a few hundred noisy frames stays near what
    the source learnt, where plain weight decay would pull towards zero."""
    held = dict(model.named_parameters())
    pairs = [(held[n], reference[n].detach().to(held[n].device)) for n in names]
    return lambda: weight * sum(((p - ref) ** 2).sum() for p, ref in pairs)


def summary_path(checkpoint: Path) -> Path:
    """The JSON run record beside a checkpoint: ``model.pt`` -> ``model.json``."""
    return checkpoint.with_suffix(".json")


def fit(
    model: nn.Module,
    train_set: SegmentationDataset,
    cfg: TrainConfig,
    backbone: str,
    checkpoint: str | Path | None = None,
    val_samples: Sequence[LabelledFrame] = (),
    plan: Plan | None = None,
    run_config: dict[str, Any] | None = None,
    on_epoch: Callable[[dict[str, Any]], None] | None = None,
    save_half: bool = False,
    logits: Callable[[torch.Tensor], torch.Tensor] | None = None,
    evaluators: dict[str, Evaluator] | None = None,
    routing: BNRouting | None = None,
    learning_rates: Mapping[str, float] | None = None,
    penalty: Callable[[], torch.Tensor] | None = None,
    selection: Selection | None = None,
) -> TrainResult:
    """Train ``model`` in place for ``cfg.epochs``, checkpointing after every epoch.

    With ``checkpoint`` already holding an unfinished run of the same config, training resumes
    after its last epoch; a finished one is loaded and returned without training (a cache).
    A different config there is an error rather than a silent overwrite. ``run_config`` is the
    resolved config to record (default: ``cfg``); ``save_half`` stores the final weights as
    float16 (the resume state stays float32, so resuming stays exact).

    ``logits`` maps a batch of the dataset's inputs to logits (default: the whole model on
    images; the cached-features stage passes the head on encoder features); logits smaller
    than the targets are upsampled as DeepLabV3 does. ``evaluators`` add per-epoch scores
    (e.g. ``train``) beside ``val``, the network on ``val_samples``. ``routing`` normalises
    the frames it names by other domains' batch-norm statistics (see :class:`BNRouting`);
    ``learning_rates`` gives named parameters their own rate (see :func:`make_optimizer`).
    A dataset of (image, target, quality) weighs each pixel's loss by its quality; ``penalty``
    regularises every step (see :func:`train_step`). ``selection`` ends the model on the best
    epoch's weights, or the start's (see :class:`Selection`); the history then holds each
    epoch's ``select_score`` and the result's ``selected_epoch`` the one kept (0 = the start).
    """
    if cfg.batch_size < 2:
        raise InputError(f"batch size {cfg.batch_size}: needs >= 2 (batch norm in the ASPP head)")
    if cfg.epochs < 1:
        raise InputError(f"epochs must be >= 1, got {cfg.epochs}")
    device = pick_device(cfg.device)
    record = run_config if run_config is not None else {"train": to_dict(cfg)}
    ckpt_path = Path(checkpoint) if checkpoint is not None else None
    plan = plan or shuffled_plan(len(train_set), cfg.seed)
    steps_per_epoch = len(_batches(plan(0), cfg.batch_size))
    if steps_per_epoch == 0:
        raise InputError(
            f"{len(plan(0))} training frames per epoch: fewer than one batch of {cfg.batch_size}"
        )
    total_steps = cfg.epochs * steps_per_epoch

    seed_everything(cfg.seed)
    # Tiny gradients turn denormal as training goes on, and the CPU handles those on a slow
    # path: steps were seen to slow from 0.85 s to 2.2 s within one epoch. Flushing them to zero
    # keeps the speed and changes nothing measurable.
    torch.set_flush_denormal(True)
    model.to(device)
    optimizer = make_optimizer(model, cfg, learning_rates)
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda step: lr_factor(step, total_steps, cfg)
    )
    forward = logits or (lambda x: model(x)["out"])
    scores = dict(evaluators or {})
    if val_samples:
        scores["val"] = lambda m: evaluate(
            Labeler(m, device, batch_size=cfg.batch_size), val_samples
        )
    history: list[dict[str, Any]] = []
    start_epoch = 0
    best: dict[str, Any] | None = None
    if ckpt_path is not None and ckpt_path.exists():
        saved = read_file(ckpt_path)
        if _comparable(saved.get("config", {})) != _comparable(record):
            raise InputError(
                f"{ckpt_path}: exists with a different config; give another output path "
                "or delete it to start over"
            )
        load_weights(model, saved["state_dict"], ckpt_path)
        state = saved.get("train_state")
        if state is None:
            return TrainResult(model, *_finished(saved), resumed_from=cfg.epochs)
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        torch.set_rng_state(state["torch_rng"])
        history, start_epoch = list(state["history"]), int(state["epoch"])
        best = state.get("best")
    start_score = None
    if selection is not None and best is None:  # the start, handicapped by the margin
        start_score = selection.score(model)
        floor = start_score + selection.margin if selection.include_start else -math.inf
        best = _snapshot(model, 0, floor)

    weights = None
    if cfg.loss == "balanced":
        weights = class_weights(train_set.class_pixels()).to(device)
    validation = None
    for epoch in range(start_epoch, cfg.epochs):
        start = time.perf_counter()
        train_set.set_epoch(epoch)
        batches = _batches(plan(epoch), cfg.batch_size)
        loader = DataLoader(train_set, batch_sampler=batches, num_workers=cfg.workers)
        train_mode(model, cfg)
        losses = []
        desc = f"train epoch {epoch + 1}/{cfg.epochs}"
        for indices, (images, targets, *quality) in zip(
            batches, progress(loader, desc, total=len(loader), unit="step"), strict=True
        ):
            parts = routing.parts(model, indices) if routing is not None else None
            x, y = images.to(device), targets.to(device)
            q = quality[0].to(device) if quality else None
            loss = train_step(forward, optimizer, x, y, weights, parts, q, penalty)
            scheduler.step()
            if loss is not None:
                losses.append(loss)
        entry: dict[str, Any] = {
            "epoch": epoch + 1,
            "loss": float(np.mean(losses)) if losses else None,
            "lr": scheduler.get_last_lr()[0],
            "steps": len(loader),
            "train_seconds": time.perf_counter() - start,
        }
        for name, score in scores.items():
            summary = score(model).to_dict()
            entry[f"{name}_miou"] = summary["miou"]
            if name == "val":
                validation = summary
        done = epoch + 1 == cfg.epochs
        if selection is not None and best is not None:
            if start_score is not None and epoch == 0:
                entry["select_start"] = start_score
            entry["select_score"] = selection.score(model)
            first = best["epoch"] == 0 and not selection.include_start  # even if NaN
            if first or entry["select_score"] > best["score"]:
                best = _snapshot(model, epoch + 1, entry["select_score"])
            if done:  # the kept epoch's weights are what this training leaves
                model.load_state_dict(best["state"])
                entry["selected_epoch"] = best["epoch"]
        entry["seconds"] = time.perf_counter() - start
        history.append(entry)
        if ckpt_path is not None:
            train_state = {
                "epoch": epoch + 1,
                "optimizer": optimizer.state_dict(),
                "scheduler": scheduler.state_dict(),
                "torch_rng": torch.get_rng_state(),
                "history": history,
                "best": best,
            }
            metrics = {"history": history, "validation": validation}
            save_checkpoint(
                ckpt_path,
                model,
                backbone,
                record,
                metrics,
                train_state=None if done else train_state,
                half=save_half and done,
            )
            write_summary(ckpt_path, backbone, record, history, validation, done)
        if on_epoch is not None:
            on_epoch(entry)
    return TrainResult(model, history, validation, resumed_from=start_epoch)


def _snapshot(model: nn.Module, epoch: int, score: float) -> dict[str, Any]:
    state = {k: v.detach().clone() for k, v in model.state_dict().items()}
    return {"epoch": epoch, "score": score, "state": state}


def selected_epoch(history: Sequence[dict[str, Any]]) -> int | None:
    """The epoch whose weights a :class:`Selection` kept (0 = the start); None without one."""
    return history[-1].get("selected_epoch") if history else None


def _finished(saved: dict[str, Any]) -> tuple[list[dict[str, Any]], dict[str, Any] | None]:
    metrics = saved.get("metrics", {})
    return list(metrics.get("history", [])), metrics.get("validation")


def write_summary(
    ckpt: Path,
    backbone: str,
    record: dict[str, Any],
    history: list[dict[str, Any]],
    validation: dict[str, Any] | None,
    complete: bool,
) -> None:
    write_json(
        summary_path(ckpt),
        {
            "checkpoint": ckpt.name,
            "backbone": backbone,
            "complete": complete,
            "config": record,
            "history": history,
            "train_seconds": sum(h["seconds"] for h in history),
            "validation": validation,
        },
    )

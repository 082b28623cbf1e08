"""Scores of an adaptation run: of networks and labels, and the summary over scenes.

Every gain stands beside the teacher's margin (the training labels' mIoU minus the network's
before adapting): a scene can only gain where its labels are better than the network they teach.
"""

from __future__ import annotations

import statistics
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import nn

from mapsam import labels as nyu40
from mapsam.evaluation import ConfusionMatrix
from mapsam.segmentation.bn_domains import BNState, using_bn
from mapsam.segmentation.dataset import LabelledFrame, read_labels
from mapsam.segmentation.inference import Labeler, evaluate, predictions


def score(
    model: nn.Module,
    samples: Sequence[LabelledFrame],
    device: torch.device,
    bn: BNState | None = None,
) -> float | None:
    """mIoU (%) of the model (with batch-norm statistics ``bn``, default its own) on
    GT-labelled samples; None when there are none."""
    if not samples:
        return None
    with using_bn(model, bn):
        return 100 * evaluate(Labeler(model, device, batch_size=4), samples).miou


def agreement(model: nn.Module, samples: Sequence[LabelledFrame], device: torch.device) -> float:
    """mIoU (%) of the model's labels against the samples' labels (training labels, no GT)
    beyond chance (:attr:`ConfusionMatrix.miou_beyond_chance`): how far a network agrees with
    labels it was not trained on, where plain mIoU rises for a network that merely spreads its
    guesses over more classes."""
    return 100 * evaluate(Labeler(model, device, batch_size=4), samples).miou_beyond_chance


@dataclass
class TeacherTally:
    """Training labels against GT, beside the network on the same pixels of the same frames.

    The labels' mIoU with unlabelled pixels counted as misses (``label_miou``) is a lower bound
    of what they teach: it counts the pixels the map never saw. So the labels are also scored on
    the pixels they cover (``label_miou_covered``, ``label_coverage`` % of the GT pixels) beside
    the network there (``network_miou_covered``); their difference is
    ``teacher_margin_covered``. Shared by ``adapt``'s rounds and the online loop's keyframes."""

    labels_all: ConfusionMatrix = field(default_factory=ConfusionMatrix)
    labels_covered: ConfusionMatrix = field(default_factory=ConfusionMatrix)
    network_covered: ConfusionMatrix = field(default_factory=ConfusionMatrix)
    gt_pixels: int = 0
    covered_pixels: int = 0

    def update(self, labels: np.ndarray, network: np.ndarray, truth: np.ndarray) -> None:
        """Add one frame: its training labels, the network's prediction, its GT."""
        # GT only where the labels say something
        seen = np.where(labels != nyu40.UNKNOWN, truth, nyu40.UNKNOWN)
        self.labels_all.update(labels, truth)
        self.labels_covered.update(labels, seen)
        self.network_covered.update(network, seen)
        self.gt_pixels += int((truth != nyu40.UNKNOWN).sum())
        self.covered_pixels += int((seen != nyu40.UNKNOWN).sum())

    def scores(self) -> dict[str, float | None]:
        """The :data:`TEACHER_KEYS` in %; None where no GT (or no labelled GT pixel) was seen."""
        out: dict[str, float] = {}
        if self.gt_pixels:
            out["label_miou"] = 100 * self.labels_all.miou
            out["label_coverage"] = 100 * self.covered_pixels / self.gt_pixels
        if self.covered_pixels:
            out["label_miou_covered"] = 100 * self.labels_covered.miou
            out["network_miou_covered"] = 100 * self.network_covered.miou
            out["teacher_margin_covered"] = out["label_miou_covered"] - out["network_miou_covered"]
        return {k: out.get(k) for k in TEACHER_KEYS}


def score_teacher(
    model: nn.Module, samples: Sequence[LabelledFrame], device: torch.device
) -> dict[str, float | None]:
    """How good a round's training labels are, and how much better than the network they teach
    (:class:`TeacherTally`; the network with its own statistics, before training). All None
    without GT."""
    tally = TeacherTally()
    scored = [s for s in samples if s.scene.has_gt]
    for s, net in predictions(Labeler(model, device, batch_size=4), scored):
        truth = s.scene.read_gt(s.frame_id)
        if truth is not None and truth.any():
            tally.update(read_labels(s), net, truth)
    return tally.scores()


TEACHER_KEYS = (
    "label_miou",
    "label_coverage",
    "label_miou_covered",
    "network_miou_covered",
    "teacher_margin_covered",
)
"""What :func:`score_teacher` gives for each round's training labels."""


def mean_of(values: Sequence[float | None]) -> float | None:
    kept = [v for v in values if v is not None]
    return statistics.fmean(kept) if kept else None


def was_merged(steps: Sequence[dict[str, Any]]) -> bool:
    """Whether every step kept a merged network and scored its trained weights beside it."""
    return bool(steps) and all(s.get("trained") for s in steps)


def summarize(record: dict[str, Any]) -> dict[str, Any]:
    """Mean before/after gain per scene, forgetting of earlier scenes, drop on source val."""
    steps = record["steps"]
    gains = [s["after"] - s["before"] for s in steps if s["after"] is not None]
    out: dict[str, Any] = {
        "mean_source_model": mean_of([record["baseline"]["scenes"][s["scene"]] for s in steps]),
        "mean_before": mean_of([s["before"] for s in steps]),
        "mean_after": mean_of([s["after"] for s in steps]),
        "mean_gain": mean_of(gains),
        "mean_label_miou": mean_of([s["label_miou"] for s in steps]),
        "mean_teacher_margin": mean_of(
            [
                s["label_miou"] - s["before"]
                for s in steps
                if s["label_miou"] is not None and s["before"] is not None
            ]
        ),
        "mean_teacher_margin_covered": mean_of([s.get("teacher_margin_covered") for s in steps]),
    }
    rounds = [s.get("rounds") or [] for s in steps]
    if any(len(r) > 1 for r in rounds):  # per round: what relabelling with the adapted net paid
        out["rounds"] = [
            {
                "round": k + 1,
                "mean_label_miou": mean_of([r[k]["label_miou"] for r in rounds if len(r) > k]),
                "mean_teacher_margin": mean_of(
                    [r[k]["teacher_margin"] for r in rounds if len(r) > k]
                ),
                "mean_teacher_margin_covered": mean_of(
                    [r[k].get("teacher_margin_covered") for r in rounds if len(r) > k]
                ),
                "mean_gain": mean_of([r[k]["gain"] for r in rounds if len(r) > k]),
            }
            for k in range(max(len(r) for r in rounds))
        ]
    trained = [s.get("trained") for s in steps]
    merged = was_merged(steps)  # then also what the trained weights scored
    if merged:
        pairs = zip(trained, steps, strict=True)
        trained_gains = [t["after"] - s["before"] for t, s in pairs if s["before"] is not None]
        out["mean_gain_trained"] = mean_of(trained_gains)
    base = record["baseline"]["source_val"]
    independent = [s["source_val_after"] for s in steps if s.get("source_val_after") is not None]
    if independent and base is not None:
        out["source_val_change"] = mean_of(independent) - base
        if merged:
            unmerged = [t["source_val_after"] for t in trained]
            out["source_val_change_trained"] = mean_of(unmerged) - base
        adapted = [s.get("source_val_after_adapted_bn") for s in steps]
        if all(v is not None for v in adapted):
            out["source_val_change_adapted_bn"] = mean_of(adapted) - base
    final = record.get("final")
    if final:
        out["mean_final"] = mean_of(list(final["scenes"].values()))
        out["forgetting"] = mean_of(
            [s["after"] - final["scenes"][s["scene"]] for s in steps[:-1] if s["after"] is not None]
        )
        now = final["source_val"]
        out["source_val_change"] = now - base if base is not None and now is not None else None
    return out


def trained_end(record: dict[str, Any]) -> dict[str, Any] | None:
    """A merged run (``--merge`` < 1) as its trained weights scored it, before the merge: the
    same training kept whole; None when the run kept its trained weights. A sequence has no
    final scores there (each scene went on from the merged network)."""
    steps = record["steps"]
    if not was_merged(steps):
        return None
    plain = [
        {**s, **s["trained"], "merge": 1.0, "trained": None, "source_val_after_adapted_bn": None}
        for s in steps
    ]
    out = {k: v for k, v in record.items() if k != "final"} | {"steps": plain}
    return out | {"summary": summarize(out)}

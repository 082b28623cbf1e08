"""Could a scene's recipe be chosen without GT? Two finished ``mapsam adapt`` runs, side by side.

``bn-domain`` gains most where the source model is weak for a place and loses where it is
already good; ``bn-blend`` the other way round. A selector that needs no GT would have to read
the difference off something a user has. This scores, per scene of two independent-mode runs
on the same scenes (run A and run B, say ``bn-domain`` and ``bn-blend``):

- each kept network's (the last round's) gain over the source model on the scene's validation
  frames (GT);
- their mean confidence and entropy on the frames of the training part that have no training
  label in the last round (``--every 2`` leaves every other one): no GT, not trained on;
- before any training, how the source model's mean confidence on the training frames moves
  when its batch-norm statistics are the scene's own (AdaBN's estimate): no label at all;
- the gain of both networks' probabilities averaged (an ensemble: two domain sets, twice the
  inference).

and the mean gain of each run, of picking per scene the network with the lower entropy, of
picking B where the scene's statistics lower the source model's confidence, and of the better
of the two picked with GT's hindsight.

    .venv/bin/python benchmarks/recipe_choice.py RUN_A RUN_B [RUN_A RUN_B ...]

Run it from the folder ``mapsam adapt`` ran in: the runs record their scene paths as given.
"""

from __future__ import annotations

import argparse
import statistics
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from mapsam import labels as nyu40
from mapsam.data import Scene
from mapsam.data.label_folder import label_path
from mapsam.data.selection import select_frames
from mapsam.device import pick_device
from mapsam.errors import InputError
from mapsam.evaluation import ConfusionMatrix
from mapsam.io import read_json
from mapsam.segmentation.bn_domains import SOURCE, bn_state, settle_statistics, using_bn
from mapsam.segmentation.checkpoint import load_checkpoint
from mapsam.segmentation.inference import Labeler
from mapsam.segmentation.model import image_batches

RECORD = "adapt.json"


@dataclass
class Signals:
    """A network's mean confidence and entropy (nats) over frames, from their probabilities."""

    confidence: float
    entropy: float


@dataclass
class Row:
    """One scene: the two networks' gains, their ensemble's, their signals without GT, and the
    source model's confidence change under the scene's own statistics."""

    gains: tuple[float, float]
    ensemble: float
    signals: tuple[Signals, Signals]
    stats_conf: float


def probabilities(labeler: Labeler, scene: Scene, frames: Sequence[int]) -> list[torch.Tensor]:
    """The network's class probabilities (N,40,H,W) per batch of ``frames``."""
    step = labeler.batch_size
    batches = [frames[i : i + step] for i in range(0, len(frames), step)]
    return [labeler.predict(np.stack([scene.read_rgb(i) for i in b]), scene).probs for b in batches]


def signals(probs: list[torch.Tensor]) -> Signals:
    """Mean top-class probability and entropy over every pixel of ``probs``."""
    conf = torch.cat([p.amax(1).flatten() for p in probs])
    ent = torch.cat([-(p * p.clamp_min(1e-8).log()).sum(1).flatten() for p in probs])
    return Signals(conf.mean().item(), ent.mean().item())


def miou(probs: list[torch.Tensor], scene: Scene, frames: Sequence[int]) -> float:
    """mIoU (%) of the argmax of ``probs`` against the frames' GT."""
    cm = ConfusionMatrix()
    labels = np.concatenate([nyu40.channel_to_class(p.argmax(1).cpu().numpy()) for p in probs])
    for pred, i in zip(labels, frames, strict=True):
        cm.update(pred, scene.read_gt(i))
    return 100 * cm.miou


def statistics_confidence_change(labeler: Labeler, scene: Scene, frames: Sequence[int]) -> float:
    """How the source model's mean confidence on ``frames`` moves when its batch-norm statistics
    are the scene's own, estimated on those frames; the model's own are put back after."""
    model = labeler.model
    before = signals(probabilities(labeler, scene, frames)).confidence
    images = [scene.read_rgb(i) for i in frames]
    with using_bn(model, bn_state(model)):  # the model's own statistics back after the block
        settle_statistics(model, image_batches(images, labeler.batch_size, labeler.device), 1.0)
        after = signals(probabilities(labeler, scene, frames)).confidence
    return after - before


def network(path: Path, device: torch.device, domain: str = "auto") -> Labeler:
    """The network in ``path`` (a run's kept one: its domain's set applied by scene; the source
    checkpoint with ``domain`` ``source``: its own tensors, whatever sets it holds)."""
    ckpt = load_checkpoint(path, device=device)
    return Labeler(
        ckpt.model.eval(), device, batch_size=4, bn_domains=ckpt.bn_domains, domain=domain
    )


def compare(run_a: Path, run_b: Path, device: torch.device) -> list[Row]:
    """One row per scene of two independent-mode runs on the same scenes, each printed."""
    runs = (run_a, run_b)
    records = [read_json(r / RECORD, "adapt record") for r in runs]
    for run, rec in zip(runs, records, strict=True):
        if rec["config"]["mode"] != "independent":
            mode = rec["config"]["mode"]
            raise InputError(f"{run / RECORD}: a {mode} run; give independent-mode runs")
    steps_b = {s["scene"]: s for s in records[1]["steps"]}
    source = network(Path(records[0]["checkpoint"]), device, SOURCE)
    rows = []
    for scene_dir, step_a in zip(records[0]["scenes"], records[0]["steps"], strict=True):
        if step_a["scene"] not in steps_b:
            raise InputError(f"{run_b / RECORD}: no scene {step_a['scene']}")
        scene = Scene(Path(scene_dir))
        sel = select_frames(scene)
        val = sel.validation
        if not val:
            raise InputError(f"{scene.root}: no GT validation frames to score")
        region = [i for i in sel.frames if i < val[0]]
        labelled = Path(step_a["rounds"][-1]["labels"])
        train = [i for i in region if label_path(labelled, i).is_file()]
        unlabelled = sorted(set(region) - set(train))
        if not unlabelled:
            raise InputError(f"{labelled}: labels every training frame; none is left unseen")
        base = miou(probabilities(source, scene, val), scene, val)
        steps = (step_a, steps_b[step_a["scene"]])
        nets = [network(run / s["model"], device) for run, s in zip(runs, steps, strict=True)]
        on_val = [probabilities(n, scene, val) for n in nets]
        gains = (miou(on_val[0], scene, val) - base, miou(on_val[1], scene, val) - base)
        mixed = [(a + b) / 2 for a, b in zip(*on_val, strict=True)]
        ensemble = miou(mixed, scene, val) - base
        sig = (signals(probabilities(nets[0], scene, unlabelled)),
               signals(probabilities(nets[1], scene, unlabelled)))  # fmt: skip
        stats_conf = statistics_confidence_change(source, scene, train)
        rows.append(Row(gains, ensemble, sig, stats_conf))
        print(
            f"{run_a.name} {scene.name} | {gains[0]:+.2f} / {gains[1]:+.2f} | {ensemble:+.2f} | "
            f"{sig[0].confidence:.3f} / {sig[1].confidence:.3f} | "
            f"{sig[0].entropy:.3f} / {sig[1].entropy:.3f} | {stats_conf:+.3f}",
            flush=True,
        )
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "runs", type=Path, nargs="+", metavar="RUN",
        help="finished `mapsam adapt` runs in pairs on the same scenes (say bn-domain, bn-blend)",
    )  # fmt: skip
    args = parser.parse_args()
    if len(args.runs) % 2:
        parser.error("give the runs in pairs: RUN_A RUN_B [RUN_A RUN_B ...]")
    device = pick_device("auto")
    print(
        "run scene | gain A / B | ensemble | confidence A / B | entropy A / B | statistics' conf."
    )
    rows = [
        r
        for a, b in zip(args.runs[::2], args.runs[1::2], strict=True)
        for r in compare(a, b, device)
    ]
    picks = {
        "A": [r.gains[0] for r in rows],
        "B": [r.gains[1] for r in rows],
        "ensemble": [r.ensemble for r in rows],
        "lower entropy": [r.gains[int(r.signals[1].entropy < r.signals[0].entropy)] for r in rows],
        "B where the statistics lower confidence": [r.gains[int(r.stats_conf < 0)] for r in rows],
        "better with GT's hindsight": [max(r.gains) for r in rows],
    }
    for name, gains in picks.items():
        low = sum(g < 1 for g in gains)
        print(f"mean gain, {name}: {statistics.fmean(gains):+.2f} ({low} below +1)")


if __name__ == "__main__":
    main()

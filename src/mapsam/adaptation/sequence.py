"""``adapt_sequence``: fine-tune DeepLabV3 on each scene in turn, with replay; score forgetting.

For scene k the network starts from the weights adapted on scenes 0..k-1 and trains on the
scene's own labels (pseudo or refined, never GT) for the frames before its validation part,
mixed 1:1 with a replay pool (earlier scenes' training frames + a share of the source set).
Scores are mIoU against GT on each scene's validation frames (the last 20% of its valid frames,
which the evaluation protocol keeps out of the pseudo-label study): before and after adapting on
it, and, at the end, on every scene and on the source validation set, next to the unadapted
source model's. Each scene's checkpoint is written as it trains, so a killed run resumes where
it stopped and ends with the same weights.
"""

from __future__ import annotations

import dataclasses
import math
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from torch import nn

from mapsam.adaptation.config import AdaptConfig
from mapsam.adaptation.replay import mixed_plan, replay_pool
from mapsam.adaptation.weight_merge import merge_state
from mapsam.config import from_args, to_dict
from mapsam.data.fingerprint import scene_id
from mapsam.data.label_folder import label_path
from mapsam.data.scannet import Scene
from mapsam.data.selection import select_frames, split_valid
from mapsam.device import pick_device, seed_everything
from mapsam.errors import InputError
from mapsam.evaluation import ConfusionMatrix
from mapsam.io import read_json, write_json
from mapsam.pipeline.executor import ExecutorConfig, execute
from mapsam.pipeline.layout import METRICS_FILE as PIPELINE_METRICS
from mapsam.pipeline.layout import SceneRun
from mapsam.pipeline.stage_dir import is_complete
from mapsam.segmentation.bn_domains import (
    SOURCE,
    BNRouting,
    BNState,
    apply_bn_state,
    bn_state,
    scene_domain,
    using_bn,
)
from mapsam.segmentation.checkpoint import load_checkpoint, save_checkpoint
from mapsam.segmentation.dataset import (
    LabelledFrame,
    SegmentationDataset,
    read_labels,
    scene_frames,
)
from mapsam.segmentation.inference import Labeler, evaluate
from mapsam.segmentation.train import fit

if TYPE_CHECKING:
    from mapsam.pipeline.config import RunConfig
    from mapsam.pipeline.run import Models

ADAPT_KIND = "adapt"
"""The kind of folder ``mapsam adapt`` owns (see mapsam.output_folder)."""
METRICS_FILE = "adapt.json"
MODEL_FILE = "model.pt"
"""The sequential run's final network, with batch-norm statistics per domain."""
MODELS_DIR = "models"
"""The independent run's networks, one per scene."""
FIGURE_FILE = "adapt.png"
LABELS_DIR = "labels"
"""Inside the adaptation run: the pipeline run that labels scenes when no --labels-from is given."""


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


def checkpoint_path(root: Path, position: int, scene_name: str) -> Path:
    return root / "checkpoints" / f"{position:02d}_{scene_name}.pt"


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


def score_labels(samples: Sequence[LabelledFrame]) -> float | None:
    """mIoU of the training labels themselves against GT (how good the teacher was)."""
    cm = ConfusionMatrix()
    scored = False
    for s in samples:
        truth = s.scene.read_gt(s.frame_id) if s.scene.has_gt else None
        if truth is not None and truth.any():
            cm.update(read_labels(s), truth)
            scored = True
    return 100 * cm.miou if scored else None


class SceneLabeller:
    """Labels a scene with the full pipeline (segment, map, render, refine) using the model as
    adapted so far; outputs live in ``RUN/labels`` and are reused on resume."""

    def __init__(self, root: Path, cfg: AdaptConfig, device: torch.device) -> None:
        self.job = LabelJob(root / LABELS_DIR, labelling_config(cfg), cfg.labels)
        self.device = device
        self._sam = None

    def __call__(self, scene_dir: Path, model: nn.Module, weights: Path) -> Path:
        from mapsam.refinement.backends import build_segmenter

        if self._sam is None:
            self._sam = build_segmenter(self.job.cfg.sam)
        return self.job.run(scene_dir, self.job.models(model, weights, self._sam, self.device))


def labelling_config(cfg: AdaptConfig) -> RunConfig:
    """The pipeline settings that label scenes here: ``--pipeline-config``'s, at the run's size."""
    from mapsam.pipeline.config import RunConfig

    record = read_json(cfg.pipeline_config, "pipeline config") if cfg.pipeline_config else {}
    run_cfg = from_args(RunConfig, record)
    run_cfg.frames.size, run_cfg.frames.label_map = cfg.size, cfg.label_map
    return run_cfg


@dataclass
class LabelJob:
    """The pipeline on one scene of ``RUN/labels``; returns its ``labels`` folder. As a job of
    :mod:`mapsam.pipeline.executor` it labels with the source ``checkpoint`` (the independent
    mode's teacher for every scene), loaded once per worker."""

    root: Path
    cfg: RunConfig
    labels: str
    checkpoint: Path | None = None
    device: str = "auto"

    def models(self, model: nn.Module, weights: Path, sam: Any, device: torch.device) -> Models:
        """The pipeline's models around ``model``; its weights file ``weights`` keys the labels."""
        from mapsam.io import file_sha256
        from mapsam.pipeline.run import Models

        labeler = Labeler(model, device, batch_size=self.cfg.network.batch_size)
        return Models(labeler, sam, file_sha256(weights))

    def models_key(self) -> str:
        from mapsam.pipeline.stage_dir import params_key

        sam = to_dict(self.cfg.sam)
        return params_key({"checkpoint": str(self.checkpoint), "sam": sam, "device": self.device})

    def load_models(self) -> Models:
        from mapsam.refinement.backends import build_segmenter

        device = pick_device(self.device)
        model = load_checkpoint(self.checkpoint, device=device).model
        return self.models(model, self.checkpoint, build_segmenter(self.cfg.sam), device)

    def run(self, scene_dir: Path, models: Models) -> Path:
        from mapsam.pipeline.run import run_scene

        metrics = run_scene(Path(scene_dir), self.root, self.cfg, models)
        return self.root / metrics["dirs"][self.labels]


def labels_from_run(run_root: Path, scene: Scene, labels: str) -> Path:
    """The label folder a finished ``mapsam run`` made for ``scene``, found by the scene's id
    (its folder name only says where to look first: another room may share it)."""
    run_root = Path(run_root)
    want = scene_id(scene)
    own = SceneRun(run_root, scene.name).metrics
    candidates = [own, *sorted(p for p in run_root.glob(f"*/{PIPELINE_METRICS}") if p != own)]
    found = {p: read_json(p, "pipeline metrics") for p in candidates if p.is_file()}
    if not found:
        raise InputError(f"{own}: {scene.name}'s pipeline metrics not found")
    metrics = next((m for m in found.values() if m.get("scene_id") == want), None)
    if metrics is None:
        same_name = found.get(own)
        note = (
            f"; {own.parent} holds another scene (id {same_name.get('scene_id', 'not recorded')})"
            if same_name
            else ""
        )
        raise InputError(
            f"{run_root}: no outputs of scene {scene.root} (id {want}){note}; "
            "run `mapsam run` on this scene first"
        )
    folder = run_root / metrics["dirs"][labels]
    if not folder.is_dir():
        raise InputError(f"{folder}: {labels} label folder of {scene.name} not found")
    key = metrics.get("keys", {}).get(labels)
    if key is not None and not is_complete(folder, key):
        raise InputError(
            f"{folder}: changed since {run_root}'s metrics were written (a re-run that did not "
            "finish?); finish it with `mapsam run` before adapting on its labels"
        )
    return folder


def _mean(values: Sequence[float | None]) -> float | None:
    kept = [v for v in values if v is not None]
    return statistics.fmean(kept) if kept else None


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


def was_merged(steps: Sequence[dict[str, Any]]) -> bool:
    """Whether every step kept a merged network and scored its trained weights beside it."""
    return bool(steps) and all(s.get("trained") for s in steps)


def summarize(record: dict[str, Any]) -> dict[str, Any]:
    """Mean before/after gain per scene, forgetting of earlier scenes, drop on source val."""
    steps = record["steps"]
    gains = [s["after"] - s["before"] for s in steps if s["after"] is not None]
    out: dict[str, Any] = {
        "mean_source_model": _mean([record["baseline"]["scenes"][s["scene"]] for s in steps]),
        "mean_before": _mean([s["before"] for s in steps]),
        "mean_after": _mean([s["after"] for s in steps]),
        "mean_gain": _mean(gains),
        "mean_label_miou": _mean([s["label_miou"] for s in steps]),
        "mean_teacher_margin": _mean(
            [
                s["label_miou"] - s["before"]
                for s in steps
                if s["label_miou"] is not None and s["before"] is not None
            ]
        ),
    }
    trained = [s.get("trained") for s in steps]
    merged = was_merged(steps)  # then also what the trained weights scored
    if merged:
        pairs = zip(trained, steps, strict=True)
        trained_gains = [t["after"] - s["before"] for t, s in pairs if s["before"] is not None]
        out["mean_gain_trained"] = _mean(trained_gains)
    base = record["baseline"]["source_val"]
    independent = [s["source_val_after"] for s in steps if s.get("source_val_after") is not None]
    if independent and base is not None:
        out["source_val_change"] = _mean(independent) - base
        if merged:
            unmerged = [t["source_val_after"] for t in trained]
            out["source_val_change_trained"] = _mean(unmerged) - base
        adapted = [s.get("source_val_after_adapted_bn") for s in steps]
        if all(v is not None for v in adapted):
            out["source_val_change_adapted_bn"] = _mean(adapted) - base
    final = record.get("final")
    if final:
        out["mean_final"] = _mean(list(final["scenes"].values()))
        out["forgetting"] = _mean(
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


def parallel_labelling(cfg: AdaptConfig, executor: ExecutorConfig) -> bool:
    """Whether the scenes are labelled up front by ``executor`` (Ray), not one by one here.

    Only the independent mode labels every scene with the same model, the source checkpoint, so
    only its labelling can run in parallel, with the same labels as labelling scene by scene.
    The sequential mode labels scene k with the model adapted on scenes 0..k-1: it is refused
    (label with the source model up front by ``mapsam run --executor ray`` and pass its folder
    as ``--labels-from``: another experiment, on the source model's labels). With
    ``--labels-from`` nothing is labelled here."""
    if executor.executor == "local":
        return False
    if cfg.labels_from is not None:
        print("notice: --labels-from is given, so no scene is labelled here: the executor has "
              "nothing to do", file=sys.stderr)  # fmt: skip
        return False
    if cfg.mode == "sequential":
        raise InputError(
            f"--executor {executor.executor} labels scenes in parallel, but --mode sequential "
            "labels each scene with the model adapted on the scenes before it; use --mode "
            "independent, or label every scene with the source model first (`mapsam run SCENES "
            "--executor ray --out RUN`) and adapt on those labels with --labels-from RUN"
        )
    return True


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

    ``source_train`` feeds replay and ``source_val`` scores forgetting; None takes the scenes the
    checkpoint's record names. ``executor`` labels the scenes (see :func:`parallel_labelling`)."""
    root = Path(out)
    cfg.replay.validate()
    executor = (executor or ExecutorConfig()).validate()
    parallel = parallel_labelling(cfg, executor)
    if len(scene_dirs) == 0:
        raise InputError("no scenes to adapt on")

    def read(d: str | Path) -> Scene:
        return Scene(d, size=cfg.size, label_map=cfg.label_map)

    scenes = [read(d) for d in scene_dirs]
    names = [s.name for s in scenes]
    if len(set(names)) != len(names):
        raise InputError(f"scene folder names must be unique, got {names}")
    device = pick_device(cfg.train.device)
    seed_everything(cfg.train.seed)
    ckpt = load_checkpoint(checkpoint, device=device)
    model = ckpt.model
    source_weights = {k: v.clone() for k, v in model.state_dict().items()}
    replay_cfg = dataclasses.replace(cfg.replay, mix=cfg.replay_mix())
    only_bn = cfg.train_params == "bn"  # a domain's own scale and shift, nothing shared
    if only_bn and (cfg.bn != "domain" or replay_cfg.mix > 0):
        raise InputError(
            "--train-params bn trains batch norm's scale and shift per domain: it needs --bn "
            "domain and no replay (--mix 0; replayed frames would train nothing they use)"
        )
    source_bn = bn_state(model, affine=only_bn)
    domain_bn: dict[str, BNState] = {}
    train_cfg = dataclasses.replace(
        cfg.train, freeze_bn=cfg.bn == "frozen", lr=cfg.bn_lr if only_bn else cfg.train.lr
    )
    if only_bn:
        for name, p in model.named_parameters():
            p.requires_grad_(name in source_bn)
    merge = cfg.merge_share()
    if not 0 <= merge <= 1:
        raise InputError(f"--merge {merge:g}: the share of the trained weights must be in [0, 1]")
    own_per_batch = train_cfg.batch_size / (1 + replay_cfg.mix)
    if cfg.bn == "domain" and replay_cfg.mix > 0 and own_per_batch < 2:
        raise InputError(
            f"--bn domain with replay: batches of {train_cfg.batch_size} at --mix "
            f"{replay_cfg.mix:g} hold {own_per_batch:.1f} of the scene's own frames, and batch "
            "norm needs 2 of them to adapt the scene's statistics; use --batch-size "
            f">= {math.ceil(2 * (1 + replay_cfg.mix))} or a smaller --mix"
        )
    source_train = recorded_scenes(source_train, ckpt.config, "scenes")
    source_val = recorded_scenes(source_val, ckpt.config, "val_scenes")
    sources = [read(d) for d in source_train]
    source_frames = [f for s in sources for f in scene_frames(s, select_frames(s).valid)]
    source_set = set(source_frames)  # which replay frames the source statistics normalise
    source_val_frames = [f for s in (read(d) for d in source_val) for f in scene_frames(s)]
    labeller = SceneLabeller(root, cfg, device) if cfg.labels_from is None else None
    label_dirs = None
    if parallel:  # every scene's teacher is the source model: label them all up front
        job = dataclasses.replace(
            labeller.job, checkpoint=Path(checkpoint), device=cfg.train.device
        )
        label_dirs = execute(job, [s.root for s in scenes], executor)

    val_sets = {s.name: scene_frames(s, select_frames(s).validation) for s in scenes}
    record: dict[str, Any] = {
        "config": to_dict(cfg),
        "checkpoint": str(Path(checkpoint).resolve()),
        "scenes": [str(s.root.resolve()) for s in scenes],
        "source_train": [str(s.root.resolve()) for s in sources],
        "source_val": [str(Path(d).resolve()) for d in source_val],
        "baseline": {
            "scenes": {n: score(model, v, device) for n, v in val_sets.items()},
            "source_val": score(model, source_val_frames, device),
        },
        "steps": [],
    }
    earlier: list[list[LabelledFrame]] = []
    weights = Path(checkpoint)
    for k, scene in enumerate(scenes):
        start = time.perf_counter()
        domain = scene_domain(scene)
        if cfg.mode == "independent":
            model.load_state_dict(source_weights)
            weights = Path(checkpoint)
        if cfg.bn == "domain" and cfg.mode == "sequential":  # go on from this domain's so far
            apply_bn_state(model, domain_bn.get(domain, source_bn))
        if label_dirs is not None:
            label_dir = label_dirs[k]
        elif labeller is not None:
            label_dir = labeller(scene.root, model, weights)
        else:
            label_dir = labels_from_run(cfg.labels_from, scene, cfg.labels)
        split = split_scene(scene, label_dir)
        if len(split.train) < train_cfg.batch_size:
            raise InputError(
                f"{scene.root}: {len(split.train)} labelled training frames in {label_dir} "
                f"(frames before the validation part); adapting needs at least "
                f"{train_cfg.batch_size} (the batch size)"
            )
        current = scene_frames(scene, split.train, label_dir)
        pool = replay_pool(earlier if cfg.mode == "sequential" else [], source_frames, replay_cfg)
        dataset = SegmentationDataset(current + pool, cfg.augment, seed=train_cfg.seed)
        # Independent scenes train as if each came first: same order as adapting it alone.
        order_seed = k if cfg.mode == "sequential" else 0
        plan = mixed_plan(len(current), len(pool), replay_cfg.mix, train_cfg.seed, order_seed)
        before = score(model, val_sets[scene.name], device)
        target = checkpoint_path(root, k, scene.name)
        # Merging comes after training, so the share is not part of what trains: a run at
        # another --merge reuses these checkpoints (copy the run folder) and only scores.
        run_record = {
            "adapt": {name: v for name, v in to_dict(cfg).items() if name != "merge"},
            "position": k,
            "scene": str(scene.root.resolve()),
            "scene_id": scene_id(scene),
            "labels": str(label_dir.resolve()),
            "init": str(weights.resolve()),
            "replay_frames": len(pool),
        }
        start_state = (  # the weights the scene starts from, kept only when merging
            {k: v.clone() for k, v in model.state_dict().items()} if merge < 1 else None
        )
        routing = None
        if cfg.bn == "domain" and pool:  # replay frames keep their own domain's statistics
            stored = {SOURCE: source_bn, **domain_bn}
            routing = replay_routing(len(current), pool, source_set, domain, stored)
        result = fit(
            model,
            dataset,
            train_cfg,
            ckpt.backbone,
            target,
            plan=plan,
            run_config=run_record,
            routing=routing,
        )
        trained = None
        if merge < 1:  # score the trained end too, then keep the network part of the way there
            trained = {"after": score(model, val_sets[scene.name], device)}
            if cfg.mode == "independent":
                own = source_bn if cfg.bn == "domain" else None
                trained["source_val_after"] = score(model, source_val_frames, device, own)
            model.load_state_dict(merge_state(start_state, model.state_dict(), merge))
        adapted_bn = None
        if cfg.bn == "domain":  # keep the domain's statistics, give the model back the source's
            adapted_bn = domain_bn[domain] = bn_state(model, affine=only_bn)
            apply_bn_state(model, source_bn)
        step = {
            "scene": scene.name,
            "position": k,
            "labels": str(label_dir),
            "train_frames": len(current),
            "replay_frames": len(pool),
            "val_frames": len(split.val),
            "label_miou": score_labels(current),
            "domain": domain,
            "before": before,
            "after": score(model, val_sets[scene.name], device, adapted_bn),
            "loss": [h["loss"] for h in result.history],
            "train_seconds": sum(h["train_seconds"] for h in result.history),
            "seconds": time.perf_counter() - start,
            "checkpoint": str(target.relative_to(root)),
            "merge": merge,
            "trained": trained,
        }
        if cfg.mode == "independent":  # each scene's model is its own: score and keep it here
            step["source_val_after"] = score(model, source_val_frames, device)
            if adapted_bn is not None:  # the same run under --bn adapt: adapted statistics
                step["source_val_after_adapted_bn"] = score(
                    model, source_val_frames, device, adapted_bn
                )
            step["model"] = str(
                save_model(root / MODELS_DIR / f"{scene.name}.pt", model, ckpt.backbone,
                           {**run_record, "merge": merge},
                           {domain: adapted_bn} if adapted_bn else {}).relative_to(root)
            )  # fmt: skip
        record["steps"].append(step)
        record["summary"] = summarize(record)
        write_json(root / METRICS_FILE, record)
        if on_scene is not None:
            on_scene(step)
        earlier.append(current)
        weights = target
    if cfg.mode == "sequential":
        record["final"] = {
            "scenes": {
                s.name: score(model, val_sets[s.name], device, domain_bn.get(scene_domain(s)))
                for s in scenes
            },
            "source_val": score(model, source_val_frames, device),
        }
        save_model(root / MODEL_FILE, model, ckpt.backbone, record["config"], domain_bn)
    record["summary"] = summarize(record)
    write_json(root / METRICS_FILE, record)
    return record


def save_model(
    path: Path, model: nn.Module, backbone: str, config: dict, domains: dict[str, BNState]
) -> Path:
    """The adapted network as ``segment``/``run``/``online`` take it: the model's own (source)
    batch-norm statistics in its weights, the adapted ones per domain beside them."""
    save_checkpoint(path, model, backbone, {"adapt": config}, bn_domains=domains)
    return path

"""Where a scene's training labels come from: a finished ``mapsam run``, or the pipeline run
here with the network of the moment (the continual loop: a better network labels again).
"""

from __future__ import annotations

import dataclasses
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from torch import nn

from mapsam.adaptation.config import AdaptConfig
from mapsam.adaptation.layout import labels_root
from mapsam.config import from_args, to_dict, unknown_keys
from mapsam.data.fingerprint import scene_id
from mapsam.data.scannet import Scene
from mapsam.device import pick_device
from mapsam.errors import InputError
from mapsam.io import read_json
from mapsam.pipeline.executor import ExecutorConfig
from mapsam.pipeline.layout import METRICS_FILE as PIPELINE_METRICS
from mapsam.pipeline.layout import SceneRun
from mapsam.pipeline.stage_dir import changed_files, is_complete
from mapsam.segmentation.checkpoint import load_checkpoint
from mapsam.segmentation.inference import Labeler

if TYPE_CHECKING:
    from mapsam.pipeline.config import RunConfig
    from mapsam.pipeline.run import Models


class SceneLabeller:
    """Labels a scene with the pipeline (segment, map, render, and refine when the labels are
    the refined ones) using the network it is given; each round's outputs live in a pipeline
    run of their own (:func:`mapsam.adaptation.layout.labels_root`) and are reused on resume."""

    def __init__(self, root: Path, cfg: AdaptConfig, device: torch.device) -> None:
        self.root = root
        self.job = LabelJob(labels_root(root, 0), labelling_config(cfg), cfg.labels)
        self.device = device
        self._sam = None

    def __call__(self, scene_dir: Path, model: nn.Module, weights: Path, round_: int = 0) -> Path:
        from mapsam.refinement.backends import build_sam

        if self._sam is None and self.job.refines:
            self._sam = build_sam(self.job.cfg.sam)
        job = dataclasses.replace(self.job, root=labels_root(self.root, round_))
        return job.run(scene_dir, job.models(model, weights, self._sam, self.device))


def labelling_config(cfg: AdaptConfig) -> RunConfig:
    """The pipeline settings that label scenes here, at the run's size: ``--pipeline-config``'s,
    else those of the ``--labels-from`` run (so later rounds label as the first round did),
    else the defaults."""
    from mapsam.pipeline.config import RunConfig
    from mapsam.pipeline.layout import CONFIG_FILE

    path = cfg.pipeline_config
    if path is None and cfg.labels_from is not None and (cfg.labels_from / CONFIG_FILE).is_file():
        path = cfg.labels_from / CONFIG_FILE
    record = read_json(path, "pipeline config") if path else {}
    unknown = unknown_keys(RunConfig, record) if path == cfg.pipeline_config else []
    if unknown:
        raise InputError(
            f"{path}: {', '.join(unknown)}: not settings of `mapsam run` (a config.json a run "
            "wrote holds only those)"
        )
    run_cfg = from_args(RunConfig, record)
    run_cfg.frames.size, run_cfg.frames.label_map = cfg.scene.size, cfg.scene.label_map
    run_cfg.frames.validate()  # before any scene is labelled: a bad setting is refused first
    run_cfg.map.validate(auto=True)
    run_cfg.sam.validate()
    return run_cfg


@dataclass
class LabelJob:
    """The pipeline on one scene of ``RUN/labels``; returns its ``labels`` folder. As a job of
    :mod:`mapsam.pipeline.executor` it labels with the source ``checkpoint`` (the independent
    mode's teacher for every scene), loaded once per worker. Pseudo-labels stop the pipeline
    after the ray cast: SAM would refine labels nobody trains on."""

    root: Path
    cfg: RunConfig
    labels: str
    checkpoint: Path | None = None
    device: str = "auto"

    @property
    def refines(self) -> bool:
        return self.labels == "refined"

    def models(self, model: nn.Module, weights: Path, sam: Any, device: torch.device) -> Models:
        """The pipeline's models around ``model``; its weights file ``weights`` keys the labels."""
        from mapsam.io import file_sha256
        from mapsam.pipeline.run import Models

        labeler = Labeler(model, device, batch_size=self.cfg.network.batch_size)
        return Models(labeler, sam, file_sha256(weights))

    def models_key(self) -> str:
        from mapsam.pipeline.stage_dir import params_key

        sam = to_dict(self.cfg.sam) if self.refines else None
        return params_key({"checkpoint": str(self.checkpoint), "sam": sam, "device": self.device})

    def load_models(self) -> Models:
        from mapsam.refinement.backends import build_sam

        device = pick_device(self.device)
        model = load_checkpoint(self.checkpoint, device=device).model
        sam = build_sam(self.cfg.sam) if self.refines else None
        return self.models(model, self.checkpoint, sam, device)

    def run(self, scene_dir: Path, models: Models) -> Path:
        from mapsam.pipeline.run import run_scene

        metrics = run_scene(Path(scene_dir), self.root, self.cfg, models, refine=self.refines)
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
    changed = changed_files(folder)
    if changed:
        raise InputError(
            f"{changed[0]}: not the file `mapsam run` wrote ({len(changed)} changed since; its "
            "metrics describe other labels); re-run `mapsam run` on this scene before adapting"
        )
    return folder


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

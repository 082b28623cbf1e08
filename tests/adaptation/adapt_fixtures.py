"""What the adaptation tests share: two tiny target scenes with their labels, a source scene
and a small model, and the config that runs a recipe on them."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import torch

from conftest import write_coloured_scene
from mapsam.adaptation.config import AdaptConfig, ReplayConfig, recipe
from mapsam.data import Scene
from mapsam.data.fingerprint import scene_id
from mapsam.data.label_folder import write_labels
from mapsam.data.scene_config import SceneConfig
from mapsam.io import write_json
from mapsam.pipeline.layout import SceneRun
from mapsam.segmentation.checkpoint import save_checkpoint
from mapsam.segmentation.config import TrainConfig
from mapsam.segmentation.model import build_model

SIZE = (64, 48)


def write_inputs(root: Path) -> tuple[list[Path], Path, Path, Path]:
    """Two target scenes with label folders as a finished `mapsam run` leaves them, a source
    scene and a small model, under ``root``: (scenes, source, labels run, checkpoint)."""
    scenes = [write_coloured_scene(root / f"target_{k}", frames=10, seed=10 + k) for k in range(2)]
    source = write_coloured_scene(root / "source", frames=10, seed=1)
    labels_run = root / "labels_run"
    rng = np.random.default_rng(0)
    for d in scenes:
        scene = Scene(d, size=SIZE)
        out = SceneRun(labels_run, scene.name)
        for name in ("pseudo", "refined"):
            folder = out.root / name
            for i in scene.frame_ids:
                noisy = scene.read_gt(i).copy()
                noisy[rng.random(noisy.shape) < (0.3 if name == "pseudo" else 0.1)] = 0
                write_labels(folder, i, noisy)
        dirs = {"pseudo": f"{scene.name}/pseudo", "refined": f"{scene.name}/refined"}
        write_json(out.metrics, {"scene_id": scene_id(scene), "dirs": dirs})
    torch.manual_seed(0)
    ckpt = root / "source.pt"
    save_checkpoint(ckpt, build_model("mobilenet_v3_large", pretrained=False), "mobilenet_v3_large")
    return scenes, source, labels_run, ckpt


def config(
    labels_run: Path | None, name: str = "sequential-replay", mix: float | None = None, **changes
) -> AdaptConfig:
    """The recipe ``name`` on the tiny scenes (a small pool; ``mix`` the recipe's unless given)."""
    start = recipe(name)
    mix = start.replay.mix if mix is None else mix
    replay = ReplayConfig(replay=4, source_fraction=0.5, mix=mix)
    return dataclasses.replace(
        start,
        labels="refined",
        labels_from=labels_run,
        scene=SceneConfig(size=SIZE),
        train=TrainConfig(epochs=2, batch_size=4, lr=1e-3, device="cpu"),
        replay=replay,
        rounds=1,
        **changes,
    )


def same_weights(a: dict, b: dict) -> bool:
    return all(torch.equal(a[k], b[k]) for k in a)

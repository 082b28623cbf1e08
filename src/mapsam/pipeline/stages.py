"""The pipeline's stages on one scene, each a function over a stage folder (cached, resumable).

Every stage takes the frame ids it must produce, skips those already on disk (files are
written atomically), and records its parameters and timings in ``stage.json``. Per-frame
stages key their folder by what determines one frame's output, not by the frame list, so a
run over more frames adds only the missing ones.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from mapsam.data.label_folder import (
    confidence_path,
    label_path,
    read_confidence,
    read_labels,
    write_depth,
    write_labels,
)
from mapsam.data.scannet import Scene
from mapsam.evaluation import ConfusionMatrix, EvalConfig
from mapsam.mapping.config import RenderConfig
from mapsam.pipeline.stage_dir import StageDir
from mapsam.progress import progress
from mapsam.segmentation.inference import Segmenter

MAP_FILE = "map.npz"
MESH_FILE = "mesh.ply"


def _missing(stage_dir: Path, ids: list[int], with_confidence: bool = True) -> list[int]:
    def done(i: int) -> bool:
        return label_path(stage_dir, i).exists() and (
            not with_confidence or confidence_path(stage_dir, i).exists()
        )

    return [i for i in ids if not done(i)]


def _timed(stage: StageDir, todo: list[int], work: Callable[[list[int]], None]) -> dict:
    start = time.perf_counter()
    work(todo)
    seconds = time.perf_counter() - start
    return {
        "frames_computed": len(todo),
        "seconds": seconds,
        "seconds_per_frame": seconds / len(todo) if todo else None,
    }


def segment(scene: Scene, ids: list[int], stage: StageDir, segmenter: Segmenter) -> dict:
    """DeepLab labels and confidence for ``ids``."""
    stage.begin()
    todo = _missing(stage.path, ids)
    if not todo and stage.complete:
        return stage.summary

    def work(todo: list[int]) -> None:
        for batch, pred in segmenter.predict_scene(scene, todo, desc=f"{scene.name}: segment"):
            conf = pred.confidence
            for k, i in enumerate(batch):
                write_labels(stage.path, i, pred.labels[k], conf[k])

    summary = _timed(stage, todo, work)
    stage.finish(summary)
    return summary


def integrate(scene: Scene, ids: list[int], labels_dir: Path, stage: StageDir, map_cfg, device):
    """Fuse depth and DeepLab labels (with their confidence) into a semantic map; save it."""
    from mapsam.mapping import SemanticMap

    if stage.begin():
        return SemanticMap.load(stage.path / MAP_FILE, device), stage.summary
    smap = SemanticMap(map_cfg, device)
    start = time.perf_counter()
    for i in progress(ids, f"{scene.name}: integrate"):
        smap.integrate(
            scene.read_depth(i),
            scene.K_depth,
            scene.read_pose(i),
            labels=read_labels(labels_dir, i),
            confidence=read_confidence(labels_dir, i),
        )
    seconds = time.perf_counter() - start
    smap.save(stage.path / MAP_FILE)
    smap.to_mesh().write_ply(stage.path / MESH_FILE)
    summary = {
        "frames": len(ids),
        "seconds": seconds,
        "seconds_per_frame": seconds / max(len(ids), 1),
        "counters": dict(smap.counters),
        "memory": smap.memory_stats(),
    }
    stage.finish(summary)
    return smap, summary


def render(
    scene: Scene,
    ids: list[int],
    smap_loader: Callable[[], Any],
    stage: StageDir,
    render_cfg: RenderConfig,
) -> dict:
    """Ray cast the map into every frame: pseudo-labels, their confidence and depth."""
    stage.begin()
    todo = _missing(stage.path, ids)
    if not todo and stage.complete:
        return stage.summary

    def work(todo: list[int]) -> None:
        smap = smap_loader() if todo else None
        for i in progress(todo, f"{scene.name}: render"):
            result = smap.render(
                scene.K_color,
                scene.read_pose(i),
                scene.working_size,
                smoothing_sigma=render_cfg.smoothing_sigma,
            )
            write_depth(stage.path, i, result.depth)
            write_labels(stage.path, i, result.label, result.confidence)

    summary = _timed(stage, todo, work)
    stage.finish(summary)
    return summary


def refine(
    scene: Scene,
    rgb_scene: Scene,
    ids: list[int],
    pseudo_dir: Path,
    stage: StageDir,
    refine_cfg,
    segmenter,
    cache,
) -> dict:
    """SAM-refined labels of every frame's pseudo-label (``rgb_scene`` gives the SAM image)."""
    from mapsam.io import write_json
    from mapsam.refinement import refine_image

    stage.begin()
    todo = _missing(stage.path, ids, with_confidence=False)
    if not todo and stage.complete:
        return stage.summary
    totals: dict[str, float] = {}
    prompts = 0

    def work(todo: list[int]) -> None:
        nonlocal prompts
        for i in progress(todo, f"{scene.name}: refine"):
            conf = None
            if refine_cfg.confidence_threshold is not None:
                conf = read_confidence(pseudo_dir, i)
            result = refine_image(
                segmenter,
                rgb_scene.read_rgb(i),
                read_labels(pseudo_dir, i),
                refine_cfg,
                conf,
                cache,
            )
            for k, v in result.seconds.items():
                totals[k] = totals.get(k, 0.0) + v
            prompts += len(result.plans)
            write_json(stage.path / "records" / f"{i}.json", {"frame": i, **result.record()})
            write_labels(stage.path, i, result.labels)

    summary = _timed(stage, todo, work)
    n = max(len(todo), 1)
    summary["ms_per_frame"] = {k: 1000 * v / n for k, v in totals.items()}
    summary["prompts_per_frame"] = prompts / n
    stage.finish(summary)
    return summary


def evaluate(
    scene: Scene, ids: list[int], label_dirs: dict[str, Path], cfg: EvalConfig | None = None
) -> dict[str, Any]:
    """mIoU (and per-class IoU) of each label folder against GT over ``ids``.

    The scene's figure accumulates one confusion matrix over all frames (the protocol), scored
    under both ``unknown`` rules (``cfg.unknown`` gives the headline); ``per_frame`` holds each
    frame's own headline mIoU, to find the frames a strategy helps or hurts. With
    ``cfg.skip_empty_predictions`` a source's frames that it left entirely unknown are not
    counted for it (``frames`` and ``skipped_frames`` say how many were).
    """
    cfg = cfg or EvalConfig()
    cms = {name: ConfusionMatrix(unknown=cfg.unknown) for name in label_dirs}
    skipped = dict.fromkeys(label_dirs, 0)
    per_frame: dict[str, dict[str, float]] = {}
    for i in progress(ids, f"{scene.name}: evaluate"):
        gt = scene.read_gt(i)
        per_frame[str(i)] = {}
        for name, folder in label_dirs.items():
            pred = read_labels(folder, i)
            if cfg.skip_empty_predictions and not pred.any():
                skipped[name] += 1
                continue
            frame_cm = ConfusionMatrix(unknown=cfg.unknown).update(pred, gt)
            cms[name] += frame_cm
            per_frame[str(i)][name] = 100 * frame_cm.miou
    out: dict[str, Any] = {
        name: {**cm.to_dict(), "frames": len(ids) - skipped[name], "skipped_frames": skipped[name]}
        for name, cm in cms.items()
    }
    return {**out, "per_frame": per_frame}

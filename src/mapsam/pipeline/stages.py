"""The pipeline's stages on one scene, each a function over a stage folder (cached, resumable).

Every stage takes the frame ids it must produce, skips those its ``stage.json`` records as done
(files are written atomically), and records its parameters and timings there, summed over every
session that worked on it. Per-frame stages key their folder by what determines one frame's
output, not by the frame list, so a run over more frames adds only the missing ones.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from mapsam.data.label_folder import (
    confidence_path,
    depth_path,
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
RECORDS_DIR = "records"


def labelled_files(folder: Path) -> Callable[[int], list[Path]]:
    """The files of one frame of a segment stage: labels and confidence."""
    return lambda i: [label_path(folder, i), confidence_path(folder, i)]


def rendered_files(folder: Path) -> Callable[[int], list[Path]]:
    """The files of one frame of a render stage: labels, confidence and depth."""
    return lambda i: [label_path(folder, i), confidence_path(folder, i), depth_path(folder, i)]


def refined_files(folder: Path) -> Callable[[int], list[Path]]:
    """The files of one frame of a refine stage: labels and the prompt record."""
    return lambda i: [label_path(folder, i), Path(folder) / RECORDS_DIR / f"{i}.json"]


def segment(scene: Scene, ids: list[int], stage: StageDir, segmenter: Segmenter) -> dict:
    """DeepLab labels and confidence for ``ids``."""
    stage.begin()
    todo = stage.todo(ids)
    if not todo and stage.complete:
        return stage.summary
    tick = time.perf_counter()
    for batch, pred in segmenter.predict_scene(scene, todo, desc=f"{scene.name}: segment"):
        conf = pred.confidence
        for k, i in enumerate(batch):
            write_labels(stage.path, i, pred.labels[k], conf[k])
        now = time.perf_counter()
        stage.record(batch, now - tick)
        tick = now
    return stage.finish(stage.timing())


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
    return smap, stage.finish(summary)


def render(
    scene: Scene,
    ids: list[int],
    smap_loader: Callable[[], Any],
    stage: StageDir,
    render_cfg: RenderConfig,
) -> dict:
    """Ray cast the map into every frame: pseudo-labels, their confidence and depth."""
    stage.begin()
    todo = stage.todo(ids)
    if not todo and stage.complete:
        return stage.summary
    smap = smap_loader() if todo else None
    for i in progress(todo, f"{scene.name}: render"):
        start = time.perf_counter()
        result = smap.render(
            scene.K_color,
            scene.read_pose(i),
            scene.working_size,
            smoothing_sigma=render_cfg.smoothing_sigma,
        )
        write_depth(stage.path, i, result.depth)
        write_labels(stage.path, i, result.label, result.confidence)
        stage.record([i], time.perf_counter() - start)
    return stage.finish(stage.timing())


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
    """SAM-refined labels of every frame's pseudo-label (``rgb_scene`` gives the SAM image).

    The next frame is read and embedded while this one decodes (recorded seconds are wall time
    between frames; the encoder seconds overlap them)."""
    from mapsam.io import write_json
    from mapsam.refinement.overlap import FrameInputs, refine_frames

    stage.begin()
    todo = stage.todo(ids)
    if not todo and stage.complete:
        return stage.summary

    def load(i: int) -> FrameInputs:
        conf = None
        if refine_cfg.confidence_threshold is not None:
            conf = read_confidence(pseudo_dir, i)
        return FrameInputs(rgb_scene.read_rgb(i), read_labels(pseudo_dir, i), conf)

    start = time.perf_counter()
    refined = refine_frames(segmenter, todo, load, refine_cfg, cache)
    for i, result in progress(refined, f"{scene.name}: refine", total=len(todo)):
        write_json(stage.path / RECORDS_DIR / f"{i}.json", {"frame": i, **result.record()})
        write_labels(stage.path, i, result.labels)
        counts = {"prompt_count": len(result.plans), **result.seconds}
        now = time.perf_counter()
        stage.record([i], now - start, counts)
        start = now
    summary = stage.timing()
    n = max(summary["frames_computed"], 1)
    totals = stage.totals
    summary["prompts_per_frame"] = totals.pop("prompt_count", 0) / n
    summary["ms_per_frame"] = {k: 1000 * v / n for k, v in totals.items()}
    return stage.finish(summary)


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

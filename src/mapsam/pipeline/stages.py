"""The pipeline's stages on one scene: the one loop of each over a scene's frames.

Each stage takes the scene, the frame ids to produce, its output folder, its settings and its
model, writes the label-folder format (:mod:`mapsam.data.label_folder`) and returns its record.
The per-frame stages report every finished frame to a ``log``: in ``mapsam run`` the stage's
:class:`~mapsam.pipeline.stage_dir.StageDir` (so a run resumes; :func:`cached` skips what is
done), in the one-stage commands (``mapsam segment``, ``map``, ``render``, ``refine``) a
:class:`~mapsam.pipeline.stage_dir.Tally`. Either way the record covers the frames the log has
seen, and the bytes written are the same.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from mapsam.data.label_folder import (
    confidence_path,
    depth_path,
    label_path,
    read_confidence,
    read_confidence_image,
    read_labels,
    write_depth,
    write_labels,
)
from mapsam.data.scannet import Scene
from mapsam.evaluation import ConfusionMatrix, EvalConfig
from mapsam.pipeline.layout import masks_path, record_path
from mapsam.pipeline.stage_dir import FrameLog, StageDir
from mapsam.progress import progress

if TYPE_CHECKING:
    from mapsam.mapping.config import RenderConfig
    from mapsam.mapping.semantic_map import SemanticMap
    from mapsam.refinement.config import RefineConfig, StrategyOptions
    from mapsam.refinement.embedding_cache import EmbeddingCache
    from mapsam.refinement.segmenter import PromptableSegmenter
    from mapsam.segmentation.frame_labeler import FrameLabeler

MapLabels = Path | Literal["gt"] | None
"""What the map fuses: a label folder, the scene's GT, or nothing (geometry only)."""


def labelled_files(folder: Path) -> Callable[[int], list[Path]]:
    """The files of one frame of a segment stage: labels and confidence."""
    return lambda i: [label_path(folder, i), confidence_path(folder, i)]


def rendered_files(folder: Path) -> Callable[[int], list[Path]]:
    """The files of one frame of a render stage: labels, confidence and depth."""
    return lambda i: [label_path(folder, i), confidence_path(folder, i), depth_path(folder, i)]


def refined_files(folder: Path) -> Callable[[int], list[Path]]:
    """The files of one frame of a refine stage: labels and the prompt record."""
    return lambda i: [label_path(folder, i), record_path(folder, i)]


def remove_other_frames(folder: Path, kept: Iterable[int], files: Callable[[int], list[Path]]):
    """Delete the frames of an owned label folder that this command did not write (an earlier
    command's, with another model, map or frame choice), so that the folder holds one
    command's labels, never a mix. Returns the frames removed."""
    kept = set(kept)
    stale = sorted({int(p.stem) for p in Path(folder).glob("*.png") if p.stem.isdigit()} - kept)
    for i in stale:
        for f in files(i):
            f.unlink(missing_ok=True)
    return stale


def cached(stage: StageDir, ids: list[int], work: Callable[[list[int]], dict]) -> dict:
    """``work`` on the frames of ``ids`` that ``stage`` lacks, then the stage complete with the
    summary it returns; a complete stage returns its summary without calling it."""
    stage.begin()
    todo = stage.todo(ids)
    if not todo and stage.complete:
        return stage.summary
    return stage.finish(work(todo))


def segment(scene: Scene, ids: list[int], out: Path, labeler: FrameLabeler, log: FrameLog) -> dict:
    """The network's labels and confidence of ``ids`` (DeepLab or an ONNX network)."""
    tick = time.perf_counter()
    for batch, pred in labeler.predict_scene(scene, ids, desc=f"{scene.name}: segment"):
        conf = pred.confidence
        for k, i in enumerate(batch):
            write_labels(out, i, pred.labels[k], conf[k])
        now = time.perf_counter()
        log.record(batch, now - tick)
        tick = now
    return log.timing()


def integrate(scene: Scene, ids: list[int], labels: MapLabels, smap: SemanticMap) -> dict:
    """Fuse the depth of ``ids`` and their labels (a folder's with its confidence, or GT) into
    ``smap``; the caller saves it."""
    start = time.perf_counter()
    for i in progress(ids, f"{scene.name}: integrate"):
        frame_labels = confidence = None
        if labels == "gt":
            frame_labels = scene.read_gt(i)
        elif labels is not None:
            frame_labels, confidence = read_labels(labels, i), read_confidence(labels, i)
        smap.integrate(
            scene.read_depth(i),
            scene.K_depth,
            scene.read_pose(i),
            labels=frame_labels,
            confidence=confidence,
        )
    seconds = time.perf_counter() - start
    return {
        "frames": len(ids),
        "seconds": seconds,
        "seconds_per_frame": seconds / max(len(ids), 1),
        "counters": dict(smap.counters),
        "memory": smap.memory_stats(),
    }


def render(
    scene: Scene,
    ids: list[int],
    out: Path,
    cfg: RenderConfig,
    smap: SemanticMap | None,
    log: FrameLog,
    depth: bool = True,
) -> dict:
    """Ray cast the map into every frame: pseudo-labels, their confidence and (with ``depth``)
    the rendered depth. ``smap`` may be None when ``ids`` is empty."""
    for i in progress(ids, f"{scene.name}: render"):
        start = time.perf_counter()
        result = smap.render_pseudo_labels(
            scene.K_color, scene.read_pose(i), scene.working_size, cfg
        )
        if depth:
            write_depth(out, i, result.depth)
        write_labels(out, i, result.label, result.confidence)
        counts = {
            "hit": int(result.hit.sum()),
            "labelled": int((result.label > 0).sum()),
            "pixels": result.label.size,
        }
        log.record([i], time.perf_counter() - start, counts)
    summary = log.timing()
    totals = log.totals
    pixels = totals.get("pixels", 0)
    for name in ("hit", "labelled"):
        summary[f"{name}_fraction"] = totals.get(name, 0) / pixels if pixels else None
    return summary


def refine(
    rgb_scene: Scene,
    ids: list[int],
    pseudo: Path,
    out: Path,
    cfg: RefineConfig,
    options: StrategyOptions,
    sam: PromptableSegmenter,
    cache: EmbeddingCache | None,
    log: FrameLog,
    confidence: Path | None = None,
    masks: bool = False,
) -> dict:
    """SAM-refined labels of the pseudo-labels in ``pseudo`` (``rgb_scene`` gives SAM's image;
    ``options`` are ``cfg.options()``, resolved once by the caller). The next frame is read and
    embedded while this one decodes (recorded seconds are wall time between frames; the
    encoder seconds overlap them).

    With ``cfg.confidence_threshold`` each frame's confidence comes from ``pseudo``'s own
    (as ``render`` writes it), or from ``confidence``, a folder of ``<frame>.png``. ``masks``
    also writes which mask labelled each pixel (:func:`masks_path`).
    """
    from mapsam.camera import check_same_aspect
    from mapsam.io import write_image, write_json
    from mapsam.refinement.encoder_pipeline import FrameInputs, refine_frames

    def load(i: int) -> FrameInputs:
        conf = None
        if cfg.confidence_threshold is not None:
            path = label_path(confidence, i) if confidence else confidence_path(pseudo, i)
            conf = read_confidence_image(path)
        rgb, labels = rgb_scene.read_rgb(i), read_labels(pseudo, i)
        check_same_aspect(
            rgb.shape[1::-1], labels.shape[::-1], f"{label_path(pseudo, i)} vs colour"
        )
        return FrameInputs(rgb, labels, conf)

    before = cache.counts() if cache is not None else {}
    start = time.perf_counter()
    refined = refine_frames(sam, ids, load, cfg, cache, options)
    for i, result in progress(refined, f"{rgb_scene.name}: refine", total=len(ids)):
        write_json(record_path(out, i), {"frame": i, **result.record()})
        if masks:
            write_image(masks_path(out, i), (result.winner + 1).astype(np.uint16))
        write_labels(out, i, result.labels)
        counts = {"prompt_count": len(result.plans), **result.seconds}
        now = time.perf_counter()
        log.record([i], now - start, counts)
        start = now
    summary = log.timing()
    n = max(summary["frames_computed"], 1)
    totals = log.totals
    summary["prompts_per_frame"] = totals.pop("prompt_count", 0) / n
    summary["ms_per_frame"] = {k: 1000 * v / n for k, v in totals.items()}
    if cache is not None:  # the encoder passes the embedding cache saved (hits) or did not
        summary["embedding_cache"] = {k: v - before[k] for k, v in cache.counts().items()}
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

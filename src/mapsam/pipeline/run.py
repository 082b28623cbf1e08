"""``run_pipeline``: every stage on every scene, reusing what an earlier run already made."""

from __future__ import annotations

import dataclasses
import os
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from mapsam.camera import check_same_aspect, format_size
from mapsam.config import to_dict
from mapsam.data.fingerprint import HASH_CACHE, SceneFingerprint, hashed_digest, scene_id
from mapsam.data.scannet import COLOR_DIR, Scene
from mapsam.data.selection import require_frames, select_frames
from mapsam.data.voxel_choice import AUTO, VoxelChoice, resolve_voxel, scene_voxel_choice
from mapsam.device import pick_device, seed_everything
from mapsam.errors import InputError
from mapsam.evaluation import UNKNOWN_RULES
from mapsam.io import file_sha256, read_json, write_json
from mapsam.output_folder import owned_folder
from mapsam.pipeline import stages
from mapsam.pipeline.config import RunConfig
from mapsam.pipeline.executor import ExecutorConfig, execute
from mapsam.pipeline.layout import (
    CONFIG_FILE,
    MAP_FILE,
    MESH_FILE,
    METRICS_FILE,
    RUN_KIND,
    RUN_RECORD,
    SceneRun,
)
from mapsam.pipeline.reused_labels import reused_labels
from mapsam.pipeline.stage_dir import StageDir, check_stage_folder, params_key
from mapsam.refinement.config import preset_string

if TYPE_CHECKING:  # the networks load when a run starts, not when this module is imported
    from mapsam.refinement.segmenter import PromptableSegmenter
    from mapsam.segmentation.inference import Labeler


@dataclass
class Models:
    """The networks a run needs, loaded once before any work so a bad path fails at once:
    DeepLab that labels frames (None with ``--labels-from``) and SAM that refines them."""

    labeler: Labeler | None
    sam: PromptableSegmenter
    checkpoint_sha256: str | None

    @classmethod
    def load(cls, cfg: RunConfig) -> Models:
        from mapsam.refinement.backends import build_sam
        from mapsam.segmentation.inference import load_labeler

        net = cfg.network
        if net.labels_from is not None and net.checkpoint is None:
            return cls(None, build_sam(cfg.sam), None)
        labeler, ckpt = load_labeler(net)
        return cls(labeler, build_sam(cfg.sam), file_sha256(ckpt.path))


def check_scenes(scene_dirs: list[Path], cfg: RunConfig) -> list[Scene]:
    """The scenes, read before any work: missing, empty or untracked scenes and bad files
    (:meth:`~mapsam.data.scannet.Scene.check_files`) stop the run, and folder names (which name
    their outputs) must be unique."""
    names = [Path(d).name for d in scene_dirs]
    if len(set(names)) != len(names):
        raise InputError(f"scene folder names must be unique within a run, got {names}")
    scenes = [cfg.frames.open(d) for d in scene_dirs]
    for scene in scenes:
        frames = require_frames(scene, select_frames(scene, read_gt=False)).frames
        scene.check_files(frames)
        if cfg.refine.sam_size:  # SAM sees the pseudo-label's picture, at most rescaled
            check_same_aspect(tuple(cfg.refine.sam_size), scene.working_size, "--sam-size")
        if cfg.network.labels_from is not None:  # another scene's or stale labels: refused now
            ids = sorted({*frames[:: cfg.frames.every], *frames[:: cfg.frames.integrate_every]})
            reused_labels(
                cfg.network.labels_from, scene, ids, hashed_digest(scene.root / COLOR_DIR)
            )
    return scenes


def scene_voxels(scenes: list[Scene], cfg: RunConfig) -> dict[str, VoxelChoice]:
    """Each scene's voxel choice by scene name, made once before any map: printed where
    ``--voxel auto`` takes it, a warning printed where the voxel set is too coarse for the view."""
    choices = {}
    for scene in scenes:
        frames = select_frames(scene, read_gt=False).frames
        choices[scene.name] = scene_voxel_choice(scene, frames)
        resolve_voxel(scene.name, cfg.map.voxel_size, choices[scene.name])
    return choices


def scene_config(cfg: RunConfig, choice: VoxelChoice) -> RunConfig:
    """``cfg`` with ``choice``'s voxel size where it asks for 'auto' (else ``cfg`` itself)."""
    if cfg.map.voxel_size != AUTO:
        return cfg
    return dataclasses.replace(cfg, map=dataclasses.replace(cfg.map, voxel_size=choice.voxel_size))


def check_stage_folders(
    run_root: Path, scenes: list[Scene], cfg: RunConfig, voxels: dict[str, VoxelChoice]
) -> None:
    """Refuse, before the run folder is touched, a stage folder of this run that holds files
    mapsam did not write (see :func:`~mapsam.pipeline.stage_dir.check_stage_folder`)."""
    rc = cfg.refine
    for scene in scenes:
        voxel = scene_config(cfg, voxels[scene.name]).map.voxel_size
        out = SceneRun(run_root, scene.name)
        folders = [out.map(voxel), out.pseudo(voxel)]
        folders.append(out.refined(voxel, rc, rc.sam_input_size(scene.working_size), rc.options()))
        if cfg.network.labels_from is None:
            folders.append(out.deeplab)
        for folder in folders:
            check_stage_folder(folder)


def run_scene(
    scene_dir: Path,
    run_root: Path,
    cfg: RunConfig,
    models: Models,
    cache=None,
    notices: bool = True,
    voxel_choice: VoxelChoice | None = None,
    refine: bool = True,
) -> dict[str, Any]:
    """All stages on one scene; returns (and writes) its metrics and timings.

    ``cache`` (an EmbeddingCache) lets several configurations of one scene share SAM's image
    embeddings; by default each call opens the one ``cfg.sam`` names (the user's embedding
    folder unless ``--embedding-cache none``). ``notices=False`` keeps quiet what an
    earlier call on the scene said already (an experiment's later cells). ``voxel_choice``: the
    scene's choice for ``--voxel auto`` when made already (:func:`scene_voxels`).
    ``refine=False`` stops after the ray cast: a caller that wants only the pseudo-labels (an
    adaptation round on ``--labels pseudo``) does not pay for SAM, and ``models.sam`` may be None.
    """
    from mapsam.refinement.embedding_cache import open_cache

    fc = cfg.frames
    scene = fc.open(scene_dir)
    out = SceneRun(run_root, scene.name)
    sel = require_frames(scene, select_frames(scene))
    auto = cfg.map.voxel_size == AUTO
    if auto:
        voxel_choice = voxel_choice or scene_voxel_choice(scene, sel.frames)
        cfg = scene_config(cfg, voxel_choice)
    fingerprint = SceneFingerprint.of(scene, out.root / HASH_CACHE)
    write_json(out.selection, sel.to_dict())
    render_ids = sel.frames[:: fc.every]
    integrate_ids = sel.frames[:: fc.integrate_every]
    segment_ids = sorted(set(render_ids) | set(integrate_ids))
    wanted = set(sel.evaluation)
    eval_ids = [i for i in render_ids if i in wanted]
    device = pick_device(cfg.network.device)

    if cfg.network.labels_from is not None:
        seg = reused_labels(cfg.network.labels_from, scene, segment_ids, fingerprint.color)
        timings: dict[str, Any] = {"segment": {"reused": str(seg.path), "frames_computed": 0}}
    else:
        seg = StageDir(
            out.deeplab,
            {
                "color": fingerprint.color,
                "size": list(scene.working_size),
                "checkpoint": models.checkpoint_sha256,
                "fp16": cfg.network.fp16,
                "bn_domain": models.labeler.domain_for(scene),
            },
            stages.labelled_files(out.deeplab),
        )
        timings = {
            "segment": stages.cached(
                seg,
                segment_ids,
                lambda todo: stages.segment(scene, todo, seg.path, models.labeler, seg),
            )
        }
    voxel = cfg.map.voxel_size
    mapped = StageDir(
        out.map(voxel),
        {
            "labels": seg.key,
            **fingerprint.geometry,
            "map": to_dict(cfg.map),
            "frames": integrate_ids,
        },
        files=[out.map(voxel) / MAP_FILE, out.map(voxel) / MESH_FILE],
    )
    smap_cache: dict[str, Any] = {}

    def smap_loader():
        from mapsam.mapping import SemanticMap

        if "map" not in smap_cache:
            if mapped.begin():
                smap = SemanticMap.load(mapped.path / MAP_FILE, device)
                timings["integrate"] = mapped.summary
            else:
                smap = SemanticMap(cfg.map, device)
                smap.scene_id = scene_id(scene, fingerprint)
                summary = stages.integrate(scene, integrate_ids, seg.path, smap)
                smap.save(mapped.path / MAP_FILE)
                smap.to_mesh().write_ply(mapped.path / MESH_FILE)
                timings["integrate"] = mapped.finish(summary)
            smap_cache["map"] = smap
        return smap_cache["map"]

    if not mapped.complete:
        smap_loader()
    else:
        timings["integrate"] = mapped.summary
    pseudo = StageDir(
        out.pseudo(voxel),
        {"map": mapped.key, "render": to_dict(cfg.render)},
        stages.rendered_files(out.pseudo(voxel)),
    )
    timings["render"] = stages.cached(
        pseudo,
        render_ids,
        lambda todo: stages.render(
            scene, todo, pseudo.path, cfg.render, smap_loader() if todo else None, pseudo
        ),
    )

    rc = cfg.refine
    options = rc.options()  # the preset, parsed once for every frame and record
    sam_size = rc.sam_input_size(scene.working_size)  # the pseudo-labels' size
    labelled = {"deeplab": seg, "pseudo": pseudo}
    if refine:
        rgb_scene = scene if sam_size == scene.working_size else Scene(scene_dir, size=None)
        refined_dir = out.refined(voxel, rc, sam_size, options)
        refined = StageDir(
            refined_dir,
            {
                "pseudo": pseudo.key,
                "refine": to_dict(rc),
                "sam": models.sam.model_id,
                "rgb_size": list(rgb_scene.working_size),
            },
            stages.refined_files(refined_dir),
        )
        labelled["refined"] = refined
        if cache is None:
            cache = open_cache(cfg.sam.embedding_cache, cfg.sam.embedding_cache_gb)
        timings["refine"] = stages.cached(
            refined,
            render_ids,
            lambda todo: stages.refine(
                rgb_scene, todo, pseudo.path, refined.path, rc, options, models.sam, cache, refined
            ),
        )
    metrics: dict[str, Any] = {
        "scene": scene.name,
        "scene_id": scene_id(scene, fingerprint),
        "frames": {
            "total": len(scene),
            "tracked": len(sel.frames),
            "rendered": len(render_ids),
            "valid": len(sel.valid),
            "evaluated": len(eval_ids),
        },
        "voxel_size": voxel,
        "voxel_choice": voxel_choice.to_dict() if auto else None,
        "strategy": rc.strategy if refine else None,
        "options": preset_string(options) if refine else None,
        "sam_size": format_size(sam_size) if refine else None,
        "timings": timings,
        "dirs": {name: os.path.relpath(stage.path, run_root) for name, stage in labelled.items()},
        "keys": {name: stage.key for name, stage in labelled.items()},
    }
    if eval_ids:
        metrics["evaluation"] = stages.evaluate(
            scene,
            eval_ids,
            {name: stage.path for name, stage in labelled.items()},
            cfg.evaluation,
        )
    else:
        metrics["evaluation"] = None
        if notices:
            print(
                f"notice: {scene.name} has no frames with GT: evaluation skipped", file=sys.stderr
            )
    write_json(out.metrics, metrics)
    return metrics


def summarize(per_scene: list[dict[str, Any]]) -> dict[str, Any]:
    """Mean mIoU of each label source over the evaluated scenes and refined-minus-pseudo, under
    the headline rule at the top level and under every ``unknown`` rule in ``protocols``;
    mean coverage of each source."""
    evaluated = [m["evaluation"] for m in per_scene if m["evaluation"]]
    out: dict[str, Any] = {"scenes": len(per_scene), "evaluated_scenes": len(evaluated)}
    if not evaluated:
        return out
    sources = ("deeplab", "pseudo", "refined")

    def means(miou: Callable[[dict[str, Any], str], float]) -> dict[str, Any]:
        row: dict[str, Any] = {
            f"{s}_miou": statistics.fmean(miou(e, s) for e in evaluated) for s in sources
        }
        deltas = [miou(e, "refined") - miou(e, "pseudo") for e in evaluated]
        row["refined_minus_pseudo"] = {
            "mean": statistics.fmean(deltas),
            "std": statistics.stdev(deltas) if len(deltas) > 1 else 0.0,
        }
        return row

    out["unknown"] = evaluated[0]["pseudo"]["unknown"]
    out.update(means(lambda e, s: e[s]["miou"]))
    out["protocols"] = {
        rule: means(lambda e, s, rule=rule: e[s]["protocols"][rule]["miou"])
        for rule in UNKNOWN_RULES
    }
    out["coverage"] = {s: statistics.fmean(e[s]["coverage"] for e in evaluated) for s in sources}
    return out


def start_record(run_root: Path, record: dict[str, Any]) -> None:
    """Write ``RUN/config.json``; when the settings differ from the last run's, say so and drop
    its ``metrics.json`` first, so that a run stopped half-way never leaves new settings beside
    old metrics."""
    config_path = run_root / CONFIG_FILE
    previous = read_json(config_path, "run config") if config_path.is_file() else None

    def same_paths(rec: dict[str, Any]) -> dict[str, Any]:  # a scene by any path is the scene
        return {**rec, "scenes": [str(Path(p).resolve()) for p in rec.get("scenes", [])]}

    if previous is not None and same_paths(previous) != same_paths(record):
        now, before = same_paths(record), same_paths(previous)
        changed = sorted(k for k in now.keys() | before.keys() if now.get(k) != before.get(k))
        print(
            f"notice: {run_root}: settings differ from the last run here ({', '.join(changed)}); "
            "its metrics.json is replaced when this run ends",
            file=sys.stderr,
        )
        (run_root / METRICS_FILE).unlink(missing_ok=True)
    write_json(config_path, record)


@dataclass
class RunJob:
    """:func:`run_scene` on each scene of a run (see :mod:`mapsam.pipeline.executor`)."""

    run_root: Path
    cfg: RunConfig
    voxels: dict[str, VoxelChoice] = field(default_factory=dict)
    """Each scene's voxel choice by name (:func:`scene_voxels`), made before the run."""

    def models_key(self) -> str:
        net = self.cfg.network
        return params_key({"network": to_dict(net), "sam": to_dict(self.cfg.sam)})

    def load_models(self) -> Models:
        seed_everything(self.cfg.seed)
        return Models.load(self.cfg)

    def run(self, scene_dir: Path, models: Models) -> dict[str, Any]:
        scene_dir = Path(scene_dir)
        choice = self.voxels.get(scene_dir.name)
        return run_scene(scene_dir, self.run_root, self.cfg, models, voxel_choice=choice)


def load_models(job: Any, executor: ExecutorConfig) -> Any:
    """``job``'s models, loaded here once the folder is locked (so that a second command on it
    is refused at once) and before any work (so that a bad path fails first, under Ray too);
    None under Ray, whose workers load their own."""
    models = job.load_models()
    return None if executor.executor == "ray" else models


def run_pipeline(
    scene_dirs: list[Path],
    run_root: Path,
    cfg: RunConfig,
    executor: ExecutorConfig | None = None,
    adopt: bool = False,
) -> dict[str, Any]:
    """Run every scene; writes ``RUN/config.json`` first and ``RUN/metrics.json`` last.

    Every setting, scene and stage folder is checked before the run folder is touched. The run
    folder is owned and locked (:mod:`mapsam.output_folder`; ``adopt``: take over an unmarked
    one an older mapsam made) while the run writes; ``executor`` says where the scenes run
    (default: here, one after another)."""
    executor = (executor or ExecutorConfig()).validate()
    cfg.validate()
    run_root = Path(run_root)
    scenes = check_scenes([Path(d) for d in scene_dirs], cfg)
    voxels = scene_voxels(scenes, cfg)
    check_stage_folders(run_root, scenes, cfg, voxels)
    job = RunJob(run_root, cfg, voxels)
    with owned_folder(run_root, RUN_KIND, legacy_record=RUN_RECORD if adopt else None):
        models = load_models(job, executor)
        start_record(run_root, {"scenes": [str(d) for d in scene_dirs], **to_dict(cfg)})
        start = time.perf_counter()
        per_scene = execute(job, [Path(d) for d in scene_dirs], executor, models)
        result = {
            "summary": summarize(per_scene),
            "seconds": time.perf_counter() - start,
            "scenes": {m["scene"]: m for m in per_scene},
        }
        write_json(run_root / METRICS_FILE, result)
    return result

"""``run_pipeline``: every stage on every scene, reusing what an earlier run already made."""

from __future__ import annotations

import hashlib
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mapsam.camera import format_size
from mapsam.config import to_dict
from mapsam.data.scannet import Scene
from mapsam.data.selection import select_frames
from mapsam.device import pick_device, seed_everything
from mapsam.errors import InputError
from mapsam.evaluation import UNKNOWN_RULES
from mapsam.io import write_json
from mapsam.pipeline import stages
from mapsam.pipeline.config import RunConfig
from mapsam.pipeline.layout import CONFIG_FILE, METRICS_FILE, SceneRun
from mapsam.pipeline.stage_dir import StageDir
from mapsam.refinement.config import preset_string


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


@dataclass
class Models:
    """The networks a run needs, loaded once before any work so a bad path fails at once."""

    segmenter: Any
    sam: Any
    checkpoint_sha256: str

    @classmethod
    def load(cls, cfg: RunConfig) -> Models:
        from mapsam.refinement.backends import build_segmenter
        from mapsam.segmentation.inference import Segmenter

        net = cfg.network
        if net.checkpoint is None:
            raise InputError("no DeepLab checkpoint given (--checkpoint CKPT)")
        path = Path(net.checkpoint)
        segmenter = Segmenter.from_checkpoint(path, net.device, net.fp16, net.batch_size)
        return cls(segmenter, build_segmenter(cfg.sam), file_sha256(path))


def scene_names(scene_dirs: list[Path]) -> list[str]:
    names = [Path(d).name for d in scene_dirs]
    if len(set(names)) != len(names):
        raise InputError(f"scene folder names must be unique within a run, got {names}")
    return names


def run_scene(
    scene_dir: Path, run_root: Path, cfg: RunConfig, models: Models, cache=None
) -> dict[str, Any]:
    """All stages on one scene; returns (and writes) its metrics and timings.

    ``cache`` (an EmbeddingCache) lets several configurations of one scene share SAM's image
    embeddings; by default each call keeps its own.
    """
    from mapsam.refinement import EmbeddingCache

    fc = cfg.frames
    scene = Scene(scene_dir, size=fc.size, label_map=fc.label_map)
    out = SceneRun(run_root, scene.name)
    sel = select_frames(scene)
    write_json(out.selection, sel.to_dict())
    render_ids = sel.frames[:: fc.every]
    integrate_ids = sel.frames[:: fc.integrate_every]
    segment_ids = sorted(set(render_ids) | set(integrate_ids))
    wanted = set(sel.evaluation)
    eval_ids = [i for i in render_ids if i in wanted]
    device = pick_device(cfg.network.device)

    base = {"scene": str(scene.root.resolve()), "size": list(scene.working_size)}
    seg = StageDir(
        out.deeplab, {**base, "checkpoint": models.checkpoint_sha256, "fp16": cfg.network.fp16}
    )
    timings = {"segment": stages.segment(scene, segment_ids, seg, models.segmenter)}
    voxel = cfg.map.voxel_size
    mapped = StageDir(
        out.map(voxel), {"labels": seg.key, "map": to_dict(cfg.map), "frames": integrate_ids}
    )
    smap_cache: dict[str, Any] = {}

    def smap_loader():
        if "map" not in smap_cache:
            smap_cache["map"], timings["integrate"] = stages.integrate(
                scene, integrate_ids, seg.path, mapped, cfg.map, device
            )
        return smap_cache["map"]

    if not mapped.complete:
        smap_loader()
    else:
        timings["integrate"] = mapped.summary
    pseudo = StageDir(out.pseudo(voxel), {"map": mapped.key, "render": to_dict(cfg.render)})
    timings["render"] = stages.render(scene, render_ids, smap_loader, pseudo, cfg.render)

    rc = cfg.refine
    sam_size = tuple(rc.sam_size) if rc.sam_size else scene.working_size
    rgb_scene = scene if sam_size == scene.working_size else Scene(scene_dir, size=None)
    options = preset_string(rc.options())
    refined = StageDir(
        out.refined(voxel, rc, sam_size),
        {
            "pseudo": pseudo.key,
            "refine": to_dict(rc),
            "sam": models.sam.model_id,
            "rgb_size": list(rgb_scene.working_size),
        },
    )
    cache = cache if cache is not None else EmbeddingCache()
    timings["refine"] = stages.refine(
        scene, rgb_scene, render_ids, pseudo.path, refined, rc, models.sam, cache
    )
    metrics: dict[str, Any] = {
        "scene": scene.name,
        "frames": {
            "total": len(scene),
            "tracked": len(sel.frames),
            "rendered": len(render_ids),
            "valid": len(sel.valid),
            "evaluated": len(eval_ids),
        },
        "voxel_size": voxel,
        "strategy": rc.strategy,
        "options": options,
        "sam_size": format_size(sam_size),
        "timings": timings,
        "dirs": {
            name: str(stage.path.relative_to(run_root))
            for name, stage in (("deeplab", seg), ("pseudo", pseudo), ("refined", refined))
        },
    }
    if eval_ids:
        metrics["evaluation"] = stages.evaluate(
            scene,
            eval_ids,
            {"deeplab": seg.path, "pseudo": pseudo.path, "refined": refined.path},
            cfg.evaluation,
        )
    else:
        metrics["evaluation"] = None
        print(f"notice: {scene.name} has no frames with GT: evaluation skipped", file=sys.stderr)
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


def run_pipeline(scene_dirs: list[Path], run_root: Path, cfg: RunConfig) -> dict[str, Any]:
    """Run every scene; writes ``RUN/config.json`` first and ``RUN/metrics.json`` last."""
    scene_names([Path(d) for d in scene_dirs])
    for d in scene_dirs:
        Scene(d, size=cfg.frames.size)  # fail on a missing scene before any work
    seed_everything(cfg.seed)
    models = Models.load(cfg)
    run_root = Path(run_root)
    write_json(run_root / CONFIG_FILE, {"scenes": [str(d) for d in scene_dirs], **to_dict(cfg)})
    start = time.perf_counter()
    per_scene = [run_scene(Path(d), run_root, cfg, models) for d in scene_dirs]
    result = {
        "summary": summarize(per_scene),
        "seconds": time.perf_counter() - start,
        "scenes": {m["scene"]: m for m in per_scene},
    }
    write_json(run_root / METRICS_FILE, result)
    return result

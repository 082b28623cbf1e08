"""``mapsam refine SCENE --pseudo DIR --out DIR``: sharpen pseudo-labels with SAM masks.

The refine stage of ``mapsam run`` on its own. Reads the label folder ``--pseudo`` (uint8 NYU40
``<i>.png`` for every frame that has one; with ``--confidence-threshold`` also its
``confidence/<i>.png``, as ``mapsam render`` writes them, or those of ``--confidence DIR``) and
the scene's colour image at its native size. Writes ``<out>/<i>.png`` (refined labels at the
pseudo-label's size), ``<out>/records/<i>.json`` (every prompt, its mask and what became of
it), ``<out>/records/<i>_masks.png`` (uint16: 1 + index of the mask that labelled each pixel,
0 = filled, at the SAM input size) and ``<out>/refine.json`` (settings, timings). The output
folder is owned and locked like a run folder (:mod:`mapsam.output_folder`), and its
``stage.json`` keys the frames on the settings, the model and the colour, pseudo-label and
confidence files: frames already refined under the same key are skipped unless
``--overwrite`` (an interrupted run resumes), and after a change every frame is refined again.
"""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = "refine pseudo-labels with SAM (calculated or grid prompts)"


def register(sub: argparse._SubParsersAction) -> None:
    from mapsam.cli.common import add_other_scene_argument
    from mapsam.config import add_arguments
    from mapsam.refinement.config import RefineConfig, SamConfig

    p = sub.add_parser("refine", help=HELP)
    p.add_argument("scene", help="scene folder (ScanNet layout) holding the colour images")
    p.add_argument("--pseudo", required=True, help="label folder of pseudo-labels <frame>.png")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument(
        "--confidence",
        default=None,
        help="folder of map confidences <frame>.png (default: the pseudo folder's confidence/)",
    )
    p.add_argument("--overwrite", action="store_true", help="redo frames already refined")
    add_other_scene_argument(p, "--pseudo labels")
    add_arguments(p, RefineConfig)
    add_arguments(p, SamConfig)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from mapsam.camera import check_same_aspect
    from mapsam.cli.common import check_folder_scene
    from mapsam.config import from_args, to_dict
    from mapsam.data.fingerprint import HASH_CACHE, hashed_digest, stat_digest
    from mapsam.data.label_folder import CONFIDENCE_DIR, frame_ids, label_path, read_labels
    from mapsam.data.scannet import COLOR_DIR, Scene
    from mapsam.errors import InputError
    from mapsam.io import write_json
    from mapsam.output_folder import owned_folder
    from mapsam.pipeline import stages
    from mapsam.pipeline.layout import masks_path
    from mapsam.pipeline.stage_dir import StageDir
    from mapsam.refinement.backends import build_sam
    from mapsam.refinement.config import RefineConfig, SamConfig, preset_string
    from mapsam.refinement.embedding_cache import open_cache

    cfg = from_args(RefineConfig, args)
    options = cfg.options()
    sam_cfg = from_args(SamConfig, args).validate()
    scene = Scene(args.scene, size=None)
    pseudo = Path(args.pseudo)
    if not pseudo.is_dir():
        raise InputError(f"{pseudo}: folder not found")
    frames = frame_ids(pseudo)
    if not frames:
        raise InputError(f"{pseudo}: no pseudo-labels <frame>.png")
    check_folder_scene(pseudo, scene, args.other_scene, "--pseudo")
    unknown = sorted(set(frames) - set(scene.frame_ids))
    if unknown:
        raise InputError(f"{pseudo}: frames {unknown[:5]} are not in scene {scene.root}")
    for i in frames:  # every input checked before the folder is made
        labels = read_labels(pseudo, i)
        check_same_aspect(
            scene.color_size, labels.shape[::-1], f"{label_path(pseudo, i)} vs colour"
        )
    out = Path(args.out)
    confidence = Path(args.confidence) if args.confidence else None
    with owned_folder(out, "refine"):
        sam = build_sam(sam_cfg)  # once the folder is locked: a second refine stops first
        inputs = {
            "color": hashed_digest(scene.root / COLOR_DIR, out / HASH_CACHE),
            "pseudo": stat_digest(pseudo),
            "confidence": stat_digest(confidence or pseudo / CONFIDENCE_DIR),
        }
        params = {**inputs, "refine": to_dict(cfg), "sam": sam.model_id}
        files = stages.refined_files(out)
        stage = StageDir(out, params, lambda i: [*files(i), masks_path(out, i)])
        stage.begin()
        todo = list(frames) if args.overwrite else stage.todo(frames)
        cache = open_cache(sam_cfg.embedding_cache, sam_cfg.embedding_cache_gb)
        timing = stages.refine(
            scene, todo, pseudo, out, cfg, options, sam, cache, stage, confidence, masks=True
        )
        stage.finish(timing)
        summary = {
            "scene": str(scene.root),
            "pseudo": str(pseudo),
            "frames_refined": len(todo),
            "frames_skipped": len(frames) - len(todo),
            "options": preset_string(options),
            "config": to_dict(cfg),
            "segmenter": {**to_dict(sam_cfg), "model_id": sam.model_id},
            "mean_ms_per_frame": {k: round(v, 1) for k, v in timing["ms_per_frame"].items()},
            "mean_prompts_per_frame": round(timing["prompts_per_frame"], 1),
            "embedding_cache": cache.counts(),
        }
        write_json(out / "refine.json", summary)
    print(
        f"refined {len(todo)} frames into {out} ({summary['frames_skipped']} already done); "
        f"ms per frame {summary['mean_ms_per_frame']}"
    )
    return 0

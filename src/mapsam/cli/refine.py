"""``mapsam refine SCENE --pseudo DIR --out DIR``: sharpen pseudo-labels with SAM masks.

Reads ``<pseudo>/<i>.png`` (uint8 NYU40 ids) for every frame that has one, the scene's colour
image at its native size, and optionally the map's confidence ``<confidence>/<i>.npy``
(float32) or ``.png`` (uint8 / uint16, scaled to 0..1). Writes ``<out>/<i>.png`` (refined
labels at the pseudo-label's size), ``<out>/records/<i>.json`` (every prompt, its mask and what
became of it), ``<out>/records/<i>_masks.png`` (uint16: 1 + index of the mask that labelled
each pixel, 0 = filled, at the SAM input size) and ``<out>/refine.json`` (settings, timings).
Frames already refined are skipped unless ``--overwrite``, so an interrupted run resumes.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

HELP = "refine pseudo-labels with SAM (calculated or grid prompts)"


def register(sub: argparse._SubParsersAction) -> None:
    from mapsam.config import add_arguments
    from mapsam.refinement.backends import SegmenterConfig
    from mapsam.refinement.config import RefineConfig

    p = sub.add_parser("refine", help=HELP)
    p.add_argument("scene", help="scene folder (ScanNet layout) holding the colour images")
    p.add_argument("--pseudo", required=True, help="folder of pseudo-labels <frame>.png")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--confidence", default=None, help="folder of map confidences <frame>.npy/.png")
    p.add_argument(
        "--embedding-cache",
        default=None,
        help="folder keeping image embeddings between runs (keyed by image, size and model)",
    )
    p.add_argument("--overwrite", action="store_true", help="redo frames already refined")
    add_arguments(p, RefineConfig)
    add_arguments(p, SegmenterConfig)
    p.set_defaults(run=run)


def frame_files(folder: Path, suffixes: tuple[str, ...]) -> dict[int, Path]:
    from mapsam.errors import InputError

    if not folder.is_dir():
        raise InputError(f"{folder}: folder not found")
    found = {}
    for path in sorted(folder.iterdir()):
        if path.suffix in suffixes and path.stem.isdigit():
            found.setdefault(int(path.stem), path)
    return dict(sorted(found.items()))


def read_confidence(path: Path) -> np.ndarray:
    from mapsam.io import read_single_channel

    if path.suffix == ".npy":
        return np.load(path)
    image = read_single_channel(path, (np.uint8, np.uint16), "confidence image")
    return image.astype(np.float32) / np.iinfo(image.dtype).max


def run(args: argparse.Namespace) -> int:
    from mapsam import labels as nyu40
    from mapsam.config import from_args, to_dict
    from mapsam.data.scannet import Scene
    from mapsam.errors import InputError
    from mapsam.io import read_single_channel, write_image, write_json
    from mapsam.progress import progress
    from mapsam.refinement.backends import SegmenterConfig, build_segmenter
    from mapsam.refinement.config import RefineConfig, preset_string
    from mapsam.refinement.embedding_cache import EmbeddingCache
    from mapsam.refinement.refiner import check_same_aspect, refine_image

    cfg = from_args(RefineConfig, args)
    seg_cfg = from_args(SegmenterConfig, args)
    scene = Scene(args.scene, size=None)
    pseudo_files = frame_files(Path(args.pseudo), (".png",))
    if not pseudo_files:
        raise InputError(f"{args.pseudo}: no pseudo-labels <frame>.png")
    unknown = sorted(set(pseudo_files) - set(scene.frame_ids))
    if unknown:
        raise InputError(f"{args.pseudo}: frames {unknown[:5]} are not in scene {scene.root}")
    conf_files = frame_files(Path(args.confidence), (".npy", ".png")) if args.confidence else {}
    if cfg.confidence_threshold is not None and not args.confidence:
        raise InputError("--confidence-threshold needs --confidence DIR")
    out = Path(args.out)
    todo = [i for i in pseudo_files if args.overwrite or not (out / f"{i}.png").exists()]
    segmenter = build_segmenter(seg_cfg)
    cache = EmbeddingCache(directory=args.embedding_cache)
    totals = {"encoder": 0.0, "prompts": 0.0, "decoder": 0.0, "fusion": 0.0}
    prompt_count = 0
    for i in progress(todo, "refine"):
        path = pseudo_files[i]
        raw = read_single_channel(path, (np.uint8,), "pseudo-label (uint8 NYU40 ids)")
        pseudo = nyu40.check_label_image(raw, str(path))
        confidence = None
        if args.confidence:
            if i not in conf_files:
                raise InputError(f"{args.confidence}: no confidence for frame {i}")
            confidence = read_confidence(conf_files[i])
        rgb = scene.read_rgb(i)
        check_same_aspect((rgb.shape[1], rgb.shape[0]), pseudo.shape[::-1], f"{path} vs colour")
        result = refine_image(segmenter, rgb, pseudo, cfg, confidence, cache)
        for key in totals:
            totals[key] += result.seconds[key]
        prompt_count += len(result.plans)
        write_image(out / f"{i}.png", result.labels)
        write_json(out / "records" / f"{i}.json", {"frame": i, **result.record()})
        write_image(out / "records" / f"{i}_masks.png", (result.winner + 1).astype(np.uint16))
    n = max(len(todo), 1)
    summary = {
        "scene": str(scene.root),
        "pseudo": str(args.pseudo),
        "frames_refined": len(todo),
        "frames_skipped": len(pseudo_files) - len(todo),
        "options": preset_string(cfg.options()),
        "config": to_dict(cfg),
        "segmenter": {**to_dict(seg_cfg), "model_id": segmenter.model_id},
        "mean_ms_per_frame": {k: round(1000 * v / n, 1) for k, v in totals.items()},
        "mean_prompts_per_frame": round(prompt_count / n, 1),
        "embedding_cache": {"hits": cache.hits, "misses": cache.misses},
    }
    write_json(out / "refine.json", summary)
    print(
        f"refined {len(todo)} frames into {out} ({summary['frames_skipped']} already done); "
        f"ms per frame {summary['mean_ms_per_frame']}"
    )
    return 0

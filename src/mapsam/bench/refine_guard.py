"""Refinement of near-correct labels: degraded vs refined mIoU per scene, guard and colour
check off and on.

Refinement should never make good labels worse. This benchmark feeds the refiner labels that
are nearly right, made from the GT of generated frames in two ways: ``down16`` (downsampled
16x and upsampled back, nearest: blocky borders) and ``dilate10`` (every object grown by 10 px
over the background, so the background is a real class, not a hole SAM could fill for free).
The background is wall, floor and ceiling plus the scene's most frequent GT class over the
frames used (``shelves`` in a shelf bin), so that objects grow in scenes without walls too.
For each scene, a few evaluation frames spread over the scene are refined with the guard and
the colour check off, with the colour check alone, and at each ``--guard-shares`` value without
and with it, at the scene's native size unless ``--size`` says otherwise. Every figure is
given under both ``unknown`` rules, and the summary says, per setting, the mean
refined-minus-degraded and how many scenes got worse. The frames come from the evaluation split
(the first 80% of valid frames), so a scene may give fewer than ``--frames``: the record counts
those used. A degradation that changes no pixel of a scene (``dilate10`` where no object
borders the background) is warned about, since its refined-minus-degraded figure then measures
nothing the degradation did.

    mapsam generate data/near --domain target-A --scenes 2 --frames 30 --seed 7
    mapsam bench refine-guard data/near/target-A_* --frames 3 --json
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from mapsam import labels as nyu40
from mapsam.camera import format_size, parse_size
from mapsam.data.scannet import Scene
from mapsam.data.selection import select_frames, spread
from mapsam.evaluation import THESIS_RULE, ConfusionMatrix
from mapsam.refinement.config import DEFAULT_PRESET, RefineConfig
from mapsam.refinement.refiner import prepare_frame, refine
from mapsam.testing.degrade import BACKGROUND, DOWNSAMPLE, GROW_PX, blocky, dilate_objects


def scene_background(gts: list[np.ndarray]) -> tuple[int, ...]:
    """BACKGROUND and the most frequent known class of ``gts``: what objects grow over."""
    counts = sum(
        (np.bincount(gt.ravel(), minlength=nyu40.NUM_CLASSES + 1) for gt in gts),
        np.zeros(nyu40.NUM_CLASSES + 1, np.int64),
    )
    counts[nyu40.UNKNOWN] = 0
    if not counts.any():
        return BACKGROUND
    return tuple(sorted(set(BACKGROUND) | {int(np.argmax(counts))}))


DEGRADATIONS: dict[str, Callable[[np.ndarray, tuple[int, ...]], np.ndarray]] = {
    f"down{DOWNSAMPLE}": lambda gt, background: blocky(gt, DOWNSAMPLE),
    f"dilate{GROW_PX}": lambda gt, background: dilate_objects(gt, GROW_PX, background),
}
"""Each takes a GT image and the scene's background classes."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scenes", nargs="+", help="scene folders with GT (e.g. mapsam generate)")
    parser.add_argument("--frames", type=int, default=3, help="frames per scene (default: 3)")
    parser.add_argument(
        "--size",
        type=parse_size,
        default=None,
        help="working size WIDTHxHEIGHT (default: each scene's native colour size)",
    )
    parser.add_argument(
        "--guard-shares",
        type=float,
        nargs="*",
        default=[RefineConfig().guard_share],
        help="guard_share values compared with the guard off, each without and with the "
        "colour check (default: %(default)s)",
    )
    parser.add_argument("--strategy", default=RefineConfig().strategy, choices=["calc", "grid"])
    parser.add_argument(
        "--preset", default=DEFAULT_PRESET, help="calc preset (default: %(default)s)"
    )
    parser.add_argument("--threads", type=int, default=None, help="onnxruntime threads")
    parser.add_argument("--model-dir", default=None, help="model cache root (see mapsam refine)")


def _scores(cm: ConfusionMatrix) -> dict[str, float]:
    return {
        "ignore": round(cm.under("ignore").miou * 100, 2),
        "miss": round(cm.under("miss").miou * 100, 2),
        "coverage": round(cm.coverage * 100, 2),
    }


def run(args: argparse.Namespace) -> dict[str, Any]:
    from mapsam.refinement.minisam import MinisamSegmenter

    segmenter = MinisamSegmenter(args.model_dir, threads=args.threads)
    # the guard's share rule and the colour check, each alone and together
    settings: dict[str, dict[str, float | None]] = {
        "off": {"guard_share": None, "guard_colour": None},
        "colour": {"guard_share": None},
    }
    for g in args.guard_shares:
        settings[f"guard_share={g:g}"] = {"guard_share": g, "guard_colour": None}
        settings[f"guard_share={g:g}+colour"] = {"guard_share": g}
    start = time.perf_counter()
    scenes: dict[str, Any] = {}
    warnings: list[str] = []
    for folder in args.scenes:
        scene = Scene(Path(folder), size=args.size)
        ids = spread(select_frames(scene).evaluation, args.frames)
        cms = {
            d: {"degraded": ConfusionMatrix()} | {s: ConfusionMatrix() for s in settings}
            for d in DEGRADATIONS
        }
        changed = dict.fromkeys(DEGRADATIONS, 0)
        gts = {i: scene.read_gt(i) for i in ids}
        background = scene_background(list(gts.values()))
        for i, gt in gts.items():
            predictor = prepare_frame(segmenter, scene.read_rgb(i))
            for name, degrade in DEGRADATIONS.items():
                degraded = degrade(gt, background)
                changed[name] += int((degraded != gt).sum())
                cms[name]["degraded"].update(degraded, gt)
                for setting, overrides in settings.items():
                    cfg = RefineConfig(strategy=args.strategy, preset=args.preset, **overrides)
                    cms[name][setting].update(refine(predictor, degraded, cfg).labels, gt)
        for name in (d for d, n in changed.items() if ids and n == 0):
            warnings.append(
                f"{scene.name}: {name} changed no pixel of its {len(ids)} frames"
                + (
                    " (no object borders the background: "
                    + ", ".join(nyu40.NAMES[c] for c in background)
                    + ")"
                    if name.startswith("dilate")
                    else ""
                )
                + "; its refined-minus-degraded figure measures no repair"
            )
            print(f"warning: {warnings[-1]}", file=sys.stderr)
        scenes[scene.name] = {
            "frames": ids,
            "size": format_size(scene.working_size),
            "background": [nyu40.NAMES[c] for c in background],
            "changed_pixels": changed,
            **{d: {k: _scores(cm) for k, cm in per.items()} for d, per in cms.items()},
        }
    return {
        "backend": segmenter.model_id,
        "strategy": args.strategy,
        "preset": args.preset,
        "size": format_size(tuple(args.size)) if args.size else "native",
        "frames_requested": args.frames,
        "frames_per_scene": {name: len(per["frames"]) for name, per in scenes.items()},
        "scenes": scenes,
        "summary": summarize(scenes, list(settings)),
        "warnings": warnings,
        "wall_seconds": round(time.perf_counter() - start, 1),
    }


def summarize(scenes: dict[str, Any], settings: list[str]) -> dict[str, Any]:
    """Per degradation and setting, under each rule: mean refined - degraded over scenes and
    the scenes where refinement lowered the mIoU."""
    out: dict[str, Any] = {}
    for d in DEGRADATIONS:
        out[d] = {}
        for setting in settings:
            row = {}
            for rule in (THESIS_RULE, "miss"):
                deltas = {
                    name: per[d][setting][rule] - per[d]["degraded"][rule]
                    for name, per in scenes.items()
                }
                row[rule] = {
                    "mean_delta": round(statistics.fmean(deltas.values()), 2),
                    "worse_scenes": sorted(n for n, v in deltas.items() if v < 0),
                }
            out[d][setting] = row
    return out

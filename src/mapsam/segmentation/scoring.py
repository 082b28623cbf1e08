"""Scoring a network on scene sets grouped by domain: the domain-shift table (``mapsam evaluate``).

Each group (by default the domain the scene's ``mapsam.json`` names, e.g. ``source``,
``target-A``) accumulates one confusion matrix over every valid frame of its scenes. mIoU is
given twice: over each group's own GT classes, and over the classes present in every group, so
that groups holding different class sets (a style with many tiny classes) compare fairly.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mapsam import labels as nyu40
from mapsam.data.scannet import Scene
from mapsam.data.scene_config import SceneConfig
from mapsam.data.selection import select_frames
from mapsam.errors import InputError
from mapsam.evaluation import ConfusionMatrix
from mapsam.segmentation.inference import Labeler

GROUPINGS = ("domain", "scene", "all")


def scene_group(scene: Scene, group_by: str) -> str:
    """The group a scene is scored in: its domain (``mapsam.json``; else the folder name up
    to the last ``_``), its own name, or one group for all."""
    if group_by == "scene":
        return scene.name
    if group_by == "all":
        return "all"
    return str(scene.meta.get("domain") or scene.name.rsplit("_", 1)[0])


def shared_miou(cm: ConfusionMatrix, classes: np.ndarray) -> float:
    """Mean IoU (percent) over ``classes`` (NYU40 ids, each present in ``cm``'s GT)."""
    return 100 * float(np.mean(cm.iou[classes])) if len(classes) else float("nan")


def score_groups(
    labeler: Labeler,
    scenes: Sequence[str | Path],
    group_by: str = "domain",
    every: int = 1,
    scene_cfg: SceneConfig | None = None,
) -> dict[str, Any]:
    """Confusion summaries per group, the shared classes, and each group's drop from the
    ``source`` group (when one is scored); every scene read as ``scene_cfg`` says (default:
    SceneConfig's)."""
    scene_cfg = scene_cfg or SceneConfig()
    if group_by not in GROUPINGS:
        raise InputError(f"group by {group_by!r}: choose one of {', '.join(GROUPINGS)}")
    matrices: dict[str, ConfusionMatrix] = {}
    frames: dict[str, int] = {}
    members: dict[str, list[str]] = {}
    for path in scenes:
        scene = scene_cfg.open(path)
        ids = select_frames(scene, every=every).valid
        if not ids:
            raise InputError(f"{scene.root}: no frame with GT labels to score")
        group = scene_group(scene, group_by)
        cm = matrices.setdefault(group, ConfusionMatrix())
        for batch, pred in labeler.predict_scene(scene, ids, desc=f"score {scene.name}"):
            for k, i in enumerate(batch):
                cm.update(pred.labels[k], scene.read_gt(i))
        frames[group] = frames.get(group, 0) + len(ids)
        members.setdefault(group, []).append(str(scene.root))
    shared = np.flatnonzero(np.logical_and.reduce([cm.present for cm in matrices.values()]))
    groups = {
        name: {
            **cm.to_dict(),
            "scenes": members[name],
            "frames": frames[name],
            "shared_miou": shared_miou(cm, shared),
        }
        for name, cm in matrices.items()
    }
    if "source" in groups:
        for g in groups.values():
            g["drop_miou"] = groups["source"]["miou"] - g["miou"]
            g["drop_shared_miou"] = groups["source"]["shared_miou"] - g["shared_miou"]
    return {
        "group_by": group_by,
        "shared_classes": [nyu40.NAMES[c] for c in shared],
        "groups": groups,
    }


def format_table(result: dict[str, Any]) -> str:
    """The groups as a markdown table (what ``mapsam evaluate`` prints)."""
    drops = any("drop_miou" in g for g in result["groups"].values())
    head = "| group | scenes | frames | mIoU | mIoU shared classes | pixel acc |"
    rule = "| --- | --- | --- | --- | --- | --- |"
    rows = [head + (" drop (all / shared) |" if drops else ""), rule + (" --- |" if drops else "")]
    for name, g in result["groups"].items():
        row = (
            f"| {name} | {len(g['scenes'])} | {g['frames']} | {g['miou']:.1f} | "
            f"{g['shared_miou']:.1f} | {g['pixel_accuracy']:.1f} |"
        )
        if drops:
            row += f" {g['drop_miou']:.1f} / {g['drop_shared_miou']:.1f} |"
        rows.append(row)
    shared = result["shared_classes"]
    rows.append(f"\nshared classes ({len(shared)}): {', '.join(shared)}")
    return "\n".join(rows)


__all__ = ["GROUPINGS", "format_table", "scene_group", "score_groups"]

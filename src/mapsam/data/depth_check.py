"""Depth statistics of a scene, and the warning when its depth is in the wrong units.

Depth read with the wrong scale still integrates, just into a nonsense map (a handful of mesh
faces, almost no ray hits), so ``info``, ``import``, ``map`` and ``run`` look at a sample of
frames first: an indoor recording's median depth lies between 0.2 m and 8 m.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from mapsam.data.scannet import DEPTH_SHIFT, Scene

PLAUSIBLE_MEDIAN_M = (0.2, 8.0)
SAMPLE_FRAMES = 20
CANDIDATE_SCALES = (1.0, 10.0, 100.0, 1000.0, 5000.0, 10000.0)
"""Raw depth units per metre that recordings use (metres ... 0.1 mm; TUM: 5000)."""
TYPICAL_MEDIAN_M = 2.0


def depth_statistics(scene: Scene, frame_ids: list[int] | None = None) -> dict[str, Any]:
    """Valid share and median / 5th / 95th percentile (metres) of the stored depth, over up to
    ``SAMPLE_FRAMES`` frames spread evenly over ``frame_ids`` (default: all)."""
    ids = scene.frame_ids if frame_ids is None else frame_ids
    if not ids:
        return {"frames_sampled": 0, "valid_share": 0.0}
    picks = np.unique(np.linspace(0, len(ids) - 1, min(SAMPLE_FRAMES, len(ids))).round())
    values, pixels = [], 0
    for k in picks.astype(int):
        depth = scene.read_depth_native(ids[k])
        pixels += depth.size
        values.append(depth[depth > 0])
    valid = np.concatenate(values)
    stats: dict[str, Any] = {
        "frames_sampled": len(picks),
        "valid_share": valid.size / pixels,
    }
    if valid.size:
        p5, median, p95 = np.percentile(valid, [5, 50, 95])
        stats.update(median_m=float(median), p5_m=float(p5), p95_m=float(p95))
    return stats


def depth_warning(stats: dict[str, Any], scale_used: float = DEPTH_SHIFT) -> str | None:
    """A warning naming a likely ``--depth-scale`` when the median depth is implausible.

    ``scale_used`` is the raw units per metre the scene was imported with (its ``mapsam.json``
    says; 1000, millimetres, for a scene written by hand).
    """
    if stats.get("valid_share", 0) == 0 or "median_m" not in stats:
        return "no valid depth in the sampled frames (all zero)"
    median = stats["median_m"]
    low, high = PLAUSIBLE_MEDIAN_M
    if low <= median <= high:
        return None
    raw = median * scale_used
    best = min(CANDIDATE_SCALES, key=lambda s: abs(math.log(raw / s / TYPICAL_MEDIAN_M)))
    return (
        f"median depth {median:.3g} m is implausible indoors (expected {low}-{high} m): the "
        f"depth is probably not {scale_used:g} units per metre; re-import with "
        f"--depth-scale {best:g} (median would be {raw / best:.2f} m)"
    )


def scene_depth_scale(scene: Scene) -> float:
    """Raw depth units per metre the scene was imported with (1000 when it does not say)."""
    source = scene.meta.get("source")
    scale = source.get("depth_scale") if isinstance(source, dict) else None
    return float(scale) if isinstance(scale, int | float) and scale > 0 else DEPTH_SHIFT


def check_scene_depth(scene: Scene, frame_ids: list[int] | None = None) -> str | None:
    """The depth warning of a scene, or None when its depth looks like metres indoors."""
    return depth_warning(depth_statistics(scene, frame_ids), scene_depth_scale(scene))

"""Depth statistics of a scene, and the warning when its depth is in the wrong units.

Depth read with the wrong scale still integrates, just into a nonsense map (a handful of mesh
faces, almost no ray hits), so ``info``, ``import``, ``map`` and ``run`` look at a sample of
frames first: an indoor recording's median depth lies between 0.2 m and 8 m. The scale that
makes the views agree (:mod:`mapsam.data.depth_scale`) is measured where it is cheap enough
(``info``, ``import``) or needed (an implausible median), and a warning names it rather than a
guess; it also catches a wrong scale that leaves the median plausible (TUM's 5000 read as 1000).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from mapsam.data.depth_scale import (
    DepthView,
    ScaleMeasurement,
    choose_pairs,
    measure_depth_factor,
)
from mapsam.data.scannet import DEPTH_SHIFT, Scene
from mapsam.data.selection import spread

PLAUSIBLE_MEDIAN_M = (0.2, 8.0)
SAMPLE_FRAMES = 20
CANDIDATE_SCALES = (1.0, 10.0, 100.0, 1000.0, 5000.0, 10000.0)
"""Raw depth units per metre that recordings use (metres ... 0.1 mm; TUM: 5000)."""
TYPICAL_MEDIAN_M = 2.0
AGREES = 1.1
"""A measured scale within this ratio of the scene's own confirms it."""
COMMON_SNAP = 1.05
"""A measured scale this close to one of ``CANDIDATE_SCALES`` is taken to be it."""


def depth_statistics(scene: Scene, frame_ids: list[int] | None = None) -> dict[str, Any]:
    """Valid share and median / 5th / 95th percentile (metres) of the stored depth, over up to
    ``SAMPLE_FRAMES`` frames spread evenly over ``frame_ids`` (default: all)."""
    ids = scene.frame_ids if frame_ids is None else frame_ids
    if not ids:
        return {"frames_sampled": 0, "valid_share": 0.0}
    picks = spread(ids, SAMPLE_FRAMES)
    values, pixels = [], 0
    for frame_id in picks:
        depth = scene.read_depth_native(frame_id)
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


def format_scale(units_per_metre: float) -> str:
    """A measured scale to 4 significant digits, without an exponent: 10230, 998.7."""
    return f"{float(f'{units_per_metre:.4g}'):g}"


def common_scale(measured: float) -> float:
    """The nearest of ``CANDIDATE_SCALES`` when ``measured`` lies within ``COMMON_SNAP`` of
    it (recordings use round units; the measurement is good to a few per cent), else
    ``measured`` to 3 significant digits."""
    near = min(CANDIDATE_SCALES, key=lambda s: abs(math.log(measured / s)))
    if abs(math.log(measured / near)) <= math.log(COMMON_SNAP):
        return near
    return float(f"{measured:.3g}")


def depth_warning(
    stats: dict[str, Any], scale_used: float = DEPTH_SHIFT, measured: dict[str, Any] | None = None
) -> str | None:
    """A warning naming the ``--depth-scale`` to re-import with, or None when the depth looks
    right: the scale the views agree at (``measured``, from :func:`measure_scene_depth_scale`)
    when it differs from ``scale_used``, else, for an implausible median, a likely one.

    ``scale_used`` is the raw units per metre the scene was imported with (its ``mapsam.json``
    says; 1000, millimetres, for a scene written by hand).
    """
    if stats.get("valid_share", 0) == 0 or "median_m" not in stats:
        return "no valid depth in the sampled frames (all zero)"
    median = stats["median_m"]
    low, high = PLAUSIBLE_MEDIAN_M
    implausible = not low <= median <= high
    found = measured.get("units_per_metre") if measured else None
    head = (
        f"median depth {median:.3g} m is implausible indoors (expected {low}-{high} m): "
        if implausible
        else ""
    )
    if found:
        if abs(math.log(found / scale_used)) <= math.log(AGREES):
            return None
        best = common_scale(found)
        return (
            f"{head}the views agree at a depth scale of {format_scale(found)} units per metre "
            f"(measured from the poses, if they are in metres), not the {scale_used:g} the depth "
            f"was read with; re-import with --depth-scale {best:g} (median would be "
            f"{median * scale_used / best:.2f} m)"
        )
    if not implausible:
        return None
    raw = median * scale_used
    best = min(CANDIDATE_SCALES, key=lambda s: abs(math.log(raw / s / TYPICAL_MEDIAN_M)))
    why = f": {measured['reason']}" if measured and measured.get("reason") else ""
    return (
        f"{head}the depth is probably not {scale_used:g} units per metre; re-import with "
        f"--depth-scale {best:g} (median would be {raw / best:.2f} m); a guess, as the views "
        f"did not measure the scale{why}"
    )


def scene_depth_scale(scene: Scene) -> float:
    """Raw depth units per metre the scene was imported with (1000 when it does not say)."""
    source = scene.meta.get("source")
    scale = source.get("depth_scale") if isinstance(source, dict) else None
    return float(scale) if isinstance(scale, int | float) and scale > 0 else DEPTH_SHIFT


def measurement_record(found: ScaleMeasurement, scale_used: float) -> dict[str, Any]:
    """A measurement as ``info --json`` and ``mapsam.json`` hold it, in raw units per metre."""
    spread = [scale_used / f for f in reversed(found.spread)] if found.spread else None
    return {
        "units_per_metre": scale_used / found.factor if found.factor else None,
        "reason": found.reason,
        "frame_pairs": found.pairs,
        "pixels": found.points,
        "agreeing_share": found.agreeing_share,
        "spread_units_per_metre": spread,
    }


def measure_scene_depth_scale(scene: Scene, frame_ids: list[int] | None = None) -> dict[str, Any]:
    """The raw depth units per metre at which the scene's views agree (see
    :func:`measurement_record`), over frame pairs among ``frame_ids`` (default: all)."""

    def view(i: int) -> DepthView:
        depth, K = scene.read_depth_native(i), scene.K_depth_native
        return DepthView.of_frame(depth, K, scene.read_pose(i), scene.depth_to_color)

    ids = scene.frame_ids if frame_ids is None else frame_ids
    pairs = choose_pairs(ids, scene.read_pose)
    found = measure_depth_factor([(view(a), view(b)) for a, b in pairs])
    return measurement_record(found, scene_depth_scale(scene))


def check_scene_depth(
    scene: Scene,
    frame_ids: list[int] | None = None,
    measure: bool = False,
    stats: dict[str, Any] | None = None,
) -> str | None:
    """The depth warning of a scene, or None when its depth looks right. The views' scale is
    measured for an implausible median, and always with ``measure`` (a second or so).
    ``stats``: :func:`depth_statistics` of ``frame_ids`` when the caller read them already."""
    stats = depth_statistics(scene, frame_ids) if stats is None else stats
    scale = scene_depth_scale(scene)
    low, high = PLAUSIBLE_MEDIAN_M
    if measure or not low <= stats.get("median_m", low) <= high:
        return depth_warning(stats, scale, measure_scene_depth_scale(scene, frame_ids))
    return depth_warning(stats, scale)

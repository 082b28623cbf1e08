"""The voxel size a scene's view asks for (``--voxel auto``), and the warning when it is coarser.

A voxel holds one label, so the map keeps nothing thinner than a voxel spans in the image: its
footprint, ``voxel_size x fx / depth`` pixels at the working size. The same 5 cm span about
4.4 px at the 3.3 m median depth of a generated room but 30 px at the 0.51 m of a real shelf
bin, where the pseudo-labels fall below the network's own (docs/mapping.md). The choice is
the coarsest of a few sizes whose footprint at the scene's median depth stays within
``TARGET_PX``; coarser voxels cost less memory and time, finer ones hold thinner objects.
"""

from __future__ import annotations

import sys
from dataclasses import asdict, dataclass
from typing import Any

from mapsam.data.depth_check import depth_statistics
from mapsam.data.scannet import Scene

AUTO = "auto"
"""The word ``--voxel`` takes for a size chosen per scene."""
VOXEL_SIZES = (0.01, 0.02, 0.03, 0.05)
"""The sizes ``auto`` picks from (metres): the thesis' 3 and 5 cm and finer, never coarser."""
TARGET_PX = 11.5
"""Largest footprint (pixels at the median depth) a chosen voxel may have. At 5 cm generated
rooms span 4.2-6.8 px (300-frame scans) and up to 10.7 px (20-frame snippets of bathrooms),
so they keep 5 cm; the real shelf spans 12.1 px at 2 cm and gets 1 cm (6.1 px), where its
pseudo-labels reached the network's (docs/mapping.md)."""
COARSE_RATIO = 2.0
"""A voxel in use whose footprint exceeds ``COARSE_RATIO x TARGET_PX`` is warned about."""


def footprint_px(voxel_size: float, median_depth_m: float, fx: float) -> float:
    """Pixels a voxel spans at the median depth, for a working-size focal length ``fx``."""
    return voxel_size * fx / median_depth_m


def choose_voxel_size(median_depth_m: float | None, fx: float) -> float:
    """The coarsest of ``VOXEL_SIZES`` whose footprint is at most ``TARGET_PX`` (the finest
    when none is); the coarsest without a median (no valid depth: nothing to fit)."""
    if median_depth_m is None:
        return max(VOXEL_SIZES)
    fits = [s for s in VOXEL_SIZES if footprint_px(s, median_depth_m, fx) <= TARGET_PX]
    return max(fits) if fits else min(VOXEL_SIZES)


@dataclass(frozen=True)
class VoxelChoice:
    """What ``auto`` chose for one scene and from what (recorded beside its map)."""

    voxel_size: float
    footprint_px: float | None
    median_depth_m: float | None
    fx: float
    frames_sampled: int

    def footprint_of(self, voxel_size: float) -> float | None:
        """Pixels another voxel size spans at this scene's median depth."""
        if self.median_depth_m is None:
            return None
        return footprint_px(voxel_size, self.median_depth_m, self.fx)

    def to_dict(self) -> dict[str, Any]:
        return {"rule": AUTO, "target_px": TARGET_PX, **asdict(self)}


def describe_choice(record: dict[str, Any]) -> str:
    """A choice (:meth:`VoxelChoice.to_dict`) in one line: the size, its footprint and the
    depth it was measured at."""
    if record["median_depth_m"] is None:
        return f"{record['voxel_size']:g} m (no valid depth in {record['frames_sampled']} frames)"
    return (
        f"{record['voxel_size']:g} m ({record['footprint_px']:.1f} px at the median depth "
        f"{record['median_depth_m']:.2f} m, fx {record['fx']:.0f} at the working size; at most "
        f"{record['target_px']:g} px)"
    )


def scene_voxel_choice(
    scene: Scene, frame_ids: list[int] | None = None, stats: dict[str, Any] | None = None
) -> VoxelChoice:
    """The voxel for ``scene`` from the median depth of frames spread over ``frame_ids``
    (default: all; ``stats``: :func:`~mapsam.data.depth_check.depth_statistics` already read)
    and the focal length at the working size, where the map is rendered."""
    stats = depth_statistics(scene, frame_ids) if stats is None else stats
    median = stats.get("median_m")
    fx = float(scene.K_color[0, 0])
    size = choose_voxel_size(median, fx)
    footprint = footprint_px(size, median, fx) if median is not None else None
    return VoxelChoice(size, footprint, median, fx, stats["frames_sampled"])


def coarse_voxel_warning(choice: VoxelChoice, voxel_size: float) -> str | None:
    """A warning when ``voxel_size`` spans more than ``COARSE_RATIO x TARGET_PX`` pixels at the
    scene's median depth (thin objects vanish from the map), naming the size to use; else None."""
    footprint = choice.footprint_of(voxel_size)
    if footprint is None or footprint <= COARSE_RATIO * TARGET_PX:
        return None
    return (
        f"a {voxel_size:g} m voxel spans {footprint:.0f} px at the median depth "
        f"{choice.median_depth_m:.2f} m, over {COARSE_RATIO:g}x the {TARGET_PX:g} px --voxel "
        f"auto allows: thin objects fall out of the map; use --voxel {choice.voxel_size:g} "
        f"({choice.footprint_px:.1f} px) or --voxel auto"
    )


def resolve_voxel(
    scene_name: str, voxel_size: float | str, choice: VoxelChoice
) -> tuple[float, str | None]:
    """The voxel size to map a scene with (``choice``'s for 'auto', else ``voxel_size``) and the
    warning when it is too coarse for the view; both are printed on stderr, before mapping."""
    if voxel_size == AUTO:
        line = describe_choice(choice.to_dict())
        print(f"notice: {scene_name}: --voxel auto chose {line}", file=sys.stderr)
        return choice.voxel_size, None
    warning = coarse_voxel_warning(choice, float(voxel_size))
    if warning:
        print(f"warning: {scene_name}: {warning}", file=sys.stderr)
    return float(voxel_size), warning

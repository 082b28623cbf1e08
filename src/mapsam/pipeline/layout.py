"""The run folder: where every stage's outputs live (the one owner of these names).

::

    RUN/config.json                      the resolved RunConfig
    RUN/metrics.json                     every scene's metrics and their mean
    RUN/<scene>/selection.json           frame ids by role (frames, valid, evaluation, ...)
    RUN/<scene>/deeplab/                 <i>.png labels, confidence/<i>.png
    RUN/<scene>/map_5cm/                 map.npz, mesh.ply
    RUN/<scene>/pseudo_5cm/              <i>.png labels, confidence/<i>.png, depth/<i>.png
    RUN/<scene>/refined_5cm_<strategy>_<preset>_<samsize>/   <i>.png, records/<i>.json
                                         (and records/<i>_masks.png)
    RUN/<scene>/metrics.json             mIoU of DeepLab, pseudo and refined labels

Each stage folder holds ``stage.json`` (see :mod:`mapsam.pipeline.stage_dir`); the run folder
holds the marker and lock of :mod:`mapsam.output_folder`. A label folder made outside a run
(``mapsam segment``, ``import-labels``) holds ``segment.json``.
"""

from __future__ import annotations

from pathlib import Path

from mapsam.camera import Size, format_size
from mapsam.config import to_dict
from mapsam.output_folder import LegacyRecord
from mapsam.refinement.config import RefineConfig, StrategyOptions, preset_string

RUN_KIND = "run"
"""The kind of folder ``mapsam run`` and ``mapsam experiment`` own (see mapsam.output_folder)."""
CONFIG_FILE = "config.json"
RUN_RECORD = LegacyRecord(CONFIG_FILE, ("scenes", "frames", "network", "map"))
"""What ``run --adopt`` checks: an older mapsam's run folder holds a config.json with these."""
METRICS_FILE = "metrics.json"
SELECTION_FILE = "selection.json"
MAP_FILE = "map.npz"
MESH_FILE = "mesh.ply"
RECORDS_DIR = "records"
"""Inside a refine stage: per frame, its prompts and masks."""
SEGMENT_RECORD = "segment.json"
"""Beside a label folder that ``mapsam segment`` or ``import-labels`` wrote: what made it."""


def record_path(folder: Path, frame_id: int) -> Path:
    """Every prompt of a refined frame, its mask and what became of it (JSON)."""
    return Path(folder) / RECORDS_DIR / f"{frame_id}.json"


def masks_path(folder: Path, frame_id: int) -> Path:
    """uint16 image of a refined frame: 1 + the index of the mask that labelled each pixel."""
    return Path(folder) / RECORDS_DIR / f"{frame_id}_masks.png"


def voxel_tag(voxel_size: float) -> str:
    """0.05 -> '5cm', 0.025 -> '25mm'."""
    mm = round(voxel_size * 1000, 3)
    return f"{mm / 10:g}cm" if mm % 10 == 0 else f"{mm:g}mm"


def refined_tag(
    voxel_size: float, cfg: RefineConfig, sam_size: Size, options: StrategyOptions | None = None
) -> str:
    """Names the strategy, its thesis options (``cfg.options()`` unless given), SAM's input
    size and any non-default switch."""
    default = to_dict(RefineConfig())
    named = {"strategy", "preset", "sam_size"}
    extras = [f"{k}={v}" for k, v in to_dict(cfg).items() if k not in named and v != default[k]]
    parts = [
        voxel_tag(voxel_size),
        cfg.strategy,
        preset_string(options or cfg.options()),
        format_size(sam_size),
    ]
    return "_".join(["refined", *parts, *extras])


class SceneRun:
    """Paths of one scene's outputs inside a run folder."""

    def __init__(self, run_root: str | Path, scene_name: str) -> None:
        self.root = Path(run_root) / scene_name

    @property
    def selection(self) -> Path:
        return self.root / SELECTION_FILE

    @property
    def deeplab(self) -> Path:
        return self.root / "deeplab"

    def map(self, voxel_size: float) -> Path:
        return self.root / f"map_{voxel_tag(voxel_size)}"

    def pseudo(self, voxel_size: float) -> Path:
        return self.root / f"pseudo_{voxel_tag(voxel_size)}"

    def refined(
        self,
        voxel_size: float,
        cfg: RefineConfig,
        sam_size: Size,
        options: StrategyOptions | None = None,
    ) -> Path:
        return self.root / refined_tag(voxel_size, cfg, sam_size, options)

    @property
    def metrics(self) -> Path:
        return self.root / METRICS_FILE

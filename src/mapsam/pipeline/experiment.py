"""``run_experiment``: the thesis' matrix and ablations over scenes, sharing all the work it can.

Matrix (thesis 4.5): voxel {3, 5 cm} x SAM input {working size, full colour size} x prompting
{calc, grid}, with the default preset. Ablations (thesis 4.3, Table 4.2) vary one option of
the calculated strategy at one voxel size and SAM size, plus the rejection switches that go
beyond the thesis, the guard turned off, and the thesis code's prompt geometry. Every cell is
a :func:`run_scene` call: DeepLab labels, maps and pseudo-labels are cached stage folders
shared by every cell that needs them, and one in-memory embedding cache per scene lets every
cell reuse SAM's image embeddings.
"""

from __future__ import annotations

import copy
import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mapsam.camera import Size, parse_size
from mapsam.config import option, to_dict
from mapsam.data.scannet import Scene
from mapsam.errors import InputError
from mapsam.io import write_json
from mapsam.output_folder import LegacyRecord, owned_folder
from mapsam.pipeline.config import RunConfig
from mapsam.pipeline.executor import ExecutorConfig, execute
from mapsam.pipeline.layout import RUN_KIND
from mapsam.pipeline.run import Models, RunJob, check_scenes, load_models, run_scene
from mapsam.progress import progress

EXPERIMENT_FILE = "experiment.json"
EXPERIMENT_RECORD = LegacyRecord(EXPERIMENT_FILE, ("scene_dirs", "config", "cells", "scenes"))
BASELINE = "erd+nWm+Ns"
ABLATIONS: dict[str, dict[str, Any]] = {
    "Max": {"preset": "max"},
    "Erd": {"preset": "erd"},
    "Erd nW": {"preset": "erd+nW"},
    "Erd Ib": {"preset": "erd+Ib"},
    "Erd Ns": {"preset": "erd+Ns"},
    "Erd nWm": {"preset": "erd+nWm"},
    "Erd Nm": {"preset": "erd+Nm"},
    "Erd Obb": {"preset": "erd+Obb"},
    "Erd Op": {"preset": "erd+Op"},
    "Erd nWm Ns": {"preset": BASELINE},
    "+ reject IoU < 0.8": {"preset": BASELINE, "min_predicted_iou": 0.8},
    "+ reject coverage < 0.5": {"preset": BASELINE, "min_component_coverage": 0.5},
    "+ reject share < 0.6": {"preset": BASELINE, "min_majority_share": 0.6},
    "+ map confidence < 0.9": {"preset": BASELINE, "confidence_threshold": 0.9},
    "- guard": {"preset": BASELINE, "guard_share": None},
    "+ Ns area and box of the blob": {"preset": BASELINE, "area_of": "blob", "box_of": "blob"},
}
"""Ablation name (as the thesis' tables write it) -> RefineConfig fields."""


@dataclass
class ExperimentConfig:
    voxels: list[float] = option([0.03, 0.05], "voxel sizes of the matrix (metres)")
    sam_sizes: list[str] = option(
        ["working", "full"], "SAM input sizes: 'working', 'full' (native colour) or WxH"
    )
    strategies: list[str] = option(["calc", "grid"], "prompting strategies of the matrix")
    ablations: bool = option(True, "also run the ablations of the calculated strategy")
    ablation_voxel: float = option(0.05, "voxel size of the ablations")
    ablation_sam_size: str = option("working", "SAM input size of the ablations")


@dataclass(frozen=True)
class Cell:
    name: str
    group: str  # "matrix" or "ablation"
    voxel: float
    sam_size: str
    strategy: str
    refine: tuple[tuple[str, Any], ...] = ()


def cells(exp: ExperimentConfig) -> list[Cell]:
    out = [
        Cell(f"{v * 100:g} cm {size} {strategy}", "matrix", v, size, strategy)
        for v in exp.voxels
        for size in exp.sam_sizes
        for strategy in exp.strategies
    ]
    if exp.ablations:
        out += [
            Cell(
                name,
                "ablation",
                exp.ablation_voxel,
                exp.ablation_sam_size,
                "calc",
                tuple(fields.items()),
            )
            for name, fields in ABLATIONS.items()
        ]
    return out


def resolve_size(spec: str, scene: Scene) -> Size:
    if spec == "working":
        return scene.working_size
    if spec == "full":
        return scene.color_size
    return parse_size(spec)


def cell_config(base: RunConfig, cell: Cell, scene: Scene) -> RunConfig:
    cfg = copy.deepcopy(base)
    cfg.map.voxel_size = cell.voxel
    cfg.refine.strategy = cell.strategy
    cfg.refine.preset = BASELINE
    for key, value in cell.refine:
        setattr(cfg.refine, key, value)
    size = resolve_size(cell.sam_size, scene)
    # the working size stays the default (None): the cell's stage key is a plain run's
    cfg.refine.sam_size = None if size == scene.working_size else size
    return cfg


@dataclass
class ExperimentJob(RunJob):
    """Every cell on one scene: one task, since the cells share the scene's stage folders and
    SAM's embeddings of its images."""

    plan: list[Cell] = field(default_factory=list)

    def run(self, scene_dir: Path, models: Models) -> tuple[dict[str, Any], float]:
        """The metrics of every cell by name, and the seconds they took."""
        from mapsam.refinement.embedding_cache import open_cache

        start = time.perf_counter()
        scene = self.cfg.frames.open(scene_dir)
        sam = self.cfg.sam
        cache = open_cache(sam.embedding_cache, sam.embedding_cache_gb, 2 * len(scene) + 2)
        per_cell = {}
        for k, cell in enumerate(progress(self.plan, f"{scene.name}: cells", unit="cell")):
            cfg = cell_config(self.cfg, cell, scene)
            per_cell[cell.name] = run_scene(
                scene.root, self.run_root, cfg, models, cache, notices=k == 0
            )
        return per_cell, time.perf_counter() - start


def run_experiment(
    scene_dirs: list[Path],
    run_root: Path,
    base: RunConfig,
    exp: ExperimentConfig,
    executor: ExecutorConfig | None = None,
    adopt: bool = False,
) -> dict[str, Any]:
    """Every cell on every scene; writes ``RUN/experiment.json`` (and updates it per scene).
    Settings and scenes are checked before the folder is touched; ``adopt`` as in
    :func:`~mapsam.pipeline.run.run_pipeline`."""
    executor = (executor or ExecutorConfig()).validate()
    base.validate()
    scenes = check_scenes([Path(d) for d in scene_dirs], base)
    run_root = Path(run_root)
    plan = cells(exp)
    for cell in plan:  # the voxels and strategies the cells set, before the folder is touched
        dataclasses.replace(base.map, voxel_size=cell.voxel).validate()
        if cell.strategy not in ("calc", "grid"):
            raise InputError(f"strategies: {cell.strategy!r} is not 'calc' or 'grid'")
    job = ExperimentJob(run_root, base, plan=plan)
    result: dict[str, Any] = {
        "scene_dirs": {s.name: str(s.root) for s in scenes},
        "config": to_dict(base),
        "experiment": to_dict(exp),
        "cells": [
            {
                "name": c.name,
                "group": c.group,
                "voxel": c.voxel,
                "sam_size": c.sam_size,
                "strategy": c.strategy,
                "refine": dict(c.refine),
            }
            for c in plan
        ],
        "scenes": {},
        "seconds": {},
    }
    done: dict[int, tuple[dict[str, Any], float]] = {}

    def record(i: int, scene_result: tuple[dict[str, Any], float]) -> None:
        """Write what has finished, in the order the scenes were given (whatever finished
        first), so that every executor writes the same file."""
        done[i] = scene_result
        order = sorted(done)
        result["scenes"] = {scenes[k].name: done[k][0] for k in order}
        result["seconds"] = {scenes[k].name: done[k][1] for k in order}
        write_json(run_root / EXPERIMENT_FILE, result)

    with owned_folder(run_root, RUN_KIND, legacy_record=EXPERIMENT_RECORD if adopt else None):
        models = load_models(job, executor)
        execute(job, [s.root for s in scenes], executor, models, record)
    return result

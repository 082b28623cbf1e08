"""Reading a run folder's results into one shape: cells (configurations) x scenes."""

from __future__ import annotations

import statistics
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mapsam.errors import InputError
from mapsam.evaluation import UnknownRule
from mapsam.io import read_json
from mapsam.pipeline.experiment import EXPERIMENT_FILE
from mapsam.pipeline.layout import CONFIG_FILE, METRICS_FILE


@dataclass
class CellResult:
    """One configuration's metrics on every scene (``per_scene[name]`` = run_scene's dict)."""

    name: str
    group: str
    voxel: float
    strategy: str
    per_scene: dict[str, dict[str, Any]]

    def miou(self, scene: str, source: str, unknown: UnknownRule | None = None) -> float | None:
        """mIoU of a label source on a scene under an ``unknown`` rule (None: the headline).

        Records written before both rules were kept hold only the ``miss`` rule's figure.
        """
        ev = self.per_scene.get(scene, {}).get("evaluation")
        if not ev:
            return None
        entry = ev[source]
        if unknown is None:
            return entry["miou"]
        if "protocols" in entry:
            return entry["protocols"][unknown]["miou"]
        return entry["miou"] if unknown == "miss" else None

    def coverage(self, scene: str, source: str) -> float | None:
        """Percent of the GT-labelled pixels the source labelled (None in older records)."""
        ev = self.per_scene.get(scene, {}).get("evaluation")
        return ev[source].get("coverage") if ev else None

    def deltas(self, unknown: UnknownRule | None = None) -> list[float]:
        """refined - pseudo mIoU of every evaluated scene."""
        out = []
        for s in self.per_scene:
            r, p = self.miou(s, "refined", unknown), self.miou(s, "pseudo", unknown)
            if r is not None and p is not None:
                out.append(r - p)
        return out

    def delta_stats(self, unknown: UnknownRule | None = None) -> tuple[float, float] | None:
        d = self.deltas(unknown)
        if not d:
            return None
        return statistics.fmean(d), statistics.stdev(d) if len(d) > 1 else 0.0


@dataclass
class Results:
    root: Path
    scenes: list[str]
    scene_dirs: dict[str, str]
    cells: list[CellResult]
    config: dict[str, Any]
    experiment: dict[str, Any] | None = None
    seconds: dict[str, float] = field(default_factory=dict)

    def cell(self, name: str) -> CellResult | None:
        return next((c for c in self.cells if c.name == name), None)

    def group(self, group: str) -> list[CellResult]:
        return [c for c in self.cells if c.group == group]


def load_results(run_root: str | Path) -> Results:
    """An experiment's ``experiment.json`` if present, else a run's ``metrics.json``."""
    root = Path(run_root)
    if (root / EXPERIMENT_FILE).exists():
        exp = read_json(root / EXPERIMENT_FILE, "experiment results")
        cells = [
            CellResult(
                c["name"],
                c["group"],
                c["voxel"],
                c["strategy"],
                {
                    s: per_cell[c["name"]]
                    for s, per_cell in exp["scenes"].items()
                    if c["name"] in per_cell
                },
            )
            for c in exp["cells"]
        ]
        return Results(
            root,
            list(exp["scenes"]),
            exp["scene_dirs"],
            cells,
            exp["config"],
            exp["experiment"],
            exp.get("seconds", {}),
        )
    if not (root / METRICS_FILE).exists():
        raise InputError(f"{root}: no {EXPERIMENT_FILE} or {METRICS_FILE} (not a finished run)")
    run = read_json(root / METRICS_FILE, "run metrics")
    config = read_json(root / CONFIG_FILE, "run config")
    per_scene = run["scenes"]
    first = next(iter(per_scene.values()), {})
    name = f"{first.get('voxel_size', 0) * 100:g} cm {first.get('strategy')} {first.get('options')}"
    cell = CellResult(
        name, "matrix", first.get("voxel_size", 0), first.get("strategy", ""), per_scene
    )
    dirs = dict(zip(per_scene, config.get("scenes", []), strict=False))
    return Results(root, list(per_scene), dirs, [cell], config)

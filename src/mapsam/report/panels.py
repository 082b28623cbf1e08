"""Qualitative panels (thesis Figures 4.2-4.5): RGB | GT | pseudo | refined per configuration.

Frames are picked automatically from each frame's own mIoU: where refinement helped most and,
as failure cases, where it hurt most.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from mapsam import labels as nyu40
from mapsam.data.scannet import Scene
from mapsam.io import read_single_channel
from mapsam.report.results import CellResult, Results

PANEL_HEIGHT = 180
BOTH = {"pseudo", "refined"}


def frame_gains(cell: CellResult, scene: str) -> list[tuple[float, int]]:
    """(refined - pseudo mIoU, frame id) of each frame where both were scored, best first."""
    ev = cell.per_scene.get(scene, {}).get("evaluation") or {}
    per = ev.get("per_frame", {})
    return sorted(
        ((v["refined"] - v["pseudo"], int(i)) for i, v in per.items() if len(v.keys() & BOTH) == 2),
        reverse=True,
    )


def pick_frames(res: Results, cell: CellResult, count: int = 3) -> dict[str, list]:
    """The frames (scene, id, gain) where ``cell`` gained most and lost most."""
    every = [(g, s, i) for s in res.scenes for g, i in frame_gains(cell, s)]
    every.sort(reverse=True)
    best = [(s, i, g) for g, s, i in every[:count] if g > 0]
    worst = [(s, i, g) for g, s, i in every[::-1][:count] if g < 0]
    return {"best": best, "worst": worst}


def tile(image: np.ndarray, title: str) -> np.ndarray:
    """``image`` (RGB) scaled to the panel height, with ``title`` in its top-left corner."""
    h, w = image.shape[:2]
    out = cv2.resize(
        image, (round(w * PANEL_HEIGHT / h), PANEL_HEIGHT), interpolation=cv2.INTER_NEAREST
    )
    out = np.ascontiguousarray(out)
    cv2.rectangle(out, (0, 0), (len(title) * 7 + 6, 15), (0, 0, 0), -1)
    cv2.putText(out, title, (3, 11), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (255, 255, 255), 1)
    return out


def label_tile(labels: np.ndarray, title: str, shown: set[int]) -> np.ndarray:
    """``labels`` in the NYU40 colours as a tile; the ids it holds join ``shown`` (the legend's)."""
    shown.update(int(i) for i in np.unique(labels))
    return tile(nyu40.colorize(labels), title)


def _labels(run_root: Path, rel: str, frame_id: int) -> np.ndarray:
    path = run_root / rel / f"{frame_id}.png"
    return read_single_channel(path, (np.uint8,), "label image")


def panel(
    res: Results, scene: str, frame_id: int, cells: list[CellResult], shown: set[int]
) -> np.ndarray:
    """One row: RGB | GT | pseudo | each cell's refined labels, with per-frame mIoU; the ids
    shown join ``shown``."""
    first = cells[0].per_scene[scene]
    size = tuple(res.config["frames"]["size"])
    sc = Scene(res.scene_dirs[scene], size=size)
    gt = sc.read_gt(frame_id)
    per = first["evaluation"]["per_frame"][str(frame_id)]
    pseudo = _labels(res.root, first["dirs"]["pseudo"], frame_id)
    tiles = [
        tile(sc.read_rgb(frame_id), f"{scene} #{frame_id}"),
        label_tile(gt, "GT", shown),
        label_tile(pseudo, f"pseudo {per['pseudo']:.1f}", shown),
    ]
    for c in cells:
        m = c.per_scene[scene]
        score = m["evaluation"]["per_frame"][str(frame_id)].get("refined", float("nan"))
        refined = _labels(res.root, m["dirs"]["refined"], frame_id)
        tiles.append(label_tile(refined, f"{c.strategy} {score:.1f}", shown))
    return np.concatenate(tiles, axis=1)


def panel_png(rows: list[np.ndarray], shown: set[int]) -> bytes:
    """The rows one under the other, the legend of the ``shown`` ids below them."""
    sheet = np.concatenate(rows, 0)
    sheet = np.concatenate([sheet, nyu40.legend(shown, sheet.shape[1])], 0)
    _, buf = cv2.imencode(".png", cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
    return buf.tobytes()

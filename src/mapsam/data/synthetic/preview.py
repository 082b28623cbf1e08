"""Contact sheet of a scene: RGB | depth | GT labels for a few frames, and the class legend.

Made from the files on disk (through mapsam.data.Scene), so it shows what later stages read.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from mapsam import labels as nyu40
from mapsam.data.scannet import Scene
from mapsam.data.selection import spread
from mapsam.io import write_image

TILE_WIDTH = 240
MAX_DEPTH_SHOWN = 5.0


def _depth_image(depth: np.ndarray) -> np.ndarray:
    scaled = np.clip(depth / MAX_DEPTH_SHOWN * 255, 0, 255).astype(np.uint8)
    rgb = cv2.applyColorMap(scaled, cv2.COLORMAP_VIRIDIS)[..., ::-1].copy()
    rgb[depth <= 0] = 0  # no measurement: black
    return rgb


def _caption(img: np.ndarray, text: str, bottom: bool = False) -> None:
    at = (6, img.shape[0] - 8 if bottom else 16)
    cv2.putText(img, text, at, cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(img, text, at, cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)


def contact_sheet(scene_dir: str | Path, rows: int = 4, tile_width: int = TILE_WIDTH) -> np.ndarray:
    """An RGB image: one row per sample frame (RGB | depth | labels), legend at the bottom."""
    scene = Scene(scene_dir, size=None)
    w, h = scene.color_size
    size = (tile_width, max(1, round(tile_width * h / w)))
    picks = spread(range(len(scene)), rows)
    seen = np.zeros(nyu40.NUM_CLASSES + 1, bool)
    lines = []
    for pos in picks:
        frame = scene[int(pos)]
        gt = frame.gt if frame.gt is not None else np.zeros(frame.rgb.shape[:2], np.uint8)
        seen[np.unique(gt)] = True
        tiles = [
            cv2.resize(frame.rgb, size, interpolation=cv2.INTER_AREA),
            cv2.resize(_depth_image(frame.depth), size, interpolation=cv2.INTER_NEAREST),
            cv2.resize(nyu40.colorize(gt), size, interpolation=cv2.INTER_NEAREST),
        ]
        _caption(tiles[0], f"frame {frame.index}", bottom=True)
        if not lines:
            for tile, text in zip(tiles, ("RGB", "depth (0-5 m)", "GT (NYU40)"), strict=True):
                _caption(tile, text)
        lines.append(np.hstack(tiles))
    sheet = np.vstack(lines)
    return np.vstack([sheet, nyu40.legend(np.flatnonzero(seen[1:]) + 1, sheet.shape[1])])


def write_preview(
    scene_dir: str | Path, out_path: str | Path, rows: int = 4, tile_width: int = TILE_WIDTH
) -> Path:
    """Write the contact sheet of ``scene_dir`` as a PNG and return its path."""
    out = Path(out_path)
    write_image(out, contact_sheet(scene_dir, rows, tile_width))
    return out

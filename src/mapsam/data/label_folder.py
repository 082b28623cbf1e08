"""A folder of per-frame label images: the hand-over format between stages.

``<dir>/<frame_id>.png`` holds uint8 NYU40 ids, ``<dir>/confidence/<frame_id>.png`` each
label's confidence as uint8 (probability x 255) and, for rendered pseudo-labels,
``<dir>/depth/<frame_id>.png`` the rendered depth (uint16 mm, as the ScanNet layout).
The stages of :mod:`mapsam.pipeline.stages` write and read such folders, in ``mapsam run`` and
in the ``segment``, ``map``, ``render`` and ``refine`` commands alike.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mapsam import labels as nyu40
from mapsam.data.scannet import DEPTH_SHIFT
from mapsam.io import read_single_channel, write_image

LABEL_SUFFIX = ".png"
"""A frame's label image; the folder's other files (the stage's record) are not labels."""
CONFIDENCE_DIR = "confidence"
CONFIDENCE_SCALE = 255
DEPTH_DIR = "depth"


def label_path(folder: Path, frame_id: int) -> Path:
    return Path(folder) / f"{frame_id}{LABEL_SUFFIX}"


def confidence_path(folder: Path, frame_id: int) -> Path:
    return Path(folder) / CONFIDENCE_DIR / f"{frame_id}.png"


def depth_path(folder: Path, frame_id: int) -> Path:
    return Path(folder) / DEPTH_DIR / f"{frame_id}.png"


def write_labels(
    folder: Path, frame_id: int, labels: np.ndarray, confidence: np.ndarray | None = None
) -> None:
    """Write one frame's labels (and confidence in [0, 1]); the labels file comes last, so its
    presence means the frame is complete."""
    if confidence is not None:
        conf = np.round(np.clip(confidence, 0, 1) * CONFIDENCE_SCALE).astype(np.uint8)
        write_image(confidence_path(folder, frame_id), conf)
    write_image(label_path(folder, frame_id), nyu40.check_label_image(labels, f"frame {frame_id}"))


def write_depth(folder: Path, frame_id: int, depth: np.ndarray) -> None:
    mm = np.clip(np.round(depth * DEPTH_SHIFT), 0, 65535).astype(np.uint16)
    write_image(depth_path(folder, frame_id), mm)


def read_labels(folder: Path, frame_id: int) -> np.ndarray:
    return read_label_image(label_path(folder, frame_id))


def read_label_image(path: Path) -> np.ndarray:
    """One label image of a label folder (uint8 NYU40 ids), checked."""
    raw = read_single_channel(path, (np.uint8,), "label image (uint8 NYU40 ids)")
    return nyu40.check_label_image(raw, str(path))


def read_confidence(folder: Path, frame_id: int) -> np.ndarray | None:
    """Confidence in [0, 1] as float32, or None when the folder has none for this frame."""
    path = confidence_path(folder, frame_id)
    return read_confidence_image(path) if path.exists() else None


def read_confidence_image(path: Path) -> np.ndarray:
    """A confidence image (uint8 or uint16, full scale = 1) as float32 in [0, 1]."""
    raw = read_single_channel(path, (np.uint8, np.uint16), "confidence image")
    return raw.astype(np.float32) / np.iinfo(raw.dtype).max


def frame_ids(folder: Path) -> list[int]:
    """Frame ids that have a label image in ``folder``, sorted."""
    return sorted(int(p.stem) for p in Path(folder).glob("*.png") if p.stem.isdigit())

"""How much each pixel of a scene's training labels should teach, from what the map knows.

A label pixel the map is sure of (its voxel's posterior holds the class with probability near
1, because many views agreed) is more often right than one at a border or seen once: the
self-training methods that make networks better than their pseudo-labels (DACS, DAFormer) weigh
each pixel's loss by such a confidence. mapsam's ray cast already writes it beside the
pseudo-labels (``confidence/<i>.png``); a pixel that refinement relabelled has no map
confidence in its new class and takes a weight of its own.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mapsam import labels as nyu40
from mapsam.data.label_folder import read_confidence, read_labels
from mapsam.errors import InputError
from mapsam.io import read_json
from mapsam.pipeline.layout import METRICS_FILE
from mapsam.segmentation.dataset import LabelledFrame, Quality


def map_labels_of(label_dir: Path) -> Path:
    """The pseudo-label folder (labels and the map's confidence) of the ``mapsam run`` scene
    folder that made ``label_dir`` (its pseudo or refined labels), as its metrics name it."""
    scene_dir = Path(label_dir).parent
    metrics = scene_dir / METRICS_FILE
    if not metrics.is_file():
        raise InputError(
            f"{label_dir}: per-pixel weights need the map's confidence, and {metrics} (the "
            "pipeline run's record that names it) is missing; give --pixel-weight none"
        )
    pseudo = read_json(metrics, "pipeline metrics").get("dirs", {}).get("pseudo")
    if pseudo is None:
        raise InputError(f"{metrics}: names no pseudo-label folder")
    return scene_dir.parent / pseudo


def confidence_quality(label_dir: Path, relabelled_weight: float) -> Quality:
    """Per pixel: the map's confidence where the training label is the map's class,
    ``relabelled_weight`` where refinement gave another class, 0 where it is unknown. Frames
    whose labels come from elsewhere (GT of replayed source frames, other scenes' labels)
    weigh 1 wherever they are labelled."""
    folder = map_labels_of(label_dir)

    def quality(sample: LabelledFrame, labels: np.ndarray) -> np.ndarray:
        if sample.labels is None or Path(sample.labels).parent != Path(label_dir):
            return (labels != nyu40.UNKNOWN).astype(np.float32)
        conf = read_confidence(folder, sample.frame_id)
        if conf is None or conf.shape != labels.shape:
            raise InputError(
                f"{folder}: frame {sample.frame_id}: no map confidence of the labels' size "
                f"{labels.shape[1]}x{labels.shape[0]}"
            )
        pseudo = read_labels(folder, sample.frame_id)
        q = np.where(labels == pseudo, conf, np.float32(relabelled_weight))
        return np.where(labels == nyu40.UNKNOWN, 0, q).astype(np.float32)

    return quality

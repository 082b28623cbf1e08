"""The segmentation metric: a confusion matrix accumulated over frames, and what it yields.

Rows are GT ids, columns predicted ids, both NYU40 with 0 = unknown. GT-unknown pixels are
ignored; a prediction of 0 on a labelled pixel counts as a miss. mIoU averages the IoU of the
classes present in the GT (as the thesis' evaluation, from Liu et al., does), so classes that
never occur neither help nor hurt.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from mapsam import labels as nyu40
from mapsam.errors import InputError


class ConfusionMatrix:
    def __init__(self, matrix: np.ndarray | None = None) -> None:
        n = nyu40.NUM_CLASSES + 1
        self.matrix = np.zeros((n, n), dtype=np.int64) if matrix is None else matrix.copy()

    def update(self, pred: np.ndarray, gt: np.ndarray) -> ConfusionMatrix:
        """Add one frame (HxW NYU40 ids each)."""
        if pred.shape != gt.shape:
            raise InputError(f"prediction {pred.shape} and GT {gt.shape} differ in size")
        pred = nyu40.check_label_image(pred, "prediction")
        gt = nyu40.check_label_image(gt, "GT")
        keep = gt > 0
        n = self.matrix.shape[0]
        idx = gt[keep].astype(np.int64) * n + pred[keep]
        self.matrix += np.bincount(idx, minlength=n * n).reshape(n, n)
        return self

    def __add__(self, other: ConfusionMatrix) -> ConfusionMatrix:
        return ConfusionMatrix(self.matrix + other.matrix)

    @property
    def present(self) -> np.ndarray:
        """Boolean mask over ids 0..40 of the classes the GT contains."""
        present = self.matrix.sum(1) > 0
        present[0] = False
        return present

    @property
    def iou(self) -> np.ndarray:
        """IoU per id (length 41); NaN for classes absent from the GT (and for id 0)."""
        tp = np.diag(self.matrix).astype(np.float64)
        union = self.matrix.sum(0) + self.matrix.sum(1) - tp
        out = np.full(len(tp), np.nan)
        out[self.present] = tp[self.present] / union[self.present]
        return out

    @property
    def miou(self) -> float:
        """Mean IoU over the GT's classes; NaN when the GT labels no pixel."""
        present = self.present
        return float(np.mean(self.iou[present])) if present.any() else float("nan")

    @property
    def pixel_accuracy(self) -> float:
        total = self.matrix[1:].sum()
        return float(np.trace(self.matrix[1:, 1:]) / total) if total else float("nan")

    @property
    def class_accuracy(self) -> np.ndarray:
        """Recall per id (length 41); NaN for classes absent from the GT."""
        out = np.full(self.matrix.shape[0], np.nan)
        present = self.present
        out[present] = np.diag(self.matrix)[present] / self.matrix.sum(1)[present]
        return out

    @property
    def mean_class_accuracy(self) -> float:
        present = self.present
        return float(np.mean(self.class_accuracy[present])) if present.any() else float("nan")

    @property
    def pixels(self) -> int:
        return int(self.matrix[1:].sum())

    def to_dict(self) -> dict[str, Any]:
        """Summary in percent (as the thesis reports), per-class IoU keyed by class name."""
        iou = self.iou
        return {
            "miou": 100 * self.miou,
            "pixel_accuracy": 100 * self.pixel_accuracy,
            "mean_class_accuracy": 100 * self.mean_class_accuracy,
            "pixels": self.pixels,
            "per_class_iou": {
                nyu40.NAMES[c]: 100 * float(iou[c]) for c in np.flatnonzero(self.present)
            },
        }

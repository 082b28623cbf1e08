"""The segmentation metric: a confusion matrix accumulated over frames, and what it yields.

Rows are GT ids, columns predicted ids, both NYU40 with 0 = unknown; GT-unknown pixels are
never counted. What a prediction of 0 on a labelled pixel means is the ``unknown`` rule:

- ``miss`` (mapsam's rule): it counts against the pixel's class, so holes in the labels cost;
- ``ignore`` (the rule of the thesis' evaluation code, from Frey et al.): labels are shifted
  by -1 and the matrix is built over classes 0..39 only, so such pixels are left out, as if
  they had no GT. A class whose every GT pixel was predicted unknown then drops out too.

mIoU averages the IoU of the classes present in the counted GT, so classes that never occur
neither help nor hurt. ``coverage`` (the share of GT-labelled pixels that got a label) tells
how far the two rules can differ. :meth:`ConfusionMatrix.to_dict` reports both rules.
"""

from __future__ import annotations

from typing import Any, Literal, get_args

import numpy as np

from mapsam import labels as nyu40
from mapsam.errors import InputError

UnknownRule = Literal["miss", "ignore"]
UNKNOWN_RULES: tuple[str, ...] = get_args(UnknownRule)
THESIS_RULE: UnknownRule = "ignore"
"""The rule of the thesis' evaluation code: tables compared with the thesis use it."""


class ConfusionMatrix:
    def __init__(self, matrix: np.ndarray | None = None, unknown: UnknownRule = "miss") -> None:
        if unknown not in UNKNOWN_RULES:
            raise InputError(f"unknown rule must be one of {UNKNOWN_RULES}, got {unknown!r}")
        n = nyu40.NUM_CLASSES + 1
        self.matrix = np.zeros((n, n), dtype=np.int64) if matrix is None else matrix.copy()
        self.unknown: UnknownRule = unknown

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
        return ConfusionMatrix(self.matrix + other.matrix, self.unknown)

    def under(self, unknown: UnknownRule) -> ConfusionMatrix:
        """The same counts scored under another ``unknown`` rule."""
        return ConfusionMatrix(self.matrix, unknown)

    @property
    def counted(self) -> np.ndarray:
        """The matrix the scores use: all of it (miss), or without the unknown column (ignore)."""
        if self.unknown == "miss":
            return self.matrix
        out = self.matrix.copy()
        out[:, nyu40.UNKNOWN] = 0
        return out

    @property
    def present(self) -> np.ndarray:
        """Boolean mask over ids 0..40 of the classes the counted GT contains."""
        present = self.counted.sum(1) > 0
        present[0] = False
        return present

    @property
    def iou(self) -> np.ndarray:
        """IoU per id (length 41); NaN for classes absent from the counted GT (and for id 0)."""
        m = self.counted
        tp = np.diag(m).astype(np.float64)
        union = m.sum(0) + m.sum(1) - tp
        out = np.full(len(tp), np.nan)
        present = self.present
        out[present] = tp[present] / union[present]
        return out

    @property
    def miou(self) -> float:
        """Mean IoU over the GT's classes; NaN when no GT pixel is counted."""
        present = self.present
        return float(np.mean(self.iou[present])) if present.any() else float("nan")

    @property
    def pixel_accuracy(self) -> float:
        m = self.counted
        total = m[1:].sum()
        return float(np.trace(m[1:, 1:]) / total) if total else float("nan")

    @property
    def miou_beyond_chance(self) -> float:
        """mIoU minus the mIoU that a prediction unrelated to the GT but with the same class
        shares would get: agreement beyond what the marginals give. A prediction that spreads
        its guesses over more classes gains plain mIoU against labels that tell it nothing,
        not this; NaN when no GT pixel is counted."""
        m = self.counted.astype(np.float64)
        total = m[1:].sum()
        present = self.present
        if not total or not present.any():
            return float("nan")
        truth, predicted = m.sum(1), m[1:].sum(0)
        tp = truth * predicted / total
        chance = tp[present] / (truth + predicted - tp)[present]
        return self.miou - float(np.mean(chance))

    @property
    def class_accuracy(self) -> np.ndarray:
        """Recall per id (length 41); NaN for classes absent from the counted GT."""
        m = self.counted
        out = np.full(m.shape[0], np.nan)
        present = self.present
        out[present] = np.diag(m)[present] / m.sum(1)[present]
        return out

    @property
    def mean_class_accuracy(self) -> float:
        present = self.present
        return float(np.mean(self.class_accuracy[present])) if present.any() else float("nan")

    @property
    def pixels(self) -> int:
        """GT-labelled pixels (whatever was predicted there)."""
        return int(self.matrix[1:].sum())

    @property
    def coverage(self) -> float:
        """Share of the GT-labelled pixels that were predicted a class (not unknown)."""
        total = self.pixels
        return float(self.matrix[1:, 1:].sum() / total) if total else float("nan")

    def scores(self) -> dict[str, Any]:
        """mIoU, accuracies (percent) and per-class IoU keyed by class name, under this rule."""
        iou = self.iou
        return {
            "miou": 100 * self.miou,
            "pixel_accuracy": 100 * self.pixel_accuracy,
            "mean_class_accuracy": 100 * self.mean_class_accuracy,
            "per_class_iou": {
                nyu40.NAMES[c]: 100 * float(iou[c]) for c in np.flatnonzero(self.present)
            },
        }

    def to_dict(self) -> dict[str, Any]:
        """Summary in percent (as the thesis reports): the scores under this matrix's rule at
        the top level, under every rule in ``protocols``, and the coverage."""
        return {
            "unknown": self.unknown,
            **self.scores(),
            "pixels": self.pixels,
            "coverage": 100 * self.coverage,
            "protocols": {rule: self.under(rule).scores() for rule in UNKNOWN_RULES},
        }

import math

import numpy as np
import pytest

from mapsam.errors import InputError
from mapsam.evaluation import ConfusionMatrix

GT = np.array([[1, 1, 2], [2, 0, 3]], np.uint8)
PRED = np.array([[1, 2, 2], [2, 5, 0]], np.uint8)


def test_hand_computed_case():
    cm = ConfusionMatrix().update(PRED, GT)
    # class 1: tp 1, union 2; class 2: tp 2, union 3; class 3: tp 0 (predicted unknown)
    assert cm.iou[1] == pytest.approx(0.5) and cm.iou[2] == pytest.approx(2 / 3)
    assert cm.iou[3] == 0 and math.isnan(cm.iou[5]), "class 5 is not in GT: not averaged"
    assert cm.miou == pytest.approx((0.5 + 2 / 3 + 0) / 3)
    assert cm.pixel_accuracy == pytest.approx(3 / 5)  # the GT-unknown pixel is ignored
    assert cm.mean_class_accuracy == pytest.approx((0.5 + 1 + 0) / 3)
    d = cm.to_dict()
    assert d["miou"] == pytest.approx(100 * cm.miou) and d["pixels"] == 5
    assert set(d["per_class_iou"]) == {"wall", "floor", "cabinet"}


def test_accumulates_over_frames_not_averaging_frames():
    a = ConfusionMatrix().update(PRED, GT)
    b = ConfusionMatrix().update(np.full((2, 2), 3, np.uint8), np.full((2, 2), 3, np.uint8))
    both = ConfusionMatrix().update(PRED, GT).update(b_pred := np.full((2, 2), 3, np.uint8), b_pred)
    assert np.array_equal((a + b).matrix, both.matrix)
    # class 3: 4 of 5 GT pixels right, never predicted elsewhere -> IoU 4/5
    assert both.iou[3] == pytest.approx(4 / 5)


def test_perfect_and_empty():
    cm = ConfusionMatrix().update(GT, GT)
    assert cm.miou == 1 and cm.pixel_accuracy == 1
    empty = ConfusionMatrix().update(PRED, np.zeros_like(GT))
    assert math.isnan(empty.miou) and empty.pixels == 0


def test_bad_shapes_and_ids():
    with pytest.raises(InputError, match="differ in size"):
        ConfusionMatrix().update(PRED[:, :2], GT)
    with pytest.raises(InputError, match="prediction: label ids"):
        ConfusionMatrix().update(PRED + 40, GT)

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


# -- the two unknown rules ----------------------------------------------------------------------
def test_unknown_predictions_are_misses_or_left_out():
    gt = np.full((10, 10), 5, np.uint8)
    pred = gt.copy()
    pred[:4] = 0  # 40% of the chair predicted unknown, the rest right
    miss = ConfusionMatrix().update(pred, gt)
    ignore = ConfusionMatrix(unknown="ignore").update(pred, gt)
    assert miss.iou[5] == pytest.approx(0.6) and miss.miou == pytest.approx(0.6)
    assert ignore.iou[5] == 1 and ignore.miou == 1 and ignore.pixel_accuracy == 1
    assert miss.coverage == ignore.coverage == pytest.approx(0.6)
    assert miss.pixels == ignore.pixels == 100  # the GT-labelled pixels, under either rule
    d = miss.to_dict()
    assert d["unknown"] == "miss" and d["miou"] == pytest.approx(60)
    assert d["protocols"]["miss"]["miou"] == pytest.approx(60)
    assert d["protocols"]["ignore"]["miou"] == pytest.approx(100)
    assert d["coverage"] == pytest.approx(60)
    assert ignore.to_dict()["miou"] == pytest.approx(100)
    assert miss.under("ignore").miou == 1 and (miss + ignore).unknown == "miss"


def test_ignore_rule_matches_the_thesis_shifted_40_class_matrix():
    """Labels shifted by -1, a confusion matrix over 0..39 only, mIoU over its GT rows."""
    gt = np.array([[1, 1, 2, 2, 3, 3], [4, 4, 4, 0, 1, 2]], np.uint8)
    pred = np.array([[1, 0, 2, 1, 0, 0], [4, 0, 2, 4, 1, 2]], np.uint8)
    t, p = gt.astype(int).ravel() - 1, pred.astype(int).ravel() - 1
    keep = (t >= 0) & (p >= 0)  # what sklearn's confusion_matrix(labels=range(40)) keeps
    m = np.zeros((40, 40), int)
    np.add.at(m, (t[keep], p[keep]), 1)
    rows = m.sum(1) > 0  # class 3 (id 3) had only unknown predictions: it drops out
    tp = np.diag(m)[rows]
    expected = np.mean(tp / ((m.sum(0) + m.sum(1))[rows] - tp))
    cm = ConfusionMatrix(unknown="ignore").update(pred, gt)
    assert cm.miou == pytest.approx(expected)
    assert not cm.present[3] and ConfusionMatrix().update(pred, gt).present[3]
    assert cm.pixel_accuracy == pytest.approx(np.trace(m) / m.sum())


def test_unknown_rule_is_checked():
    with pytest.raises(InputError, match="unknown rule"):
        ConfusionMatrix(unknown="skip")


def test_frames_a_source_left_entirely_unknown_are_skipped_on_request(tiny_scene, tmp_path):
    from mapsam.data import Scene
    from mapsam.data.label_folder import write_labels
    from mapsam.evaluation import EvalConfig
    from mapsam.pipeline.stages import evaluate

    root, frames = tiny_scene
    scene = Scene(root, size=(64, 48))
    for f in frames:
        write_labels(tmp_path / "pred", f.index, f.gt if f.index != 1 else 0 * f.gt)
    ids = [f.index for f in frames]
    kept = evaluate(scene, ids, {"pred": tmp_path / "pred"})["pred"]
    assert kept["frames"] == 6 and kept["skipped_frames"] == 0
    assert kept["miou"] < 100 and kept["protocols"]["ignore"]["miou"] == pytest.approx(100)
    assert kept["coverage"] == pytest.approx(500 / 6, abs=2)
    skip = EvalConfig(skip_empty_predictions=True)
    ev = evaluate(scene, ids, {"pred": tmp_path / "pred"}, skip)
    assert ev["pred"]["frames"] == 5 and ev["pred"]["skipped_frames"] == 1
    assert ev["pred"]["miou"] == pytest.approx(100) and ev["pred"]["coverage"] == 100
    assert "pred" not in ev["per_frame"]["1"] and ev["per_frame"]["2"]["pred"] == 100

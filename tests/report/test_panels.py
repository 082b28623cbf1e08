"""Every label picture names what it shows: the legend under the panels holds a swatch of each
class the panel's label tiles show, and of no other."""

from __future__ import annotations

import cv2
import numpy as np

from mapsam import labels as nyu40
from mapsam.report import panels


def swatch_pixels(image: np.ndarray, class_id: int) -> int:
    return int((image.reshape(-1, 3) == nyu40.PALETTE[class_id]).all(1).sum())


def test_the_panel_legend_shows_exactly_the_classes_of_its_label_tiles():
    a = np.full((40, 60), nyu40.ID["wall"], np.uint8)
    a[20:] = nyu40.ID["floor"]
    b = np.full((40, 60), nyu40.ID["chair"], np.uint8)
    shown: set[int] = set()
    row = np.concatenate(
        [panels.label_tile(a, "GT", shown), panels.label_tile(b, "refined", shown)], 1
    )
    assert shown == {nyu40.ID["wall"], nyu40.ID["floor"], nyu40.ID["chair"]}
    png = cv2.imdecode(np.frombuffer(panels.panel_png([row], shown), np.uint8), cv2.IMREAD_COLOR)
    legend = cv2.cvtColor(png, cv2.COLOR_BGR2RGB)[row.shape[0] :]
    assert legend.shape[0] > 10 and legend.shape[1] == row.shape[1]
    for name in ("wall", "floor", "chair"):
        assert swatch_pixels(legend, nyu40.ID[name]) >= 150, name  # a 14 x 14 swatch
    for other in set(range(1, nyu40.NUM_CLASSES + 1)) - shown:
        assert swatch_pixels(legend, other) == 0, nyu40.NAMES[other]


def test_a_legend_with_many_classes_wraps_onto_more_rows():
    one, many = nyu40.legend([1], 600), nyu40.legend(range(1, 41), 600)
    assert many.shape[1] == one.shape[1] == 600 and many.shape[0] >= 9 * one.shape[0] // 2
    assert all(swatch_pixels(many, i) >= 150 for i in range(1, 41))

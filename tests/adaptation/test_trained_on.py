"""What a scene's adaptation checkpoint is keyed on: the content of its labels and images."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from mapsam.adaptation.sequence import trained_on
from mapsam.data.label_folder import write_labels
from mapsam.io import write_json


def test_the_key_follows_the_label_images_not_the_stage_record_beside_them(tmp_path):
    labels = tmp_path / "refined"
    for i in (0, 4):
        write_labels(labels, i, np.full((12, 16), 1 + i, np.uint8))
    write_json(labels / "stage.json", {"ms": 12.5})
    scene = SimpleNamespace(root=tmp_path / "scene")  # only its colour folder is read
    (scene.root / "color").mkdir(parents=True)
    checkpoint = tmp_path / "checkpoints" / "00_scene.pt"
    checkpoint.parent.mkdir()
    first = trained_on(scene, labels, checkpoint)["labels_content"]
    write_json(labels / "stage.json", {"ms": 14.1})  # the same labels written again
    assert trained_on(scene, labels, checkpoint)["labels_content"] == first
    write_labels(labels, 4, np.full((12, 16), 7, np.uint8))  # one label image edited
    assert trained_on(scene, labels, checkpoint)["labels_content"] != first

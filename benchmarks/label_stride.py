"""How much of each label set's quality a network of output stride 16 can learn.

DeepLabV3 predicts one logit vector per 16x16 pixels and upsamples it bilinearly, so no
network of this family draws a border finer than its stride, however sharp its training
labels. This scores each label set of a finished ``mapsam run`` against GT on the training
frames ``mapsam adapt`` uses, as written and after the best such a network could do with it
(the labels' class shares averaged over each 16x16 cell, upsampled bilinearly, argmax;
unknown pixels do not vote). The gap between refined and pseudo-labels after that projection
is the part of refinement's gain a network can take in at all.

    .venv/bin/python benchmarks/label_stride.py RUN [--stride 16]

Run it from the folder ``mapsam run`` ran in: the run records its scene paths as given.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from mapsam import labels as nyu40
from mapsam.adaptation.labelling import labels_from_run
from mapsam.adaptation.sequence import split_scene
from mapsam.data import Scene
from mapsam.data.label_folder import read_labels
from mapsam.evaluation import ConfusionMatrix
from mapsam.io import read_json
from mapsam.pipeline.layout import CONFIG_FILE
from mapsam.segmentation.feature_cache import upsample

LABEL_SETS = ("deeplab", "pseudo", "refined")


def at_stride(labels: np.ndarray, stride: int) -> np.ndarray:
    """The labels as a network of output stride ``stride`` could at best reproduce them."""
    one_hot = F.one_hot(torch.from_numpy(labels.astype(np.int64)), nyu40.NUM_CLASSES + 1)
    votes = one_hot.permute(2, 0, 1)[None].float()
    votes[:, nyu40.UNKNOWN] = 0
    h, w = labels.shape
    cells = F.adaptive_avg_pool2d(votes, (max(1, h // stride), max(1, w // stride)))
    up = upsample(cells, (h, w))[0]
    out = up.argmax(0).numpy().astype(np.uint8)
    out[up.amax(0).numpy() == 0] = nyu40.UNKNOWN
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run", type=Path, help="a finished `mapsam run` folder")
    parser.add_argument("--stride", type=int, default=16, help="the network's output stride")
    args = parser.parse_args()
    scenes = read_json(args.run / CONFIG_FILE, "run config")["scenes"]
    print(f"label mIoU on adapt's training frames, as written / at stride {args.stride}")
    for scene_dir in scenes:
        scene = Scene(Path(scene_dir))
        folders = {k: labels_from_run(args.run, scene, k) for k in LABEL_SETS}
        frames = split_scene(scene, folders["refined"]).train
        scores = {}
        for name, folder in folders.items():
            full, coarse = ConfusionMatrix(), ConfusionMatrix()
            for i in frames:
                gt, labels = scene.read_gt(i), read_labels(folder, i)
                full.update(labels, gt)
                coarse.update(at_stride(labels, args.stride), gt)
            scores[name] = (100 * full.miou, 100 * coarse.miou)
        shown = "  ".join(f"{k} {a:.1f} / {b:.1f}" for k, (a, b) in scores.items())
        lead = [scores["refined"][j] - scores["pseudo"][j] for j in (0, 1)]
        print(
            f"{scene.name} ({len(frames)} frames)  {shown}  "
            f"refined - pseudo {lead[0]:+.1f} / {lead[1]:+.1f}"
        )


if __name__ == "__main__":
    main()

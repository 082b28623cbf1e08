"""Self-training ingredients of adaptation: per-pixel label quality, ClassMix, L2-SP and the
GT-free choice of what a scene keeps (held-out labels)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from torch import nn

from conftest import write_coloured_scene
from mapsam import labels as nyu40
from mapsam.adaptation.config import AdaptConfig
from mapsam.adaptation.label_quality import confidence_quality
from mapsam.adaptation.layout import RECORD_FILE
from mapsam.adaptation.sequence import adapt_sequence, hold_out
from mapsam.data import Scene
from mapsam.data.fingerprint import scene_id
from mapsam.data.label_folder import write_labels
from mapsam.data.scene_config import SceneConfig
from mapsam.errors import InputError
from mapsam.io import write_json
from mapsam.pipeline.layout import SceneRun
from mapsam.segmentation.checkpoint import save_checkpoint
from mapsam.segmentation.config import AugmentConfig, TrainConfig
from mapsam.segmentation.dataset import (
    LabelledFrame,
    SegmentationDataset,
    augmented,
    class_mix,
    class_mixed,
    scene_frames,
)
from mapsam.segmentation.model import build_model
from mapsam.segmentation.train import fit, l2_sp, train_step

SIZE = (64, 48)


def test_a_pixel_of_zero_quality_leaves_the_gradient_unchanged():
    torch.manual_seed(0)
    net = nn.Conv2d(3, 4, 3, padding=1)
    x = torch.randn(2, 3, 8, 8)
    quality = torch.rand(2, 8, 8)
    quality[0, 3, 3] = 0

    def gradient(label_there: int) -> list[torch.Tensor]:
        targets = torch.randint(0, 4, (2, 8, 8), generator=torch.Generator().manual_seed(1))
        targets[0, 3, 3] = label_there
        opt = torch.optim.SGD(net.parameters(), lr=0.0)  # a step that moves nothing
        train_step(net, opt, x, targets, None, quality=quality)
        return [p.grad.clone() for p in net.parameters()]

    same = [torch.equal(a, b) for a, b in zip(gradient(0), gradient(2), strict=True)]
    assert all(same), "what the zero-quality pixel says does not matter"
    quality[0, 3, 3] = 1
    moved = [torch.equal(a, b) for a, b in zip(gradient(0), gradient(2), strict=True)]
    assert not all(moved), "with a weight it does"


def test_l2_sp_pulls_towards_the_reference_not_towards_zero():
    net = nn.Linear(2, 2)
    reference = {k: v.detach().clone() for k, v in net.named_parameters()}
    penalty = l2_sp(net, ["weight"], reference, 0.5)
    assert penalty().item() == 0
    with torch.no_grad():
        net.weight.add_(1.0)
        net.bias.add_(5.0)  # not named: free
    assert penalty().item() == pytest.approx(0.5 * 4)


def test_class_mix_carries_labels_and_quality_with_their_pixels():
    h, w = 12, 16
    first_labels = torch.full((h, w), nyu40.ID["wall"], dtype=torch.uint8)
    second_labels = torch.full((h, w), nyu40.ID["floor"], dtype=torch.uint8)
    second_labels[2:6, 3:9] = nyu40.ID["chair"]
    second_labels[0, 0] = nyu40.UNKNOWN
    first = (torch.zeros(3, h, w, dtype=torch.uint8), first_labels, torch.full((h, w), 0.2))
    second = (torch.full((3, h, w), 200, dtype=torch.uint8), second_labels, torch.full((h, w), 0.9))
    for seed in range(6):
        rgb, labels, quality = class_mix(first, second, np.random.default_rng(seed))
        pasted = labels != nyu40.ID["wall"]
        assert pasted.any() and not pasted.all(), "one of the two classes, never both"
        assert torch.equal(labels[pasted], second_labels[pasted])
        assert bool((rgb[:, pasted] == 200).all()) and bool((rgb[:, ~pasted] == 0).all())
        assert bool((quality[pasted] == 0.9).all()) and bool((quality[~pasted] == 0.2).all())
        assert labels[0, 0] == nyu40.ID["wall"], "unknown pixels are never pasted"


def test_class_mixed_draws_nothing_when_off_and_mixes_another_frame_when_on():
    frames = [
        (np.full((6, 8, 3), 10 * k, np.uint8), np.full((6, 8), k + 1, np.uint8)) for k in range(3)
    ]
    off = AugmentConfig(rotate_deg=0, flip=0, brightness=0, contrast=0, saturation=0, hue=0)
    item = augmented(frames[0], off, np.random.default_rng(0))
    rng = np.random.default_rng(7)
    assert class_mixed(item, 0, 3, frames.__getitem__, off, rng) is item
    assert rng.random() == np.random.default_rng(7).random(), "no draw when ClassMix is off"
    on = dataclasses.replace(off, classmix=1.0)
    for seed in range(4):
        _, labels, _ = class_mixed(item, 0, 3, frames.__getitem__, on, np.random.default_rng(seed))
        assert set(np.unique(labels.numpy())) in ({2}, {3}), "the whole other frame, never itself"


def test_a_classmix_share_outside_0_1_is_refused_before_training():
    from mapsam.adaptation.config import OnlineConfig

    with pytest.raises(InputError, match=r"--classmix 2"):
        OnlineConfig(augment=AugmentConfig(classmix=2.0)).validate()
    with pytest.raises(InputError, match=r"--classmix 1.5 \(given\)"):
        AdaptConfig(augment=AugmentConfig(crop=0.5, classmix=1.5)).validate()


def test_hold_out_takes_the_last_frames_with_a_gap():
    frames = list(range(0, 40, 2))
    train, held = hold_out(frames, 0.25, 2)
    assert held == frames[-5:] and train == frames[:13]
    assert hold_out(frames, 0.0, 2) == (frames, [])


# -- adaptation on a tiny labelled run ----------------------------------------------------------


def _labels_run(root, scene_dir, refined_labels, confidence=None):
    """A finished `mapsam run` of one scene: GT as pseudo-labels (with a confidence image)
    and ``refined_labels(frame_id, gt)`` as refined ones."""
    scene = Scene(scene_dir, size=SIZE)
    out = SceneRun(root, scene.name)
    for i in scene.frame_ids:
        gt = scene.read_gt(i)
        conf = confidence(gt) if confidence is not None else np.ones(gt.shape, np.float32)
        write_labels(out.root / "pseudo", i, gt, conf)
        write_labels(out.root / "refined", i, refined_labels(i, gt))
    dirs = {"pseudo": f"{scene.name}/pseudo", "refined": f"{scene.name}/refined"}
    write_json(out.metrics, {"scene_id": scene_id(scene), "dirs": dirs})
    return root


@pytest.fixture(scope="module")
def scene_and_model(tmp_path_factory):
    """A target scene and a source network that already knows rooms of its kind (trained on
    the GT of another scene), as a source model does."""
    root = tmp_path_factory.mktemp("self_training")
    scene = write_coloured_scene(root / "target_0", frames=24, seed=21)
    source = Scene(write_coloured_scene(root / "source", frames=16, seed=5), size=SIZE)
    torch.manual_seed(0)
    model = build_model("mobilenet_v3_large", pretrained=False)
    train = TrainConfig(epochs=8, batch_size=4, lr=3e-3, device="cpu")
    fit(model, SegmentationDataset(scene_frames(source)), train, "mobilenet_v3_large")
    ckpt = root / "source.pt"
    save_checkpoint(ckpt, model, "mobilenet_v3_large")
    return root, scene, ckpt


def _config(labels_run, **fields) -> AdaptConfig:
    return AdaptConfig(
        labels_from=labels_run,
        scene=SceneConfig(size=SIZE),
        train=TrainConfig(epochs=6, batch_size=4, device="cpu"),
        bn_lr=3e-2,
        **fields,
    )


def test_confidence_weights_pixels_by_the_map_and_relabelled_ones_by_their_own(scene_and_model):
    root, scene_dir, _ = scene_and_model

    def relabel(i, gt):
        out = gt.copy()
        out[gt == nyu40.ID["table"]] = nyu40.ID["desk"]
        return out

    run = _labels_run(root / "quality_run", scene_dir, relabel, lambda gt: np.full(gt.shape, 0.6))
    quality = confidence_quality(SceneRun(run, "target_0").root / "refined", 0.25)
    scene = Scene(scene_dir, size=SIZE)
    sample = LabelledFrame(scene, 0, SceneRun(run, "target_0").root / "refined" / "0.png")
    labels = relabel(0, scene.read_gt(0))
    q = quality(sample, labels)
    assert np.allclose(q[labels == nyu40.ID["desk"]], 0.25)
    assert np.allclose(q[labels == nyu40.ID["wall"]], 0.6, atol=1 / 255)
    assert np.all(q[labels == nyu40.UNKNOWN] == 0)
    data = SegmentationDataset([sample], AugmentConfig(flip=0, rotate_deg=0), quality=quality)
    _, target, weight = data[0]
    assert weight.shape == target.shape and torch.all(weight[target < 0] == 0)
    gt_frame = LabelledFrame(scene, 0)  # a replayed frame's GT: full weight where labelled
    assert np.array_equal(quality(gt_frame, labels), (labels > 0).astype(np.float32))
    with pytest.raises(InputError, match=r"metrics\.json"):
        confidence_quality(root / "elsewhere" / "refined", 1.0)


def test_labels_without_signal_keep_the_starting_network_and_say_so(scene_and_model, tmp_path):
    _, scene_dir, ckpt = scene_and_model
    rng = np.random.default_rng(3)
    ids = np.array([nyu40.ID[c] for c in ("wall", "floor", "table", "chair")])

    def shuffled(i, gt):  # each frame's classes given other frames' names: nothing to learn
        perm = dict(zip(ids, rng.permutation(ids), strict=True))
        return np.vectorize(lambda c: perm.get(c, c))(gt).astype(np.uint8)

    run = _labels_run(tmp_path / "labels", scene_dir, shuffled)
    cfg = _config(run, holdout=0.3, fallback=True, select_margin=1.5)
    rec = adapt_sequence([scene_dir], ckpt, tmp_path / "adapt", cfg)
    step = rec["steps"][0]
    assert step["kept"] == "start", step["rounds"][0]["held_out_agreement"]
    assert step["after"] == step["before"], "the scene runs the network it started from"
    saved = json.loads((tmp_path / "adapt" / RECORD_FILE).read_text())
    assert saved["steps"][0]["rounds"][0]["selected_epoch"] == 0
    assert saved["steps"][0]["rounds"][0]["held_out_frames"] == 6
    # Without --fallback the hold-out only picks the best epoch: training is always kept.
    rec = adapt_sequence([scene_dir], ckpt, tmp_path / "stop", _config(run, holdout=0.3))
    picked = rec["steps"][0]["rounds"][0]
    assert picked["kept"] == "adapted" and picked["selected_epoch"] >= 1
    scores = picked["held_out_agreement"]
    assert scores[picked["selected_epoch"] - 1] == max(scores)

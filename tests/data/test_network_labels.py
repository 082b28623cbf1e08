"""Another network's predictions in: `mapsam import-labels` and `mapsam segment --onnx`."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from mapsam import labels as nyu40
from mapsam.cli import main
from mapsam.data.label_folder import read_confidence, read_labels
from mapsam.data.network_labels import fuse_probabilities
from mapsam.data.scannet import Scene
from mapsam.errors import InputError
from mapsam.pipeline.reused_labels import reused_labels

SIZE = (32, 24)
"""Working size of the tests; the tiny scene's colour is 64x48, so every output is resized."""
BOOKS, BOX, SHELVES = nyu40.ID["books"], nyu40.ID["box"], nyu40.ID["shelves"]


def masks(n: int, size=(64, 48)) -> dict[str, np.ndarray]:
    """Per-object probabilities of n frames: book_a left, book_b right, box in the middle."""
    w, h = size
    out = {k: np.zeros((n, h, w), np.float32) for k in ("book_a", "book_b", "box")}
    out["book_a"][:, :, : w // 4] = 0.9
    out["book_b"][:, :, -w // 4 :] = 0.8
    out["box"][:, h // 4 : h // 2, w // 4 : w // 2] = 0.6
    out["box"][:, h // 2 :, w // 4 : w // 2] = 0.3  # below 1 - 0.3: background wins
    return out


def write_masks(root, probs, skip=()) -> None:
    root.mkdir(parents=True, exist_ok=True)
    for name, planes in probs.items():
        for i, p in enumerate(planes):
            if (i, name) not in skip:
                cv2.imwrite(
                    str(root / f"frame-{i:06d}.{name}.png"), np.round(p * 65535).astype(np.uint16)
                )


def write_class_map(path, text="book_a books\nbook_b 23  # the second book\nbox box\n"):
    path.write_text(text)
    return path


def import_labels(tmp_path, *extra, src="masks", out="labels") -> int:
    argv = ["import-labels", str(tmp_path / "scene"), str(tmp_path / src), "--out",
            str(tmp_path / out), "--size", "32x24", *map(str, extra)]  # fmt: skip
    return main(argv)


@pytest.fixture
def scene(tmp_path):
    from conftest import write_tiny_scene

    write_tiny_scene(tmp_path / "scene", n=3)
    return Scene(tmp_path / "scene", size=SIZE)


def test_per_class_probabilities_become_a_label_folder_the_run_takes(scene, tmp_path):
    write_masks(tmp_path / "masks", masks(3))
    classes = write_class_map(tmp_path / "classes.txt")
    assert import_labels(tmp_path, "--probabilities", "frame-{id}.{class}.png",
                         "--classes", classes, "--background", "shelves") == 0  # fmt: skip
    labels, conf = read_labels(tmp_path / "labels", 2), read_confidence(tmp_path / "labels", 2)
    assert labels.shape == (24, 32)
    assert (labels[:, :8] == BOOKS).all() and (labels[:, -8:] == BOOKS).all()
    assert (labels[6:12, 8:16] == BOX).all() and (labels[12:, 8:16] == SHELVES).all()
    assert conf[0, 0] == pytest.approx(0.9, abs=0.01)
    assert conf[20, 10] == pytest.approx(0.7, abs=0.01)  # background: 1 - 0.3
    record = json.loads((tmp_path / "labels" / "segment.json").read_text())
    assert record["working_size"] == "32x24" and record["frames"] == 3
    assert reused_labels(tmp_path / "labels", scene, [0, 1, 2]).params["files"]


def test_merged_classes_add_and_background_takes_the_rest():
    probs = np.array([[[0.3]], [[0.3]], [[0.5]]], np.float32)
    labels, conf = fuse_probabilities(probs, [BOOKS, BOOKS, BOX], background=SHELVES)
    assert labels[0, 0] == BOOKS and conf[0, 0] == pytest.approx(0.6)
    labels, conf = fuse_probabilities(probs * 0.5, [BOOKS, BOOKS, BOX], background=SHELVES)
    assert labels[0, 0] == SHELVES and conf[0, 0] == pytest.approx(0.7)  # 1 - (0.15 + 0.15)
    labels, conf = fuse_probabilities(probs * 0.5, [BOOKS, BOOKS, BOX], SHELVES, threshold=0.3)
    assert labels[0, 0] == BOOKS and conf[0, 0] == pytest.approx(0.3)  # a detection threshold
    labels, conf = fuse_probabilities(probs, [BOOKS, BOOKS, SHELVES], background=SHELVES)
    assert labels[0, 0] == BOOKS  # 0.6 over the background channel's own 0.5
    labels, conf = fuse_probabilities(probs[::-1], [BOOKS, SHELVES, SHELVES], SHELVES)
    assert labels[0, 0] == SHELVES and conf[0, 0] == pytest.approx(0.6)


def test_arrays_of_logits_and_label_images(scene, tmp_path):
    (tmp_path / "npy").mkdir()
    logits = np.zeros((3, 48, 64, 3), np.float32)  # HxWxC, channel 1 wins on the left half
    logits[:, :, :32, 1] = 5
    logits[:, :, 32:, 2] = 5
    for i in range(3):
        np.save(tmp_path / "npy" / f"{i}.npy", logits[i])
    classes = write_class_map(tmp_path / "c.json", json.dumps({"0": 0, "1": "books", "2": 29}))
    assert import_labels(tmp_path, "--probabilities", "{id}.npy", "--channels-last",
                         "--scores", "logits", "--classes", classes, src="npy") == 0  # fmt: skip
    labels = read_labels(tmp_path / "labels", 1)
    assert (labels[:, :16] == BOOKS).all() and (labels[:, 16:] == BOX).all()
    assert read_confidence(tmp_path / "labels", 1).min() > 0.98
    (tmp_path / "pred").mkdir()
    for i in range(3):
        cv2.imwrite(
            str(tmp_path / "pred" / f"{i:03d}.png"), np.full((48, 64), 7 if i else 3, np.uint8)
        )
    write_class_map(tmp_path / "ids.txt", "3 books\n7 box\n")
    assert import_labels(tmp_path, "--labels", "{id}.png", "--classes", tmp_path / "ids.txt",
                         src="pred") == 0  # fmt: skip
    assert (read_labels(tmp_path / "labels", 0) == BOOKS).all()
    assert (read_labels(tmp_path / "labels", 2) == BOX).all()
    assert read_confidence(tmp_path / "labels", 1) is None  # the old confidence is gone


@pytest.mark.parametrize(
    "case, message",
    [
        ("missing", "frame-000001.box.png: not found: no network output for frame 1"),
        ("size", "frame-000002.book_b.png vs the colour images: sizes 64x64 and 64x48 differ"),
        ("class", "frame-000000.lamp.png: class 'lamp' is not in the class map"),
        ("id", "000001.png: label id 9 is not in the class map"),
        ("channels", "0.npy: 3 channels, but"),
        ("nan", "1.npy: 5 scores are NaN or infinite"),
        ("negative", "1.npy: scores in [-0.5, 1], not probabilities in [0, 1]"),
        (
            "logits",
            "1.npy: scores in [0, 7], not probabilities in [0, 1]; if the files hold "
            "logits, give --scores logits",
        ),
    ],
)
def test_bad_inputs_exit_2_naming_the_file_and_keep_the_old_labels(
    scene, tmp_path, capsys, case, message
):
    write_masks(tmp_path / "masks", masks(3))
    classes = write_class_map(tmp_path / "classes.txt")
    good = ["--probabilities", "frame-{id}.{class}.png", "--classes", classes]
    assert import_labels(tmp_path, *good) == 0
    before = read_labels(tmp_path / "labels", 0)
    capsys.readouterr()
    argv = good
    if case == "missing":
        (tmp_path / "masks" / "frame-000001.box.png").unlink()
    elif case == "size":
        cv2.imwrite(
            str(tmp_path / "masks" / "frame-000002.book_b.png"), np.zeros((64, 64), np.uint8)
        )
    elif case == "class":
        cv2.imwrite(str(tmp_path / "masks" / "frame-000000.lamp.png"), np.zeros((48, 64), np.uint8))
    elif case == "id":
        for i in range(3):
            cv2.imwrite(
                str(tmp_path / "masks" / f"{i:06d}.png"), np.full((48, 64), 9 * (i == 1), np.uint8)
            )
        write_class_map(tmp_path / "ids.txt", "0 shelves\n")
        argv = ["--labels", "{id}.png", "--classes", tmp_path / "ids.txt"]
    elif case == "channels":
        for i in range(3):
            np.save(tmp_path / "masks" / f"{i}.npy", np.zeros((3, 48, 64), np.float32))
        write_class_map(tmp_path / "two.txt", "0 shelves\n1 books\n")
        argv = ["--probabilities", "{id}.npy", "--classes", tmp_path / "two.txt"]
    else:  # scores that are not probabilities in frame 1's array
        for i in range(3):
            probs = np.full((2, 48, 64), 0.5, np.float32)
            if i == 1:
                probs[0, :1, :5] = {"nan": np.nan, "negative": -0.5, "logits": 7.0}[case]
                probs[1, 0, 0] = {"nan": 0.5, "negative": 1.0, "logits": 0.0}[case]
            np.save(tmp_path / "masks" / f"{i}.npy", probs)
        write_class_map(tmp_path / "two.txt", "0 shelves\n1 books\n")
        argv = ["--probabilities", "{id}.npy", "--classes", tmp_path / "two.txt"]
    assert import_labels(tmp_path, *argv) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert (read_labels(tmp_path / "labels", 0) == before).all()
    assert not (tmp_path / "labels" / ".importing").exists()


WEIGHTS = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [-1, -1, -1]], np.float32)
"""A 1x1 convolution from RGB to 4 class scores: each channel wins where its colour does."""
BIAS = np.array([0, 0.2, 0, 0], np.float32)
ONNX_CLASSES = "0 wall\n1 floor\n2 books\n3 0\n"


def conv_model(path, layout="nchw", fixed=None, channels=3) -> None:
    """A one-layer ONNX network, built node by node (no download, no torch export)."""
    from onnx import TensorProto, helper, numpy_helper, save

    h, w = fixed or ("h", "w")
    shape = [1, channels, h, w] if layout == "nchw" else [1, h, w, channels]
    nodes, x = [], "image"
    if layout == "nhwc":
        nodes.append(helper.make_node("Transpose", ["image"], ["x"], perm=[0, 3, 1, 2]))
        x = "x"
    conv_out = "scores" if layout == "nchw" else "y"
    nodes.append(helper.make_node("Conv", [x, "W", "B"], [conv_out]))
    if layout == "nhwc":
        nodes.append(helper.make_node("Transpose", ["y"], ["scores"], perm=[0, 2, 3, 1]))
    graph = helper.make_graph(
        nodes,
        "conv",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, shape)],
        [helper.make_tensor_value_info("scores", TensorProto.FLOAT, None)],
        [
            numpy_helper.from_array(WEIGHTS[:, :channels].reshape(4, channels, 1, 1), "W"),
            numpy_helper.from_array(BIAS, "B"),
        ],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    save(model, str(path))


def expected_onnx_labels(rgb: np.ndarray, mean, std) -> tuple[np.ndarray, np.ndarray]:
    x = (rgb.astype(np.float32) / 255 - np.float32(mean)) / np.float32(std)
    scores = np.einsum("cd,hwd->chw", WEIGHTS, x) + BIAS[:, None, None]
    p = np.exp(scores - scores.max(0))
    p /= p.sum(0)
    nyu = np.array([nyu40.ID["wall"], nyu40.ID["floor"], BOOKS, 0], np.uint8)
    return nyu[p.argmax(0)], p.max(0)


def segment_onnx(tmp_path, *extra) -> int:
    model, classes = tmp_path / "m.onnx", tmp_path / "onnx.txt"
    argv = ["segment", str(tmp_path / "scene"), "--out", str(tmp_path / "seg"), "--size", "32x24",
            "--onnx", str(model), "--classes", str(classes), *extra]  # fmt: skip
    return main(argv)


IMAGENET = ([0.485, 0.456, 0.406], [0.229, 0.224, 0.225])


@pytest.mark.parametrize(
    "layout, mean, std", [("nchw", *IMAGENET), ("nhwc", [0.5, 0.4, 0.3], [0.2, 0.25, 0.3])]
)
def test_segment_onnx_normalises_runs_and_maps_channels(scene, tmp_path, layout, mean, std):
    conv_model(tmp_path / "m.onnx", layout)
    write_class_map(tmp_path / "onnx.txt", ONNX_CLASSES)
    flags = [] if layout == "nchw" else ["--layout", layout, "--mean", *map(str, mean),
                                          "--std", *map(str, std)]  # fmt: skip
    assert segment_onnx(tmp_path, *flags) == 0  # nchw: the default layout and normalisation
    for i in range(3):
        labels, conf = expected_onnx_labels(scene.read_rgb(i), mean, std)
        assert (read_labels(tmp_path / "seg", i) == labels).all()
        stored = read_confidence(tmp_path / "seg", i)
        assert np.abs(stored - conf).max() <= 0.5 / 255 + 1e-6
    record = json.loads((tmp_path / "seg" / "segment.json").read_text())
    assert record["onnx_config"]["layout"] == layout and record["working_size"] == "32x24"
    assert reused_labels(tmp_path / "seg", scene, [0, 1, 2])


def test_segment_onnx_feeds_a_fixed_input_size_and_resizes_back(scene, tmp_path):
    conv_model(tmp_path / "m.onnx", fixed=(12, 16))  # onnxruntime refuses any other size
    write_class_map(tmp_path / "onnx.txt", ONNX_CLASSES)
    assert segment_onnx(tmp_path) == 0
    assert read_labels(tmp_path / "seg", 0).shape == (24, 32)


@pytest.mark.parametrize(
    "classes, flags, message",
    [
        ("0 wall\n1 floor\n2 books\n", [], "m.onnx output: 4 channels, but"),
        (ONNX_CLASSES, ["--mean", "0.5"], "--mean: give 3 numbers"),
        (ONNX_CLASSES, ["--checkpoint", "ck.pt"], "--checkpoint (DeepLab) or --onnx"),
        ("wall wall\n", [], "onnx.txt: class 'wall' is not a number"),
        (ONNX_CLASSES, ["--mean", "nan", "nan", "nan"], "output holds NaN or infinite scores"),
        (ONNX_CLASSES, ["--layout", "nhwc"], "has 32 channels where --layout nhwc puts the colour"),
        (ONNX_CLASSES, ["grey"], "has 1 channels where --layout nchw puts the colour"),
    ],
)
def test_segment_onnx_refuses_what_it_cannot_map_or_feed(
    scene, tmp_path, capsys, classes, flags, message
):
    grey = flags == ["grey"]
    flags = [] if grey else flags
    conv_model(tmp_path / "m.onnx", fixed=(24, 32), channels=1 if grey else 3)
    write_class_map(tmp_path / "onnx.txt", classes)
    assert segment_onnx(tmp_path, *flags) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert not (tmp_path / "seg").exists()


def test_build_labeler_gives_either_network_behind_one_interface(scene, tmp_path):
    """``build_labeler`` is the one place a labeler is chosen: the stage and the records see
    the same two methods whichever network it is."""
    from mapsam.segmentation.checkpoint import save_checkpoint
    from mapsam.segmentation.config import NetworkConfig, OnnxConfig
    from mapsam.segmentation.frame_labeler import build_labeler
    from mapsam.segmentation.model import build_model

    conv_model(tmp_path / "m.onnx")
    write_class_map(tmp_path / "onnx.txt", ONNX_CLASSES)
    onnx = OnnxConfig(onnx=tmp_path / "m.onnx", classes=tmp_path / "onnx.txt")
    save_checkpoint(tmp_path / "ck.pt", build_model("mobilenet_v3_large", pretrained=False),
                    "mobilenet_v3_large")  # fmt: skip
    deeplab = NetworkConfig(checkpoint=tmp_path / "ck.pt", device="cpu", batch_size=2)
    with pytest.raises(InputError, match="--checkpoint \\(DeepLab\\) or --onnx"):
        build_labeler(deeplab, onnx)
    for labeler, kind in ((build_labeler(NetworkConfig(), onnx), "onnx"),
                          (build_labeler(deeplab), "checkpoint")):  # fmt: skip
        about = labeler.describe(scene)
        assert kind in about and "device" in about
        (ids, pred), *_ = labeler.predict_scene(scene, scene.frame_ids[:2])
        assert pred.labels.shape[0] == len(ids) and pred.confidence.shape == pred.labels.shape
    assert about["backbone"] == "mobilenet_v3_large" and about["batch_size"] == 2

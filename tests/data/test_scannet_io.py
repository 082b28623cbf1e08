import shutil

import numpy as np
import pytest

from conftest import plane_depth, write_tiny_scene
from mapsam.camera import scale_intrinsics
from mapsam.data import Frame, Scene, SceneWriter
from mapsam.data.scannet import INTRINSIC_DEPTH, META_FILE
from mapsam.errors import InputError
from mapsam.io import write_image, write_json


def test_write_read_round_trips_exactly(tiny_scene):
    root, frames = tiny_scene
    scene = Scene(root, size=None)
    assert len(scene) == len(frames) and scene.frame_ids == list(range(len(frames)))
    assert scene.label_space == "nyu40"
    for written, read in zip(frames, scene, strict=True):
        assert read.index == written.index
        assert np.array_equal(read.rgb, written.rgb)
        assert np.array_equal(read.gt, written.gt)
        assert np.array_equal(read.pose, written.pose)
        assert np.allclose(read.K_color, written.K_color) and np.allclose(
            read.K_depth, read.K_color
        )
        # depth survives to the millimetre
        assert np.abs(read.depth - np.round(written.depth * 1000) / 1000).max() < 1e-6
        assert np.abs(read.depth - written.depth).max() <= 0.0005 + 1e-6


def test_jpeg_colour_is_close(tmp_path):
    f = write_tiny_scene(tmp_path / "a", n=1)[0]
    u, v = np.meshgrid(np.arange(64), np.arange(48))
    smooth = np.stack([u * 4, v * 5, (u + v) * 2], -1).astype(np.uint8)
    SceneWriter(tmp_path / "s").write(Frame(0, smooth, f.depth, f.pose, f.K_color, f.K_depth))
    scene = Scene(tmp_path / "s", size=None)
    assert (tmp_path / "s" / "color" / "0.jpg").is_file() and not scene.has_gt
    rgb = scene[0].rgb
    assert np.abs(rgb.astype(int) - smooth).mean() < 2 and scene[0].gt is None


def test_scannet_like_sizes_are_brought_to_the_working_resolution(tmp_path):
    """Colour and depth of different sizes and intrinsics line up at the working size."""
    root = tmp_path / "scannet_like"
    Kc = np.array([[115.0, 0, 64.3], [0, 116.0, 47.8], [0, 0, 1]])  # 128x96 colour
    Kd = np.array([[57.5, 0, 31.4], [0, 57.9, 24.1], [0, 0, 1]])  # 64x48 depth
    rgb = np.zeros((96, 128, 3), np.uint8)
    rgb[:, 64:] = 200  # right half bright: checks colour is resized, not cropped
    gt = np.zeros((96, 128), np.uint8)
    gt[:, 64:] = 5
    SceneWriter(root).write(Frame(0, rgb, plane_depth(Kd, (64, 48)), np.eye(4), Kc, Kd, gt))
    scene = Scene(root, size=(80, 60))
    f = scene[0]
    assert f.rgb.shape == (60, 80, 3) and f.depth.shape == (60, 80) and f.gt.shape == (60, 80)
    assert np.allclose(f.K_color, scale_intrinsics(Kc, (128, 96), (80, 60)))
    assert np.array_equal(f.K_depth, f.K_color)
    expected = plane_depth(f.K_color, (80, 60))
    inside = f.depth > 0
    assert inside.mean() > 0.9
    assert np.abs(f.depth[inside] - expected[inside]).max() < 0.03  # nearest-pixel sampling
    assert (f.gt[:, 42:] == 5).all() and (f.gt[:, :38] == 0).all()
    assert f.rgb[:, 42:].min() > 150 and f.rgb[:, :38].max() < 50
    unregistered = Scene(root, size=(80, 60), register_depth=False)[0]
    assert np.allclose(unregistered.K_depth, scale_intrinsics(Kd, (64, 48), (80, 60)))


def test_raw_scannet_ids_map_through_the_tsv(tmp_path):
    root = tmp_path / "raw"
    frames = write_tiny_scene(root, n=1)
    write_json(root / META_FILE, {"label_space": "scannet"})
    raw = np.full((48, 64), 3, np.uint16)
    raw[0, 0] = 1000
    write_image(root / "label-filt" / "0.png", raw)
    with pytest.raises(InputError, match=r"scannetv2-labels\.combined\.tsv"):
        Scene(root, size=None).read_gt(0)
    tsv = tmp_path / "scannetv2-labels.combined.tsv"
    tsv.write_text("id\tnyu40id\n3\t7\n1000\t40\n")
    gt = Scene(root, size=None, label_map=tsv).read_gt(0)
    assert gt[0, 0] == 40 and (gt.ravel()[1:] == 7).all()
    assert Scene(root, size=None).read_gt(0)[0, 0] == 40, "found beside the scene folder"
    del frames


# -- bad input: each names the file and the problem, when the frame is read -------------------
def test_missing_folder(tmp_path):
    root = tmp_path / "s"
    write_tiny_scene(root, n=1)
    with pytest.raises(InputError, match="not found"):
        Scene(tmp_path / "nope")
    (root / "pose" / "0.txt").unlink()
    (root / "pose").rmdir()
    with pytest.raises(InputError, match=r"pose: folder missing"):
        Scene(root)


@pytest.mark.parametrize(
    "damage, match",
    [
        (lambda r: (r / "color" / "1.png").write_bytes(b"not an image"), r"1\.png: not a readable"),
        (lambda r: (r / "depth" / "1.png").unlink(), r"depth/1\.png: file not found"),
        (lambda r: write_image(r / "depth" / "1.png", np.zeros((48, 64), np.uint8)),
         r"1\.png: depth \(uint16 millimetres\) must be uint16, got uint8"),
        (lambda r: write_image(r / "depth" / "1.png", np.zeros((48, 64, 3), np.uint8)),
         r"1\.png: depth .* single-channel"),
        (lambda r: write_image(r / "depth" / "1.png", np.zeros((40, 64), np.uint16)),
         r"1\.png: depth is 64x40, but this scene's depth is 64x48"),
        (lambda r: (r / "pose" / "1.txt").write_text("1 0 0\nfoo"), r"1\.txt: pose does not parse"),
        (lambda r: (r / "pose" / "1.txt").write_text("1 0 0 0"), r"1\.txt: pose must hold 4x4"),
        (lambda r: (r / "pose" / "1.txt").write_text(" ".join(["2"] * 16)), "orthonormal"),
        (lambda r: write_image(r / "label-filt" / "1.png", np.full((48, 64), 77, np.uint8)),
         r"1\.png: label ids must lie in 0..40"),
        (lambda r: write_image(r / "label-filt" / "1.png", np.zeros((10, 64), np.uint8)),
         r"1\.png: label image is 64x10, not the aspect ratio"),
    ],
)  # fmt: skip
def test_bad_frame_files_raise_on_read(tmp_path, damage, match):
    root = tmp_path / "s"
    write_tiny_scene(root, n=2)
    damage(root)
    scene = Scene(root, size=None)
    scene.frame(0)  # the undamaged frame still reads
    with pytest.raises(InputError, match=match):
        scene.frame(1)


def test_missing_intrinsics(tmp_path):
    root = tmp_path / "s"
    write_tiny_scene(root, n=1)
    (root / INTRINSIC_DEPTH).unlink()
    with pytest.raises(InputError, match=r"intrinsic_depth\.txt: depth intrinsics file not found"):
        Scene(root)[0]


def test_bad_metadata(tmp_path):
    root = tmp_path / "s"
    write_tiny_scene(root, n=1)
    (root / META_FILE).write_text("{")
    with pytest.raises(InputError, match=r"mapsam\.json: scene metadata is not valid JSON"):
        Scene(root)
    write_json(root / META_FILE, {"label_space": "coco"})
    with pytest.raises(InputError, match="label_space"):
        Scene(root)


def test_writer_rejects_changing_intrinsics(tmp_path):
    frames = write_tiny_scene(tmp_path / "a", n=1)
    w = SceneWriter(tmp_path / "b")
    w.write(frames[0])
    f = frames[0]
    with pytest.raises(InputError, match="intrinsics differ"):
        w.write(Frame(1, f.rgb, f.depth, f.pose, f.K_color * 2, f.K_depth, f.gt))


def test_zero_padded_names_and_3x3_intrinsics_read_and_map(tmp_path, capsys):
    """A scene written by hand the way other tools name files (color/000000.jpg)."""
    from mapsam.cli import main
    from mapsam.io import write_matrix

    written = write_tiny_scene(tmp_path / "plain", n=3)
    root = tmp_path / "padded"
    for sub, ext in (
        ("color", ".png"),
        ("depth", ".png"),
        ("pose", ".txt"),
        ("label-filt", ".png"),
    ):
        (root / sub).mkdir(parents=True)
        for i in range(3):
            (tmp_path / "plain" / sub / f"{i}{ext}").rename(root / sub / f"{i:06d}{ext}")
    (tmp_path / "plain" / META_FILE).rename(root / META_FILE)
    write_matrix(root / "intrinsic" / "intrinsic_color.txt", written[0].K_color)  # 3x3
    write_matrix(root / INTRINSIC_DEPTH, written[0].K_depth)
    scene = Scene(root, size=None)
    assert scene.frame_ids == [0, 1, 2]
    assert np.array_equal(scene.read_pose(2), written[2].pose)
    assert np.array_equal(scene.K_color_native, written[0].K_color)
    assert np.array_equal(scene[1].gt, written[1].gt) and scene.gt_path(1).name == "000001.png"
    assert (
        main(["map", str(root), "--out", str(tmp_path / "m.npz"), "--no-mesh", "--voxel", "0.2"])
        == 0
    )
    assert "3 frames integrated" in capsys.readouterr().out


def test_two_colour_files_for_one_frame_id_are_refused(tmp_path):
    write_tiny_scene(tmp_path / "s", n=2)
    shutil.copy(tmp_path / "s" / "color" / "0.png", tmp_path / "s" / "color" / "000.png")
    with pytest.raises(InputError, match="frame 0 already has"):
        Scene(tmp_path / "s")

"""`mapsam import`: tiny recordings of each format, written here from the published formats,
read back through the CLI and `Scene`."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mapsam.cli import main
from mapsam.data import Scene
from recording_builders import (
    intrinsics,
    random_pose,
    write_7scenes,
    write_label_zip,
    write_sens,
    write_tum,
)

W, H = 40, 30


def images(n: int, seed: int = 0, size=(W, H), z_mm: tuple[int, int] = (800, 3000)):
    """Smooth random colour (JPEG keeps it close) and random uint16 depth in ``z_mm``."""
    rng = np.random.default_rng(seed)
    coarse = [rng.integers(0, 256, (3, 4, 3)).astype(np.float32) for _ in range(n)]
    colors = [cv2.resize(c, size, interpolation=cv2.INTER_LINEAR).astype(np.uint8) for c in coarse]
    depths = [rng.integers(*z_mm, (size[1], size[0])).astype(np.uint16) for _ in range(n)]
    return colors, depths


def import_json(capsys, *argv) -> dict:
    assert main(["import", *map(str, argv), "--json"]) == 0
    return json.loads(capsys.readouterr().out)


# -- ScanNet .sens --------------------------------------------------------------------------
@pytest.fixture
def sens(tmp_path):
    rng = np.random.default_rng(1)
    colors, _ = images(5, size=(48, 36))
    _, depths = images(5, seed=2)
    poses = [random_pose(rng) for _ in range(5)]
    poses[3][:] = -np.inf  # ScanNet marks lost tracking this way
    K_color, K_depth = intrinsics(50.5, 51.25, 23.5, 17.75), intrinsics(40.125, 40.5, 19.5, 14.5)
    path = tmp_path / "scene0000_00.sens"
    write_sens(path, colors, depths, poses, K_color, K_depth)
    labels = {i: rng.integers(0, 300, (H, W)).astype(np.uint16) for i in (0, 2, 4)}
    write_label_zip(tmp_path / "scene0000_00_2d-label-filt.zip", labels)
    return path, colors, depths, poses, K_color, K_depth, labels


def test_sens_round_trips_poses_intrinsics_depth_and_labels(sens, tmp_path, capsys):
    path, colors, depths, poses, K_color, K_depth, labels = sens
    out = tmp_path / "scene"
    zip_path = tmp_path / "scene0000_00_2d-label-filt.zip"
    summary = import_json(capsys, "scannet-sens", path, "--out", out, "--labels", zip_path)
    assert summary["frames_written"] == 5 and summary["sensor"] == "StructureSensor"
    assert summary["depth_warning"] is None
    scene = Scene(out, size=None)
    assert scene.frame_ids == [0, 1, 2, 3, 4] and scene.label_space == "scannet"
    assert np.array_equal(scene.K_color_native, K_color.astype(np.float32))
    assert np.array_equal(scene.K_depth_native, K_depth.astype(np.float32))
    assert scene.color_size == (48, 36) and scene.depth_size == (W, H)
    assert scene.depth_to_color is None
    for i in range(5):
        expected = poses[i].astype(np.float32).astype(np.float64)
        assert np.array_equal(scene.read_pose(i), expected, equal_nan=True)
        assert np.array_equal(np.round(scene.read_depth_native(i) * 1000), depths[i])
        assert np.abs(scene.read_rgb(i).astype(int) - colors[i]).mean() < 3  # JPEG twice
        gt_file = scene.gt_path(i)
        assert gt_file.exists() == (i in labels)
    raw = cv2.imread(str(scene.gt_path(2)), cv2.IMREAD_UNCHANGED)
    assert np.array_equal(raw, labels[2])


def test_sens_every_and_limit_keep_the_stream_frame_ids(sens, tmp_path, capsys):
    path = sens[0]
    summary = import_json(
        capsys, "scannet-sens", path, "--out", tmp_path / "s", "--every", "2", "--limit", "2"
    )
    assert summary["frames_in_source"] == 5 and summary["frames_written"] == 2
    scene = Scene(tmp_path / "s", size=None)
    assert scene.frame_ids == [0, 2]
    assert np.array_equal(scene.read_pose(2), sens[3][2].astype(np.float32).astype(np.float64))


def test_truncated_sens_exits_2_naming_the_file_and_writes_nothing(sens, tmp_path, capsys):
    path = sens[0]
    data = path.read_bytes()
    cut = tmp_path / "cut.sens"
    cut.write_bytes(data[: len(data) - 100])
    assert main(["import", "scannet-sens", str(cut), "--out", str(tmp_path / "s")]) == 2
    err = capsys.readouterr().err
    assert f"{cut}: truncated" in err and "frame 4 of 5" in err
    assert not (tmp_path / "s").exists()
    cut.write_bytes(data[:50])
    assert main(["import", "scannet-sens", str(cut), "--out", str(tmp_path / "s")]) == 2
    assert f"{cut}: truncated in the calibration" in capsys.readouterr().err


def test_sens_extrinsics_are_kept_and_depth_is_moved_into_the_colour_camera(tmp_path, capsys):
    K = intrinsics(40.0, 40.0, 19.5, 14.5)
    depth = np.full((H, W), 2000, np.uint16)  # a wall 2 m in front of the depth camera
    offset = np.eye(4)
    offset[:3, 3] = (0, 0, -0.5)  # the depth camera sits 0.5 m behind the colour camera
    colors, _ = images(1)
    write_sens(tmp_path / "a.sens", colors, [depth], [np.eye(4)], K, K, extrinsic_depth=offset)
    import_json(capsys, "scannet-sens", tmp_path / "a.sens", "--out", tmp_path / "s")
    scene = Scene(tmp_path / "s", size=None)
    assert np.array_equal(scene.depth_to_color, offset)
    registered = scene.read_depth(0)
    seen = registered > 0
    assert seen.mean() > 0.5 and np.allclose(registered[seen], 1.5, atol=1e-6)


# -- 7-Scenes -------------------------------------------------------------------------------
def test_7scenes_round_trip_with_invalid_depth(tmp_path, capsys):
    rng = np.random.default_rng(3)
    colors, depths = images(3, size=(640, 480))  # the size the default intrinsics describe
    depths[1][:5] = 65535  # 7-Scenes' "no measurement"
    poses = [random_pose(rng) for _ in range(3)]
    write_7scenes(tmp_path / "seq-01", colors, depths, poses)
    summary = import_json(
        capsys, "7scenes", tmp_path / "seq-01", "--out", tmp_path / "s", "--color-ext", "png"
    )
    assert summary["frames_written"] == 3 and summary["depth_scale"] == 1000
    scene = Scene(tmp_path / "s", size=None)
    assert np.array_equal(scene.K_color_native, intrinsics(585, 585, 320, 240))
    for i in range(3):
        assert np.array_equal(scene.read_pose(i), poses[i])
        assert np.array_equal(scene.read_rgb(i), colors[i])
    d = scene.read_depth_native(1)
    assert (d[:5] == 0).all() and np.array_equal(np.round(d[5:] * 1000), depths[1][5:])


def test_7scenes_depth_to_colour_offset_turns_depth_poses_into_colour_poses(tmp_path, capsys):
    colors, depths = images(1, size=(64, 48))
    write_7scenes(tmp_path / "seq", colors, depths, [np.eye(4)])
    main(["import", "7scenes", str(tmp_path / "seq"), "--out", str(tmp_path / "s")])
    main(["import", "7scenes", str(tmp_path / "seq"), "--out", str(tmp_path / "t"),
          "--depth-to-color", "0.05 0 0 0 0 0 1", "--intrinsics", "60 60 31.5 23.5"])  # fmt: skip
    capsys.readouterr()
    scene = Scene(tmp_path / "t", size=None)
    expected = np.eye(4)
    expected[0, 3] = -0.05  # colour camera = depth camera moved by the inverse offset
    assert np.allclose(scene.read_pose(0), expected, atol=1e-15)
    assert np.allclose(scene.depth_to_color[:3, 3], (0.05, 0, 0))
    assert np.array_equal(scene.K_color_native, intrinsics(60, 60, 31.5, 23.5))


def test_7scenes_colour_may_be_jpeg_but_one_image_per_frame(tmp_path, capsys):
    colors, depths = images(2, size=(640, 480))
    write_7scenes(tmp_path / "seq", colors, depths, [np.eye(4)] * 2, color_ext=".jpg")
    summary = import_json(capsys, "7scenes", tmp_path / "seq", "--out", tmp_path / "s")
    assert summary["frames_written"] == 2
    scene = Scene(tmp_path / "s", size=None)
    assert np.abs(scene.read_rgb(1).astype(int) - colors[1]).mean() < 3  # JPEG twice
    extra = tmp_path / "seq" / "frame-000001.color.png"
    extra.write_bytes((tmp_path / "s" / "color" / "1.jpg").read_bytes())
    assert main(["import", "7scenes", str(tmp_path / "seq"), "--out", str(tmp_path / "t")]) == 2
    assert f"{extra}: a second colour image for frame 1" in capsys.readouterr().err


def test_7scenes_missing_pose_exits_2_naming_it(tmp_path, capsys):
    colors, depths = images(2)
    write_7scenes(tmp_path / "seq", colors, depths, [np.eye(4)] * 2)
    (tmp_path / "seq" / "frame-000001.pose.txt").unlink()
    assert main(["import", "7scenes", str(tmp_path / "seq"), "--out", str(tmp_path / "s")]) == 2
    assert "frame-000001.pose.txt: file not found" in capsys.readouterr().err


# -- TUM RGB-D ------------------------------------------------------------------------------
def tum_sequence(root, rgb_offset=0.0, depth_offset=0.011):
    """Colour at ~30 Hz, depth 11 ms later, motion capture at 100 Hz, all on their own clocks;
    the 4th colour image has no depth within 20 ms."""
    rng = np.random.default_rng(4)
    colors, depths = images(5, size=(640, 480))  # the size TUM's calibration describes
    depths = [(d.astype(np.uint32) * 5).clip(0, 65535).astype(np.uint16) for d in depths]
    t0 = 1305031102.175304
    rgb_stamps = [t0 + rgb_offset + 0.0333 * k for k in range(5)]
    depth_stamps = [t + depth_offset for t in rgb_stamps]
    depth_stamps[3] += 0.05
    gt = []
    for k in range(40):
        t = t0 - 0.0025 + 0.01 * k
        q = Rotation.from_rotvec(rng.normal(scale=0.3, size=3)).as_quat()
        gt.append((t, rng.normal(size=3), q * (1 if k % 2 else -1)))  # either quaternion sign
    rgb = list(zip(rgb_stamps, colors, strict=True))
    write_tum(root, rgb, list(zip(depth_stamps, depths, strict=True)), gt)
    return rgb_stamps, depths, gt


def test_tum_associates_unsynchronised_stamps(tmp_path, capsys):
    root = tmp_path / "rgbd_dataset_freiburg2_desk"
    rgb_stamps, depths, gt = tum_sequence(root)
    summary = import_json(capsys, "tum", root, "--out", tmp_path / "s")
    assert summary["frames_written"] == 4 and summary["skipped_no_depth"] == 1
    assert summary["intrinsics"] == "freiburg2" and summary["depth_scale"] == 5000
    assert summary["max_pose_gap_s"] <= 0.005 + 1e-6
    scene = Scene(tmp_path / "s", size=None)
    assert np.array_equal(scene.K_color_native, intrinsics(520.9, 521.0, 325.1, 249.7))
    kept = [0, 1, 2, 4]
    for frame_id, k in enumerate(kept):
        _, t, q = min(gt, key=lambda g: abs(g[0] - rgb_stamps[k]))
        pose = scene.read_pose(frame_id)
        assert np.allclose(pose[:3, :3], Rotation.from_quat(q).as_matrix(), rtol=0, atol=1e-12)
        assert np.array_equal(pose[:3, 3], t)
        assert np.array_equal(np.round(scene.read_depth_native(frame_id) * 1000) * 5, depths[k])
    stamps = scene.meta["source"]["frame_stamps_s"]  # frame id -> colour stamp, for evaluation
    assert stamps == pytest.approx([rgb_stamps[k] for k in kept], abs=1e-6)


def test_tum_unassociable_stamps_exit_2_naming_the_lists(tmp_path, capsys):
    tum_sequence(tmp_path / "seq", depth_offset=0.5)
    assert main(["import", "tum", str(tmp_path / "seq"), "--out", str(tmp_path / "s")]) == 2
    err = capsys.readouterr().err
    assert f"{tmp_path / 'seq' / 'rgb.txt'}: no colour image has a depth image" in err
    assert "--tolerance" in err and not (tmp_path / "s").exists()
    (tmp_path / "seq" / "groundtruth.txt").unlink()
    assert main(["import", "tum", str(tmp_path / "seq"), "--out", str(tmp_path / "s")]) == 2
    assert "groundtruth.txt: file not found" in capsys.readouterr().err


# -- any folder -----------------------------------------------------------------------------
def write_frame_folder(root, colors, depths, poses):
    """Zero-padded names in their own scheme: rgb/img_00000.png, d/img_00000.png (the uint16
    values given), traj/00000.txt."""
    from recording_builders import encode

    for sub in ("rgb", "d", "traj"):
        (root / sub).mkdir(parents=True)
    for k, (rgb, depth, pose) in enumerate(zip(colors, depths, poses, strict=True)):
        (root / "rgb" / f"img_{k:05d}.png").write_bytes(encode(rgb, ".png"))
        (root / "d" / f"img_{k:05d}.png").write_bytes(encode(depth.astype(np.uint16), ".png"))
        np.savetxt(root / "traj" / f"{k:05d}.txt", pose, fmt="%.17g")


def write_folder(root, n=3, raw_scale=1000.0):
    """Random colour and poses, depth 2 m stored with ``raw_scale`` units per metre."""
    rng = np.random.default_rng(5)
    colors, _ = images(n, size=(64, 48))
    poses = [random_pose(rng) for _ in range(n)]
    depths = [np.full((48, 64), round(2.0 * raw_scale), np.uint16) for _ in range(n)]
    write_frame_folder(root, colors, depths, poses)
    return colors, poses


FOLDER_ARGS = ["--color", "rgb/img_{id}.png", "--depth", "d/img_{id}.png"]
FOLDER_ARGS += ["--pose", "traj/{id}.txt", "--color-ext", "png"]


def test_folder_by_patterns_with_3x3_intrinsics_file(tmp_path, capsys):
    colors, poses = write_folder(tmp_path / "rec")
    K = intrinsics(61.5, 62.0, 31.5, 23.5)
    np.savetxt(tmp_path / "K.txt", K, fmt="%.17g")
    summary = import_json(
        capsys, "folder", tmp_path / "rec", "--out", tmp_path / "s", "--intrinsics",
        tmp_path / "K.txt", *FOLDER_ARGS,
    )  # fmt: skip
    assert summary["frames_written"] == 3 and summary["depth_warning"] is None
    scene = Scene(tmp_path / "s", size=None)
    assert np.array_equal(scene.K_color_native, K) and np.array_equal(scene.K_depth_native, K)
    for i in range(3):
        assert np.array_equal(scene.read_pose(i), poses[i])
        assert np.array_equal(scene.read_rgb(i), colors[i])
        assert np.allclose(scene.read_depth_native(i), 2.0)


def test_wrong_depth_units_warn_at_import_info_and_map(tmp_path, capsys):
    write_folder(tmp_path / "rec", raw_scale=10000.0)  # 0.1 mm units, read as millimetres
    argv = ["import", "folder", str(tmp_path / "rec"), "--out", str(tmp_path / "s")]
    assert main([*argv, "--intrinsics", "60 60 31.5 23.5", *FOLDER_ARGS]) == 0
    err = capsys.readouterr().err
    assert "median depth 20 m is implausible indoors" in err and "--depth-scale 10000" in err
    assert main(["info", str(tmp_path / "s"), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["depth"]["median_m"] == pytest.approx(20.0) and info["depth"]["valid_share"] == 1
    assert "--depth-scale 10000" in info["depth_warning"]
    map_argv = ["map", str(tmp_path / "s"), "--labels", "none", "--no-mesh", "--voxel", "0.5"]
    assert main([*map_argv, "--out", str(tmp_path / "m.npz"), "--size", "32x24"]) == 0
    assert "--depth-scale 10000" in capsys.readouterr().err
    # the right scale: no warning, and info reports it
    argv[-1] = str(tmp_path / "t")
    scaled = [*argv, "--intrinsics", "60 60 31.5 23.5", "--depth-scale", "10000"]
    assert main(scaled + FOLDER_ARGS) == 0
    assert main(["info", str(tmp_path / "t")]) == 0
    captured = capsys.readouterr()
    assert "median 2.000 m" in captured.out and "warning" not in captured.err


def test_folder_missing_depth_exits_2_naming_it(tmp_path, capsys):
    write_folder(tmp_path / "rec")
    (tmp_path / "rec" / "d" / "img_00001.png").unlink()
    argv = ["import", "folder", str(tmp_path / "rec"), "--out", str(tmp_path / "s")]
    assert main([*argv, "--intrinsics", "60 60 31.5 23.5", *FOLDER_ARGS]) == 2
    assert f"{tmp_path / 'rec' / 'd' / 'img_00001.png'}: file not found" in capsys.readouterr().err
    assert main([*argv, *FOLDER_ARGS]) == 2
    assert "--intrinsics is required" in capsys.readouterr().err


def test_intrinsics_of_another_size_or_no_valid_pose_write_nothing(tmp_path, capsys):
    write_folder(tmp_path / "rec")
    argv = ["import", "folder", str(tmp_path / "rec"), "--out", str(tmp_path / "s"), *FOLDER_ARGS]
    assert main([*argv, "--intrinsics", "585 585 320 240"]) == 2  # a 640x480 K, 64x48 images
    assert "colour intrinsics: principal point (320, 240) is far from the centre of the 64x48" in (
        capsys.readouterr().err
    )
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rec"]
    for pose in (tmp_path / "rec" / "traj").iterdir():
        pose.write_text("nan " * 16)
    assert main([*argv, "--intrinsics", "60 60 31.5 23.5"]) == 2
    assert "none of the 3 frames has a valid (finite, rigid) pose" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rec"]


def test_import_refuses_an_existing_scene(tmp_path, capsys):
    write_folder(tmp_path / "rec")
    (tmp_path / "s").mkdir()
    (tmp_path / "s" / "keep.txt").write_text("mine")
    argv = ["import", "folder", str(tmp_path / "rec"), "--out", str(tmp_path / "s")]
    assert main([*argv, "--intrinsics", "60 60 31.5 23.5", *FOLDER_ARGS]) == 2
    assert "already exists" in capsys.readouterr().err
    assert (tmp_path / "s" / "keep.txt").read_text() == "mine"


def rotate_left(values: np.ndarray, n: int) -> np.ndarray:
    v = values.astype(np.uint32)
    return (((v << n) | (v >> (16 - n))) & 0xFFFF).astype(np.uint16)


@pytest.mark.parametrize(
    "decode, encode",
    [("shift:3", lambda mm: (mm << 3) | 5), ("rotate:3", lambda mm: rotate_left(mm, 3))],
)
def test_folder_depth_decoding_and_invalid_value(tmp_path, capsys, decode, encode):
    colors, _ = images(2, size=(64, 48))
    _, mm = images(2, size=(64, 48))
    stored = [encode(d) for d in mm]
    for d in stored:
        d[:4] = 65535  # the camera's "no measurement"
    write_frame_folder(tmp_path / "rec", colors, stored, [np.eye(4)] * 2)
    argv = [tmp_path / "rec", "--intrinsics", "60 60 31.5 23.5", *FOLDER_ARGS]
    summary = import_json(
        capsys, "folder", *argv, "--out", tmp_path / "s", "--depth-decode", decode,
        "--invalid-depth", 65535,
    )  # fmt: skip
    assert summary["depth_decode"] == decode and summary["invalid_depth"] == 65535
    scene = Scene(tmp_path / "s", size=None)
    for i in range(2):
        depth = scene.read_depth_native(i)
        assert (depth[:4] == 0).all()
        assert np.array_equal(np.round(depth[4:] * 1000), mm[i][4:])


def test_bad_depth_decoding_exits_2_naming_the_flag(tmp_path, capsys):
    write_folder(tmp_path / "rec")
    argv = ["import", "folder", str(tmp_path / "rec"), "--out", str(tmp_path / "s")]
    for bad in ("rotate:16", "twist:3", "shift"):
        assert main([*argv, "--intrinsics", "60 60 31.5 23.5", "--depth-decode", bad]) == 2
        assert f"--depth-decode {bad!r}" in capsys.readouterr().err
    assert main([*argv, "--intrinsics", "60 60 31.5 23.5", "--depth-scale", "mm"]) == 2
    assert "--depth-scale must be a number >= 0 or auto" in capsys.readouterr().err
    assert not (tmp_path / "s").exists()


def test_folder_labels_mapped_to_nyu40_through_a_table(tmp_path, capsys):
    from recording_builders import encode

    write_folder(tmp_path / "rec", n=2)
    (tmp_path / "rec" / "lab").mkdir()
    raw = np.zeros((48, 64), np.uint16)
    raw[:, 16:], raw[:, 32:], raw[:, 48:] = 48, 132, 999  # 999: not in the table
    (tmp_path / "rec" / "lab" / "img_00001.png").write_bytes(encode(raw, ".png"))
    table = tmp_path / "my-labels.tsv"
    table.write_text("id\tnyu40id\tname\n0\t15\tshelf\n48\t40\tstems\n132\t23\tbook\n")
    argv = [tmp_path / "rec", "--intrinsics", "60 60 31.5 23.5", *FOLDER_ARGS]
    labels = ["--labels", "lab/img_{id}.png", "--label-map", table]
    import_json(capsys, "folder", *argv, "--out", tmp_path / "s", *labels)
    scene = Scene(tmp_path / "s", size=None)
    assert scene.label_space == "nyu40" and scene.read_gt(0) is None
    gt = scene.read_gt(1)
    assert (gt[:, :16] == 15).all() and (gt[:, 16:32] == 40).all()
    assert (gt[:, 32:48] == 23).all() and (gt[:, 48:] == 0).all()
    out = ["--out", str(tmp_path / "t")]
    assert main(["import", "folder", *map(str, argv), *out, "--label-map", str(table)]) == 2
    assert "--label-map needs --labels" in capsys.readouterr().err
    missing = ["--labels", "lab/img_{id}.png", "--label-map", str(tmp_path / "nope.tsv")]
    assert main(["import", "folder", *map(str, argv), *out, *missing]) == 2
    assert f"{tmp_path / 'nope.tsv'}: ScanNet label mapping" in capsys.readouterr().err


def room_folder(root, translate=True, units_per_metre=5000):
    """The test room walked through, depth stored at ``units_per_metre``; its intrinsics."""
    from conftest import room_frames

    frames = room_frames(translate=translate)
    depths = [np.round(f.depth * units_per_metre) for f in frames]
    write_frame_folder(root, [f.rgb for f in frames], depths, [f.pose for f in frames])
    K = frames[0].K_color
    return frames, f"{K[0, 0]} {K[1, 1]} {K[0, 2]} {K[1, 2]}"


def test_depth_scale_auto_measures_the_units_from_the_poses(tmp_path, capsys):
    frames, K = room_folder(tmp_path / "rec")
    argv = [tmp_path / "rec", "--intrinsics", K, *FOLDER_ARGS, "--depth-scale", "auto"]
    summary = import_json(capsys, "folder", *argv, "--out", tmp_path / "s")
    assert summary["depth_scale"] == 5000 and summary["depth_warning"] is None
    assert summary["depth_scale_measured"]["units_per_metre"] == pytest.approx(5000, rel=0.02)
    scene = Scene(tmp_path / "s", size=None)
    assert scene.meta["source"]["depth_scale"] == 5000
    assert np.abs(scene.read_depth_native(2) - frames[2].depth).max() < 1e-3
    room_folder(tmp_path / "still", translate=False)
    argv[0] = tmp_path / "still"
    assert main(["import", "folder", *map(str, argv), "--out", str(tmp_path / "t")]) == 2
    err = capsys.readouterr().err
    assert f"{tmp_path / 'still'}: --depth-scale auto cannot measure" in err
    assert "without translation" in err and not (tmp_path / "t").exists()

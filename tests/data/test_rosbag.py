"""ROS bag input: bags written with rosbags itself, read back through mapsam."""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from bag_builder import T0, BagBuilder
from mapsam.camera import parse_extrinsic, pose_matrices, scale_intrinsics
from mapsam.cli import main
from mapsam.data import Scene
from mapsam.data.rosbag import BagTopics, read_bag
from mapsam.data.rosbag.poses import TransformTree
from mapsam.data.rosbag.sync import nearest
from mapsam.errors import InputError

SIZE = (64, 48)
PERIOD = 33_000_000  # 30 Hz, in ns
TOPICS = BagTopics()  # default (RealSense) names for colour, depth and info
POSE_TOPIC = {"pose": "/camera/pose", "odometry": "/odom", "tf": "/tf"}
BODY_TO_OPTICAL = "0.1 0 0.2 -0.5 0.5 -0.5 0.5"
DEPTH_INFO = "/camera/depth/camera_info"


@dataclass
class Written:
    """What a test bag holds, per frame, in mapsam's terms."""

    K: np.ndarray
    rgb: list[np.ndarray] = field(default_factory=list)
    depth: list[np.ndarray] = field(default_factory=list)
    pose: list[np.ndarray] = field(default_factory=list)


def make_bag(
    path: Path,
    ros: int,
    pose_kind: str,
    storage: str = "sqlite3",
    n: int = 6,
    color: str = "rgb8",
    depth_encoding: str = "16UC1",
    depth_offset_ns: int = 0,
    drop_depth: tuple[int, ...] = (),
    late_pose: tuple[int, ...] = (),
    lost_pose: tuple[int, ...] = (),
    depth_size: tuple[int, int] = SIZE,
    seed: int = 0,
) -> Written:
    """n frames of random colour and depth (exact millimetres) with random poses; depth and pose
    stamps jittered by a few ms around the colour stamps, and arriving in mixed bag order."""
    rng = np.random.default_rng(seed)
    b = BagBuilder(ros)
    w, h = SIZE
    K = np.array([[50.0, 0, 31.5], [0, 52.0, 23.5], [0, 0, 1]])
    out = Written(K)
    msgs = [(T0 - 10**6, TOPICS.info_topic, b.info(T0, K, SIZE))]
    K_depth = scale_intrinsics(K, SIZE, depth_size)
    msgs.append((T0 - 10**6, DEPTH_INFO, b.info(T0, K_depth, depth_size)))
    body_to_optical = parse_extrinsic(BODY_TO_OPTICAL)
    if pose_kind == "tf":
        static = b.tf(T0, "base_link", TOPICS.tf_child, body_to_optical)
        msgs.append((T0 - 10**6, TOPICS.tf_static_topic, static))
    for i in range(n):
        stamp = T0 + i * PERIOD
        rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        mm = rng.integers(300, 5000, depth_size[::-1]).astype(np.uint16)
        mm[0, :5] = 0  # no measurement
        pose = np.eye(4)
        pose[:3, :3] = Rotation.random(random_state=seed * 100 + i).as_matrix()
        pose[:3, 3] = rng.uniform(-2, 2, 3)
        out.rgb.append(rgb)
        out.depth.append(mm.astype(np.float32) / 1000)
        out.pose.append(pose)
        if color == "png":
            msgs.append((stamp + 2_000_000, TOPICS.color_topic, b.compressed(stamp, rgb)))
        else:
            pixels = {"rgb8": rgb, "bgr8": rgb[..., ::-1]}.get(color, rgb)
            msgs.append((stamp + 2_000_000, TOPICS.color_topic, b.image(stamp, pixels, color)))
        jitter = int(rng.integers(-5, 6)) * 1_000_000
        if i not in drop_depth:
            d_stamp = stamp + jitter + depth_offset_ns
            if depth_encoding == "32FC1":
                pixels = out.depth[-1].copy()
                pixels[0, :2] = np.nan  # no measurement, ROS style
            else:
                pixels = mm
            msgs.append(
                (d_stamp + 1_000_000, TOPICS.depth_topic, b.image(d_stamp, pixels, depth_encoding))
            )
        p_stamp = stamp - jitter // 2 + (60_000_000 if i in late_pose else 0)
        sent = np.full((4, 4), np.nan) if i in lost_pose else pose
        if pose_kind == "pose":
            msg = b.pose_stamped(p_stamp, sent)
        elif pose_kind == "odometry":
            msg = b.odometry(p_stamp, sent)
        else:  # the body's pose in the world, chained with the static body -> optical transform
            body = sent @ np.linalg.inv(body_to_optical)
            msg = b.tf(p_stamp, "map" if i % 2 else "/map", "base_link", body)
        msgs.append((p_stamp + 40_000_000, POSE_TOPIC[pose_kind], msg))  # poses arrive late
    b.write(path, msgs, storage)
    return out


def check_frames(frames, written: Written, indices) -> None:
    assert [f.index for f in frames] == list(indices)
    for f in frames:
        np.testing.assert_array_equal(f.rgb, written.rgb[f.index])
        np.testing.assert_array_equal(
            np.round(f.depth * 1000), np.round(written.depth[f.index] * 1000)
        )
        np.testing.assert_allclose(f.pose, written.pose[f.index], atol=1e-9)
        np.testing.assert_allclose(f.K_color, written.K)
        np.testing.assert_allclose(f.K_depth, written.K)


def test_ros1_pose_stamped_reads_back_exactly(tmp_path):
    written = make_bag(tmp_path / "a.bag", 1, "pose")
    source = read_bag(tmp_path / "a.bag", BagTopics(pose_topic="/camera/pose"), size=None)
    assert len(source) == 6 and source.pose_type == "pose"
    frames = list(source)
    check_frames(frames, written, range(6))
    assert frames[0].depth[0, :5].tolist() == [0] * 5 and frames[0].depth.dtype == np.float32
    c = source.counts
    assert (c.frames, c.skipped_no_depth, c.skipped_no_pose, c.skipped_nonfinite_pose) == (
        6,
        0,
        0,
        0,
    )
    assert 0 < c.max_depth_gap_s <= 0.005 and c.max_pose_gap_s <= 0.003
    # At a working size, colour is resized and K scaled like a Scene does it.
    small = read_bag(tmp_path / "a.bag", BagTopics(pose_topic="/camera/pose"), size=(32, 24))
    f = next(iter(small))
    np.testing.assert_allclose(f.K_color, scale_intrinsics(written.K, SIZE, (32, 24)))
    assert f.rgb.shape == (24, 32, 3) and f.depth.shape == (24, 32)
    area = cv2.resize(written.rgb[0], (32, 24), interpolation=cv2.INTER_AREA)
    np.testing.assert_array_equal(f.rgb, area)
    assert np.isin(f.depth, written.depth[0]).all()  # nearest: no depth invented between surfaces


def test_ros2_odometry_bgr8_float_depth_every_second(tmp_path):
    written = make_bag(tmp_path / "b", 2, "odometry", color="bgr8", depth_encoding="32FC1")
    source = read_bag(tmp_path / "b", BagTopics(pose_topic="/odom"), size=None, every=2)
    assert source.pose_type == "odometry"
    frames = list(source)
    check_frames(frames, written, [0, 2, 4])
    assert frames[0].depth[0, :2].tolist() == [0, 0]  # NaN -> no measurement
    assert (source.counts.color_messages, source.counts.selected) == (6, 3)


def test_ros2_mcap_tf_chain_png_and_skips(tmp_path):
    written = make_bag(
        tmp_path / "c", 2, "tf", storage="mcap", color="png", drop_depth=(1,), late_pose=(3,),
        lost_pose=(4,),
    )  # fmt: skip
    source = read_bag(tmp_path / "c", BagTopics(), size=None)
    assert source.pose_type == "tf"
    check_frames(list(source), written, [0, 2, 5])
    c = source.counts
    assert (c.skipped_no_depth, c.skipped_no_pose, c.skipped_nonfinite_pose) == (1, 1, 1)
    # A tolerance over the frame period pairs the image without depth with a neighbour's depth.
    loose = read_bag(tmp_path / "c", size=None, tolerance=0.05)
    assert loose.counts.skipped_no_depth == 0
    depth_1 = next(f.depth for f in loose if f.index == 1)
    assert any(np.array_equal(depth_1, written.depth[i]) for i in (0, 2))


def test_depth_of_another_size_is_registered_to_colour(tmp_path):
    written = make_bag(tmp_path / "d.bag", 1, "pose", n=2, depth_size=(32, 24))
    topics = BagTopics(pose_topic="/camera/pose", depth_info_topic=DEPTH_INFO)
    frame = next(iter(read_bag(tmp_path / "d.bag", topics, size=None)))
    # Same centre, half the resolution: every depth pixel covers 2x2 colour pixels.
    upsampled = np.repeat(np.repeat(written.depth[0], 2, axis=0), 2, axis=1)
    np.testing.assert_array_equal(frame.depth, upsampled)
    np.testing.assert_allclose(frame.K_depth, written.K)
    with pytest.raises(InputError, match=r"depth images are 32x24 but colour images 64x48"):
        read_bag(tmp_path / "d.bag", BagTopics(pose_topic="/camera/pose"))
    with pytest.raises(InputError, match=r"camera_info describes 32x24 images"):
        read_bag(tmp_path / "d.bag", BagTopics(pose_topic="/camera/pose", info_topic=DEPTH_INFO))


def test_import_bag_writes_a_scene(tmp_path, capsys):
    written = make_bag(tmp_path / "a.bag", 1, "pose")
    out = tmp_path / "scene"
    args = [
        "import-bag",
        str(tmp_path / "a.bag"),
        "--out",
        str(out),
        "--pose-topic",
        "/camera/pose",
    ]
    assert main([*args, "--color-ext", "png", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["frames_written"] == 6 and summary["skipped_no_pose"] == 0
    scene = Scene(out, size=None)
    assert scene.frame_ids == list(range(6)) and not scene.has_gt
    check_frames(list(scene), written, range(6))
    assert scene.meta["source"]["topics"]["pose_topic"] == "/camera/pose"
    assert main(args) == 2  # refuses to write over a scene
    assert "already holds a scene" in capsys.readouterr().err
    small = ["--every", "3", "--size", "32x24"]
    assert main([*args[:2], "--out", str(tmp_path / "s2"), *args[4:], *small]) == 0
    assert "wrote 2 frames at 32x24" in capsys.readouterr().out
    assert Scene(tmp_path / "s2", size=None).color_size == (32, 24)


def test_bad_bags_are_clear_errors(tmp_path, capsys):
    assert main(["import-bag", str(tmp_path / "none.bag"), "--out", str(tmp_path / "s")]) == 2
    assert "none.bag: bag not found" in capsys.readouterr().err
    make_bag(tmp_path / "a.bag", 1, "pose", n=2)
    with pytest.raises(
        InputError, match=r"/tf not in the bag.*/camera/pose \(geometry_msgs/msg/PoseStamped\)"
    ):
        read_bag(tmp_path / "a.bag")
    with pytest.raises(
        InputError, match="/camera/color/camera_info holds sensor_msgs/msg/CameraInfo"
    ):
        read_bag(tmp_path / "a.bag", BagTopics(pose_topic=TOPICS.info_topic))
    make_bag(tmp_path / "late.bag", 1, "pose", n=3, depth_offset_ns=500_000_000)
    with pytest.raises(InputError, match="do not synchronise") as err:
        read_bag(tmp_path / "late.bag", BagTopics(pose_topic="/camera/pose"))
    gap = float(re.search(r"smallest gaps seen: depth ([\d.]+) s", str(err.value)).group(1))
    assert abs(gap - (0.5 - 2 * PERIOD / 1e9)) <= 0.0051  # last colour vs first depth, +- jitter
    make_bag(tmp_path / "lost.bag", 1, "pose", n=2, lost_pose=(0, 1))
    with pytest.raises(InputError, match=r"every pose .* holds inf or NaN"):
        read_bag(tmp_path / "lost.bag", BagTopics(pose_topic="/camera/pose"))
    make_bag(tmp_path / "yuv.bag", 1, "pose", n=2, color="yuv422")
    with pytest.raises(InputError, match="unsupported colour encoding 'yuv422'"):
        read_bag(tmp_path / "yuv.bag", BagTopics(pose_topic="/camera/pose"))
    make_bag(tmp_path / "d8", 2, "tf", n=2, depth_encoding="8UC1")
    with pytest.raises(InputError, match="unsupported depth encoding '8UC1'"):
        read_bag(tmp_path / "d8")
    make_bag(tmp_path / "tf", 2, "tf", n=2)
    with pytest.raises(InputError, match=r"no TF path from 'map' to 'nope'.*base_link"):
        read_bag(tmp_path / "tf", BagTopics(tf_child="nope"))
    (tmp_path / "folder").mkdir()
    with pytest.raises(InputError, match=r"without metadata\.yaml"):
        read_bag(tmp_path / "folder")


def test_pose_helpers():
    idx, gap = nearest(np.array([30, 10, 20]) * 10**6, np.array([0, 14, 16, 100]) * 10**6)
    assert idx.tolist() == [1, 1, 2, 0] and np.allclose(gap, [0.01, 0.004, 0.004, 0.07])
    assert np.isinf(nearest(np.array([], dtype=np.int64), np.array([5]))[1]).all()
    assert np.isnan(pose_matrices((1, 2, 3), (0, 0, 0, 0))).any()
    # The RealSense body -> optical quaternion: optical z = body x, x = -body y, y = -body z.
    R = parse_extrinsic(BODY_TO_OPTICAL)[:3, :3]
    np.testing.assert_allclose(R, [[0, 0, 1], [-1, 0, 0], [0, -1, 0]], atol=1e-12)
    with pytest.raises(InputError, match="expected 7 numbers"):
        parse_extrinsic("1 2 3")
    tree, a = (
        TransformTree(),
        pose_matrices((1, 0, 0), Rotation.random(random_state=1).as_quat())[0],
    )
    tree.add(0, "world", "cam", a, static=True)
    backwards, gap = tree.chain("cam", "world", "test").at(np.array([0, 5]))
    np.testing.assert_allclose(backwards[1], np.linalg.inv(a), atol=1e-12)
    assert gap.tolist() == [0, 0]

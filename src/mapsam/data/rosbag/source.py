"""A ROS 1 (.bag) or ROS 2 (folder with metadata.yaml) bag as a stream of mapsam Frames.

Two passes. The first reads every stamp, the camera info and the poses, and pairs each colour
image with the nearest depth image and pose; so before any image is decoded the source knows
its frames (``len``), its intrinsics, what it skips and why, and fails early on a bag that does
not synchronise. The second pass decodes only the paired images, in colour order, holding just
the few messages that arrive out of step with their partner.
"""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, NamedTuple

import cv2
import numpy as np
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.rosbag1 import ReaderError as Rosbag1Error
from rosbags.rosbag2 import ReaderError as Rosbag2Error
from rosbags.typesys import Stores, get_typestore

from mapsam.camera import (
    Size,
    check_pose,
    format_size,
    parse_extrinsic,
    scale_intrinsics,
    warp_to_intrinsics,
)
from mapsam.config import to_dict
from mapsam.data.frame import Frame
from mapsam.data.rosbag import messages as m
from mapsam.data.rosbag.options import BagSync, BagTopics
from mapsam.data.rosbag.poses import StampedPoses, TransformTree
from mapsam.data.rosbag.sync import nearest
from mapsam.data.scannet import DEFAULT_SIZE
from mapsam.errors import InputError
from mapsam.progress import progress

POSE_TYPES = {
    "pose": (m.POSE_STAMPED, m.POSE_WITH_COVARIANCE),
    "odometry": (m.ODOMETRY,),
    "tf": (m.TF_MESSAGE,),
}
ROLE_TYPES = {
    "colour": (m.IMAGE, m.COMPRESSED_IMAGE),
    "depth": (m.IMAGE,),
    "colour info": (m.CAMERA_INFO,),
    "depth info": (m.CAMERA_INFO,),
    "tf static": (m.TF_MESSAGE,),
}
ROS2_FILES = (".db3", ".mcap", ".yaml")


def bag_path(path: str | Path) -> Path:
    """The path rosbags opens: a .bag file, or a ROS 2 bag folder (also found from its files)."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: bag not found")
    if path.is_file() and path.suffix in ROS2_FILES:
        path = path.parent
    if path.is_dir() and not (path / "metadata.yaml").is_file():
        raise InputError(f"{path}: a folder without metadata.yaml, so not a ROS 2 bag")
    if path.is_file() and path.suffix != ".bag":
        raise InputError(f"{path}: not a ROS bag (expected a .bag file or a ROS 2 bag folder)")
    return path


@contextlib.contextmanager
def open_bag(path: Path) -> Iterator[AnyReader]:
    """An open rosbags reader; its errors (unreadable or corrupt bags) become InputErrors."""
    try:
        # ROS 2 bags from before message definitions were embedded need a type store.
        with AnyReader([path], default_typestore=get_typestore(Stores.LATEST)) as reader:
            yield reader
    except (AnyReaderError, Rosbag1Error, Rosbag2Error) as e:
        raise InputError(f"{path}: not a readable ROS bag ({e})") from None
    except UnicodeDecodeError:  # rosbags decodes a ROS 1 file's first line as its magic
        raise InputError(
            f"{path}: not a ROS bag (binary data where its header should be)"
        ) from None


def _size(image: np.ndarray) -> Size:
    """The first image of a stream is decoded for its size and an early encoding error."""
    return (image.shape[1], image.shape[0])


@dataclass
class BagCounts:
    """What became of the colour images: each skipped one counts under its first failing need."""

    color_messages: int = 0
    selected: int = 0
    frames: int = 0
    skipped_no_depth: int = 0
    skipped_no_pose: int = 0
    skipped_nonfinite_pose: int = 0
    max_depth_gap_s: float = 0.0
    max_pose_gap_s: float = 0.0


class PlannedFrame(NamedTuple):
    color: int
    depth: int
    pose: np.ndarray
    color_stamp: int
    depth_stamp: int


class BagSource:
    """Frames of a bag at one working ``size`` (None keeps the colour size), like a Scene.

    Colour is area-resized and depth resampled into the colour camera, so ``K_depth ==
    K_color`` and pixels line up; ``Frame.index`` is the colour image's position on its topic.
    Colour and depth cameras are assumed to share their optical centre (registered depth, as
    for ScanNet), and images to be rectified (distortion is ignored, with a warning).
    """

    # Found while indexing: the pose reading used, native image sizes and intrinsics.
    pose_type: str
    color_size: Size
    depth_size: Size
    K_color_native: np.ndarray
    K_depth_native: np.ndarray

    def __init__(
        self,
        path: str | Path,
        topics: BagTopics | None = None,
        size: Size | None = DEFAULT_SIZE,
        sync: BagSync | None = None,
    ) -> None:
        self.path = bag_path(path)
        self.topics = topics or BagTopics()
        self.sync = sync or BagSync()
        self.size = size
        extrinsic = parse_extrinsic(self.topics.camera_extrinsic)
        self.extrinsic = np.eye(4) if extrinsic is None else extrinsic
        self.counts = BagCounts()
        self.warnings: list[str] = []
        self._plan = self._index()

    @property
    def name(self) -> str:
        return self.path.stem if self.path.suffix == ".bag" else self.path.name

    @property
    def working_size(self) -> Size:
        return self.size or self.color_size

    @functools.cached_property
    def K_color(self) -> np.ndarray:
        """Colour intrinsics at the working size (depth is registered to them)."""
        return scale_intrinsics(self.K_color_native, self.color_size, self.working_size)

    def __len__(self) -> int:
        return len(self._plan)

    def __repr__(self) -> str:
        return f"BagSource({str(self.path)!r}, frames={len(self)})"

    def summary(self) -> dict[str, Any]:
        """Settings, sizes and counts, JSON-ready (the import record and the CLI summary)."""
        return {
            "bag": str(self.path),
            "topics": to_dict(self.topics),
            "pose_type": self.pose_type,
            "sync": to_dict(self.sync),
            "color_size": format_size(self.color_size),
            "depth_size": format_size(self.depth_size),
            "working_size": format_size(self.working_size),
            **asdict(self.counts),
            "warnings": self.warnings,
        }

    # -- first pass: stamps, intrinsics, poses -> the plan --------------------------------
    def _roles(self, reader: AnyReader) -> dict[str, list[str]]:
        """topic -> roles it plays, after checking that each exists with a usable type."""
        t = self.topics
        wanted = {
            "colour": t.color_topic,
            "depth": t.depth_topic,
            "colour info": t.info_topic,
            "pose": t.pose_topic,
        }
        if t.depth_info_topic:
            wanted["depth info"] = t.depth_info_topic
        have = reader.topics
        missing = sorted({topic for topic in wanted.values() if topic not in have})
        if missing:
            listing = ", ".join(f"{n} ({i.msgtype})" for n, i in sorted(have.items())) or "none"
            raise InputError(
                f"{self.path}: topic(s) {', '.join(missing)} not in the bag; "
                f"its topics are: {listing}"
            )
        msgtype = have[t.pose_topic].msgtype
        if t.pose_type == "auto":
            found = [k for k, types in POSE_TYPES.items() if msgtype in types]
            self.pose_type = found[0] if found else "pose"
        else:
            self.pose_type = t.pose_type
        if self.pose_type == "tf" and t.tf_static_topic in have:
            wanted["tf static"] = t.tf_static_topic
        roles: dict[str, list[str]] = {}
        for role, topic in wanted.items():
            expected = POSE_TYPES[self.pose_type] if role == "pose" else ROLE_TYPES[role]
            if have[topic].msgtype not in expected:
                raise InputError(
                    f"{self.path}: topic {topic} holds {have[topic].msgtype}, but the {role} "
                    f"needs {' or '.join(expected)}"
                )
            if have[topic].msgcount == 0 and role != "tf static":
                raise InputError(f"{self.path}: topic {topic} ({role}) holds no messages")
            roles.setdefault(topic, []).append(role)
        return roles

    def _index(self) -> list[PlannedFrame]:
        t, by_bag_time = self.topics, self.sync.stamps == "bag"
        stamps: dict[str, list[int]] = {"colour": [], "depth": []}
        info: dict[str, tuple[np.ndarray, Size, bool]] = {}
        track, tree = StampedPoses(), TransformTree()
        with open_bag(self.path) as reader:
            roles = self._roles(reader)
            connections = [c for c in reader.connections if c.topic in roles]
            total = sum(reader.topics[topic].msgcount for topic in roles)
            for con, bag_time, raw in progress(
                reader.messages(connections), "indexing bag", total=total, unit="msg"
            ):
                msg = reader.deserialize(raw, con.msgtype)
                for role in roles[con.topic]:
                    what = f"{self.path}: {con.topic}"
                    if role in ("colour", "depth"):
                        stamps[role].append(bag_time if by_bag_time else m.stamp_ns(msg.header))
                        if len(stamps[role]) == 1 and role == "colour":
                            self.color_size = _size(m.decode_color(msg, con.msgtype, what))
                        elif len(stamps[role]) == 1:
                            self.depth_size = _size(m.decode_depth(msg, con.msgtype, what))
                    elif role in ("colour info", "depth info"):
                        if role not in info:
                            info[role] = m.camera_info(msg, what)
                    elif self.pose_type == "tf":
                        for stamp, parent, child, pose in m.tf_transforms(msg):
                            stamp = bag_time if by_bag_time else stamp
                            tree.add(stamp, parent, child, pose, static=role == "tf static")
                    else:
                        stamp, pose = m.stamped_pose(msg, con.msgtype)
                        track.add(bag_time if by_bag_time else stamp, pose)
        self._set_intrinsics(info)
        poses = (
            tree.chain(t.tf_parent, t.tf_child, str(self.path)) if self.pose_type == "tf" else track
        )
        return self._match(np.asarray(stamps["colour"]), np.asarray(stamps["depth"]), poses)

    def _set_intrinsics(self, info: dict[str, tuple[np.ndarray, Size, bool]]) -> None:
        t = self.topics
        self.K_color_native = self._info_for("colour info", t.info_topic, t.color_topic, info)
        if t.depth_info_topic:
            K = self._info_for("depth info", t.depth_info_topic, t.depth_topic, info)
        elif self.depth_size == self.color_size:
            K = self.K_color_native
        else:
            raise InputError(
                f"{self.path}: depth images are {format_size(self.depth_size)} but colour "
                f"images {format_size(self.color_size)}; give the depth camera's CameraInfo "
                "(--depth-info-topic) so that depth can be registered to colour"
            )
        self.K_depth_native = K
        if any(distorted for _, _, distorted in info.values()):
            self.warnings.append(
                "camera info has non-zero distortion; mapsam treats images as rectified "
                "(prefer the image_rect topics)"
            )

    def _info_for(self, role: str, info_topic: str, image_topic: str, info: dict) -> np.ndarray:
        K, (w, h), _ = info[role]
        size = self.color_size if role == "colour info" else self.depth_size
        if (w, h) != (0, 0) and (w, h) != size:
            raise InputError(
                f"{self.path}: {info_topic} describes {w}x{h} images, but {image_topic} holds "
                f"{format_size(size)} images"
            )
        return K

    def _match(self, color: np.ndarray, depth: np.ndarray, poses: Any) -> list[PlannedFrame]:
        """Nearest depth and pose for every selected colour image, within the tolerance."""
        tol, c = self.sync.tolerance, self.counts
        selected = np.arange(0, len(color), self.sync.every)
        queries = color[selected]
        depth_index, depth_gap = nearest(depth, queries)
        pose, pose_gap = poses.at(queries)
        pose = pose @ self.extrinsic
        has_depth = depth_gap <= tol
        has_pose = has_depth & (pose_gap <= tol)
        ok = has_pose & np.isfinite(pose).all(axis=(1, 2))
        c.color_messages, c.selected, c.frames = len(color), len(selected), int(ok.sum())
        c.skipped_no_depth = int((~has_depth).sum())
        c.skipped_no_pose = int((has_depth & ~has_pose).sum())
        c.skipped_nonfinite_pose = int((has_pose & ~ok).sum())
        if not ok.any():
            if has_pose.any():
                problem = "every pose matched to a colour image holds inf or NaN"
            else:
                problem = (
                    f"no colour image on {self.topics.color_topic} has both a depth image and a "
                    f"pose within {tol:g} s (smallest gaps seen: depth {depth_gap.min():.4g} s, "
                    f"pose {pose_gap.min():.4g} s); a larger --tolerance, or --stamps bag "
                    "when header stamps are unset, may help"
                )
            raise InputError(f"{self.path}: streams do not synchronise: {problem}")
        c.max_depth_gap_s = float(depth_gap[ok].max())
        c.max_pose_gap_s = float(pose_gap[ok].max())
        return [
            PlannedFrame(
                int(i),
                int(d),
                check_pose(p, f"{self.path}: pose of colour image {i}"),
                int(color[i]),
                int(depth[d]),
            )
            for i, d, p in zip(selected[ok], depth_index[ok], pose[ok], strict=True)
        ]

    # -- second pass: decode the planned images -------------------------------------------
    def __iter__(self) -> Iterator[Frame]:
        plan = self._plan
        wanted_color = {f.color for f in plan}
        last_use = {f.depth: i for i, f in enumerate(plan)}
        held: dict[str, dict[int, tuple[Any, str, int]]] = {"colour": {}, "depth": {}}
        count = {"colour": 0, "depth": 0}
        role_of = {self.topics.color_topic: "colour", self.topics.depth_topic: "depth"}
        nxt = 0
        with open_bag(self.path) as reader:
            connections = [c for c in reader.connections if c.topic in role_of]
            for con, bag_time, raw in reader.messages(connections):
                role = role_of[con.topic]
                ordinal = count[role]
                count[role] += 1
                if ordinal in (wanted_color if role == "colour" else last_use):
                    msg = reader.deserialize(raw, con.msgtype)
                    held[role][ordinal] = (msg, con.msgtype, bag_time)
                while (
                    nxt < len(plan)
                    and plan[nxt].color in held["colour"]
                    and (plan[nxt].depth in held["depth"])
                ):
                    f = plan[nxt]
                    yield self._frame(f, held["colour"].pop(f.color), held["depth"][f.depth])
                    if last_use[f.depth] == nxt:
                        del held["depth"][f.depth]
                    nxt += 1
        if nxt < len(plan):
            raise InputError(f"{self.path}: bag ended before colour image {plan[nxt].color}")

    def _stamp(self, msg: Any, bag_time: int) -> int:
        return bag_time if self.sync.stamps == "bag" else m.stamp_ns(msg.header)

    def _frame(self, f: PlannedFrame, color: tuple, depth: tuple) -> Frame:
        (cmsg, ctype, ctime), (dmsg, dtype, dtime) = color, depth
        if (self._stamp(cmsg, ctime), self._stamp(dmsg, dtime)) != (f.color_stamp, f.depth_stamp):
            raise InputError(f"{self.path}: messages read back in another order than indexed")
        t = self.topics
        rgb = m.decode_color(cmsg, ctype, f"{self.path}: {t.color_topic} message {f.color}")
        raw_depth = m.decode_depth(dmsg, dtype, f"{self.path}: {t.depth_topic} message {f.depth}")
        for image, size, topic in (
            (rgb, self.color_size, t.color_topic),
            (raw_depth, self.depth_size, t.depth_topic),
        ):
            if (image.shape[1], image.shape[0]) != size:
                raise InputError(
                    f"{self.path}: an image on {topic} is {image.shape[1]}x{image.shape[0]}, "
                    f"but the first one is {format_size(size)}"
                )
        if self.working_size != self.color_size:
            rgb = cv2.resize(rgb, self.working_size, interpolation=cv2.INTER_AREA)
        depth = warp_to_intrinsics(
            raw_depth, self.K_depth_native, self.K_color, self.working_size, nearest=True
        )
        return Frame(f.color, rgb, depth, f.pose, self.K_color.copy(), self.K_color.copy())


def read_bag(
    path: str | Path,
    topics: BagTopics | None = None,
    size: Size | None = DEFAULT_SIZE,
    tolerance: float = BagSync.tolerance,
    every: int = BagSync.every,
    stamps: str = BagSync.stamps,
) -> BagSource:
    """Open a bag as an iterable of Frames (see :class:`BagSource`); errors come at once."""
    return BagSource(path, topics, size, BagSync(tolerance, every, stamps))

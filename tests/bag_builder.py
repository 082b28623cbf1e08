"""Writes ROS 1 / ROS 2 bags with rosbags itself, for the tests that read bags through mapsam."""

from __future__ import annotations

import inspect
from pathlib import Path

import cv2
import numpy as np
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_typestore
from scipy.spatial.transform import Rotation

from mapsam.data import Scene
from mapsam.data.rosbag import BagTopics

T0 = 1_700_000_000 * 10**9


class BagBuilder:
    """Builds ROS messages of one ROS version and writes them with rosbags' writers."""

    def __init__(self, ros: int) -> None:
        self.ros = ros
        self.ts = get_typestore(Stores.ROS1_NOETIC if ros == 1 else Stores.ROS2_HUMBLE)
        self.T = self.ts.types
        self.serialize = self.ts.serialize_ros1 if ros == 1 else self.ts.serialize_cdr

    def header(self, stamp: int, frame: str):
        extra = (
            {"seq": 0}
            if "seq" in inspect.signature(self.T["std_msgs/msg/Header"]).parameters
            else {}
        )
        time = self.T["builtin_interfaces/msg/Time"](sec=stamp // 10**9, nanosec=stamp % 10**9)
        return self.T["std_msgs/msg/Header"](stamp=time, frame_id=frame, **extra)

    def image(self, stamp: int, pixels: np.ndarray, encoding: str):
        h, w = pixels.shape[:2]
        data = np.ascontiguousarray(pixels).view(np.uint8).reshape(-1)
        return self.T["sensor_msgs/msg/Image"](
            header=self.header(stamp, "cam"), height=h, width=w, encoding=encoding,
            is_bigendian=0, step=data.size // h, data=data,
        )  # fmt: skip

    def compressed(self, stamp: int, rgb: np.ndarray):
        _, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        return self.T["sensor_msgs/msg/CompressedImage"](
            header=self.header(stamp, "cam"), format="png", data=buf.reshape(-1)
        )

    def info(self, stamp: int, K: np.ndarray, size: tuple[int, int]):
        names = ("D", "K", "R", "P") if self.ros == 1 else ("d", "k", "r", "p")
        P = np.hstack([K, np.zeros((3, 1))])
        arrays = (np.zeros(5), K.reshape(-1), np.eye(3).reshape(-1), P.reshape(-1))
        roi = self.T["sensor_msgs/msg/RegionOfInterest"](
            x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
        )
        return self.T["sensor_msgs/msg/CameraInfo"](
            header=self.header(stamp, "cam"), height=size[1], width=size[0],
            distortion_model="plumb_bob", **dict(zip(names, arrays, strict=True)),
            binning_x=0, binning_y=0, roi=roi,
        )  # fmt: skip

    def _pose(self, pose: np.ndarray):
        q = Rotation.from_matrix(pose[:3, :3]).as_quat() if np.isfinite(pose).all() else [0] * 4
        point = self.T["geometry_msgs/msg/Point"](x=pose[0, 3], y=pose[1, 3], z=pose[2, 3])
        quat = self.T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3])
        return self.T["geometry_msgs/msg/Pose"](position=point, orientation=quat)

    def pose_stamped(self, stamp: int, pose: np.ndarray):
        return self.T["geometry_msgs/msg/PoseStamped"](
            header=self.header(stamp, "map"), pose=self._pose(pose)
        )

    def odometry(self, stamp: int, pose: np.ndarray):
        T = self.T
        zero = T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
        twist = T["geometry_msgs/msg/Twist"](linear=zero, angular=zero)
        cov = np.zeros(36)
        return T["nav_msgs/msg/Odometry"](
            header=self.header(stamp, "odom"), child_frame_id="camera",
            pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=self._pose(pose), covariance=cov),
            twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=cov),
        )  # fmt: skip

    def tf(self, stamp: int, parent: str, child: str, pose: np.ndarray):
        T, p = self.T, self._pose(pose)
        v = T["geometry_msgs/msg/Vector3"](x=p.position.x, y=p.position.y, z=p.position.z)
        transform = T["geometry_msgs/msg/TransformStamped"](
            header=self.header(stamp, parent), child_frame_id=child,
            transform=T["geometry_msgs/msg/Transform"](translation=v, rotation=p.orientation),
        )  # fmt: skip
        return T["tf2_msgs/msg/TFMessage"](transforms=[transform])

    def write(self, path: Path, messages: list, storage: str = "sqlite3") -> None:
        """messages: (bag time ns, topic, message); written in bag-time order."""
        if self.ros == 1:
            writer = Writer1(path)
        else:
            plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
            writer = Writer2(path, version=9, storage_plugin=plugin)
        with writer:
            connections = {}
            for bag_time, topic, msg in sorted(messages, key=lambda x: x[0]):
                if topic not in connections:
                    connections[topic] = writer.add_connection(
                        topic, msg.__msgtype__, typestore=self.ts
                    )
                writer.write(connections[topic], bag_time, self.serialize(msg, msg.__msgtype__))


def scene_to_bag(scene: Scene, path: Path, ros: int = 2, period_ns: int = 33_000_000) -> BagTopics:
    """A scene's frames as a bag (rgb8 colour, 16UC1 depth in mm, camera info, PoseStamped on
    /camera/pose); returns the topics to read it with."""
    topics = BagTopics(pose_topic="/camera/pose")
    b = BagBuilder(ros)
    msgs = [(T0 - 10**6, topics.info_topic, b.info(T0, scene.K_color, scene.working_size))]
    for k, frame in enumerate(scene):
        stamp = T0 + k * period_ns
        mm = np.round(frame.depth * 1000).astype(np.uint16)
        msgs += [
            (stamp, topics.color_topic, b.image(stamp, frame.rgb, "rgb8")),
            (stamp, topics.depth_topic, b.image(stamp, mm, "16UC1")),
            (stamp, topics.pose_topic, b.pose_stamped(stamp, frame.pose)),
        ]
    b.write(path, msgs)
    return topics

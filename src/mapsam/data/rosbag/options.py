"""What to read from a ROS bag and how to pair its streams (CLI flags come from these fields)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from mapsam.config import option
from mapsam.errors import InputError

PoseType = Literal["auto", "pose", "odometry", "tf"]
StampSource = Literal["header", "bag"]


@dataclass
class BagTopics:
    """Topic names and pose frames; the defaults are a RealSense driver's names.

    The pose must be that of the camera's optical frame (x right, y down, z forward: the OpenCV
    axes mapsam uses) in the world; a pose of another body frame needs ``camera_extrinsic``.
    """

    color_topic: str = option(
        "/camera/color/image_raw", "colour images (sensor_msgs/Image or CompressedImage)"
    )
    depth_topic: str = option(
        "/camera/aligned_depth_to_color/image_raw",
        "depth images (sensor_msgs/Image, 16UC1 millimetres or 32FC1 metres)",
    )
    info_topic: str = option("/camera/color/camera_info", "colour sensor_msgs/CameraInfo")
    depth_info_topic: str = option(
        "", "depth sensor_msgs/CameraInfo (empty: depth is registered to colour, same size)"
    )
    pose_topic: str = option(
        "/tf", "camera pose: PoseStamped, PoseWithCovarianceStamped, Odometry or TF (/tf)"
    )
    pose_type: PoseType = option("auto", "how to read the pose topic (auto: by message type)")
    tf_parent: str = option("map", "TF: world frame the pose is expressed in")
    tf_child: str = option("camera_color_optical_frame", "TF: the camera's optical frame")
    tf_static_topic: str = option("/tf_static", "TF: static transforms chained with /tf")
    camera_extrinsic: str = option(
        "",
        "pose of the optical frame in the pose's frame, 'x y z qx qy qz qw' or 16 numbers "
        "(a row-major 4x4); e.g. '0 0 0 -0.5 0.5 -0.5 0.5' turns a ROS body frame "
        "(x forward, z up) into its optical frame (empty: the pose is the optical frame's)",
    )


@dataclass
class BagSync:
    """How colour, depth and pose are paired in time."""

    tolerance: float = option(
        0.02, "seconds a depth image or pose may lie from its colour image's stamp"
    )
    every: int = option(1, "take every k-th colour image")
    stamps: StampSource = option(
        "header", "pair by message header stamps, or by the bag's receive times"
    )

    def __post_init__(self) -> None:
        if not self.tolerance >= 0:
            raise InputError(f"tolerance must be >= 0 seconds, got {self.tolerance}")
        if self.every < 1:
            raise InputError(f"every must be >= 1, got {self.every}")

"""Turning deserialised ROS messages into mapsam's arrays (RGB uint8, depth metres, K, poses).

Works on messages of either ROS version: field names that differ (CameraInfo's ``K`` / ``k``)
are looked up both ways.
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from mapsam.camera import Size, check_intrinsics, pose_matrices
from mapsam.data.scannet import DEPTH_SHIFT
from mapsam.errors import InputError

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
POSE_WITH_COVARIANCE = "geometry_msgs/msg/PoseWithCovarianceStamped"
ODOMETRY = "nav_msgs/msg/Odometry"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"

COLOR_ENCODINGS = {
    "rgb8": (3, None),
    "bgr8": (3, cv2.COLOR_BGR2RGB),
    "rgba8": (4, cv2.COLOR_RGBA2RGB),
    "bgra8": (4, cv2.COLOR_BGRA2RGB),
    "mono8": (1, cv2.COLOR_GRAY2RGB),
}
"""Raw colour encoding -> (channels, OpenCV conversion to RGB)."""
DEPTH_ENCODINGS = ("16UC1", "mono16", "32FC1")
"""16-bit depth is millimetres (the ROS convention), 32-bit float is metres."""
COMPRESSED_FORMATS = ("jpeg", "jpg", "png")


def stamp_ns(header: Any) -> int:
    """A header's stamp in integer nanoseconds (exact, unlike float seconds)."""
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def frame_name(frame_id: str) -> str:
    """TF frame ids without the leading '/' that ROS 1 tolerated."""
    return frame_id.lstrip("/")


def _pixels(msg: Any, dtype: np.dtype, channels: int, what: str) -> np.ndarray:
    """The HxWxC (or HxW) array of a raw sensor_msgs/Image, honouring row padding and endianness."""
    dtype = np.dtype(dtype).newbyteorder(">" if msg.is_bigendian else "<")
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    row = w * channels * dtype.itemsize
    data = np.asarray(msg.data, dtype=np.uint8)
    if h * w == 0 or step < row or data.size < h * step:
        raise InputError(
            f"{what}: image data ({data.size} bytes, step {step}) does not hold {w}x{h} "
            f"pixels of {channels}x{dtype.itemsize} bytes"
        )
    rows = data[: h * step].reshape(h, step)[:, :row]
    pixels = np.ascontiguousarray(rows).view(dtype).astype(dtype.newbyteorder("="))
    return pixels.reshape(h, w, channels) if channels > 1 else pixels.reshape(h, w)


def decode_color(msg: Any, msgtype: str, what: str) -> np.ndarray:
    """sensor_msgs/Image (rgb8, bgr8, rgba8, bgra8, mono8) or CompressedImage (jpeg, png) -> RGB."""
    if msgtype == COMPRESSED_IMAGE:
        fmt = msg.format.lower()
        if "compresseddepth" in fmt or not any(f in fmt for f in COMPRESSED_FORMATS):
            raise InputError(
                f"{what}: unsupported compressed colour format {msg.format!r} "
                f"(supported: {', '.join(COMPRESSED_FORMATS)})"
            )
        bgr = cv2.imdecode(np.asarray(msg.data, dtype=np.uint8), cv2.IMREAD_COLOR)
        if bgr is None:
            raise InputError(f"{what}: compressed image ({msg.format}) does not decode")
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    if msg.encoding not in COLOR_ENCODINGS:
        raise InputError(
            f"{what}: unsupported colour encoding {msg.encoding!r} "
            f"(supported: {', '.join(COLOR_ENCODINGS)}, or a jpeg/png CompressedImage)"
        )
    channels, conversion = COLOR_ENCODINGS[msg.encoding]
    pixels = _pixels(msg, np.uint8, channels, what)
    return pixels if conversion is None else cv2.cvtColor(pixels, conversion)


def decode_depth(msg: Any, msgtype: str, what: str) -> np.ndarray:
    """sensor_msgs/Image 16UC1 / mono16 (mm) or 32FC1 (m) -> float32 metres, 0 = none."""
    encoding = getattr(msg, "encoding", None) if msgtype == IMAGE else None
    if encoding not in DEPTH_ENCODINGS:
        found = repr(encoding) if encoding is not None else f"a {msgtype}"
        raise InputError(
            f"{what}: unsupported depth encoding {found} "
            f"(supported: raw sensor_msgs/Image {', '.join(DEPTH_ENCODINGS)})"
        )
    if encoding == "32FC1":
        depth = _pixels(msg, np.float32, 1, what)
        return np.where(np.isfinite(depth) & (depth > 0), depth, 0).astype(np.float32)
    return _pixels(msg, np.uint16, 1, what).astype(np.float32) / np.float32(DEPTH_SHIFT)


def image_size(msg: Any, msgtype: str, what: str) -> Size:
    """(width, height) of an image message (a compressed one is decoded to find out)."""
    if msgtype == COMPRESSED_IMAGE:
        rgb = decode_color(msg, msgtype, what)
        return (rgb.shape[1], rgb.shape[0])
    return (int(msg.width), int(msg.height))


def camera_info(msg: Any, what: str) -> tuple[np.ndarray, Size, bool]:
    """CameraInfo -> (K 3x3, (width, height) or (0, 0) when unset, has non-zero distortion)."""
    k = msg.k if hasattr(msg, "k") else msg.K
    d = msg.d if hasattr(msg, "d") else msg.D
    K = check_intrinsics(np.asarray(k, dtype=np.float64).reshape(3, 3), what)
    distorted = bool(np.any(np.asarray(d, dtype=np.float64) != 0))
    return K, (int(msg.width), int(msg.height)), distorted


def _pose(pose: Any) -> np.ndarray:
    p, q = pose.position, pose.orientation
    return pose_matrices((p.x, p.y, p.z), (q.x, q.y, q.z, q.w))[0]


def stamped_pose(msg: Any, msgtype: str) -> tuple[int, np.ndarray]:
    """PoseStamped, PoseWithCovarianceStamped or Odometry -> (header stamp ns, 4x4)."""
    pose = msg.pose if msgtype == POSE_STAMPED else msg.pose.pose
    return stamp_ns(msg.header), _pose(pose)


def tf_transforms(msg: Any) -> list[tuple[int, str, str, np.ndarray]]:
    """TFMessage -> [(stamp ns, parent frame, child frame, 4x4 child-to-parent)]."""
    out = []
    for t in msg.transforms:
        tr, q = t.transform.translation, t.transform.rotation
        pose = pose_matrices((tr.x, tr.y, tr.z), (q.x, q.y, q.z, q.w))[0]
        parent, child = frame_name(t.header.frame_id), frame_name(t.child_frame_id)
        out.append((stamp_ns(t.header), parent, child, pose))
    return out

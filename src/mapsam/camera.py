"""Camera geometry: the one place that knows poses, intrinsics and pixel conventions.

Conventions: a pose is a 4x4 camera-to-world matrix with OpenCV camera axes (x right,
y down, z forward); K is 3x3; pixel (u, v) = column, row, with integer coordinates at pixel
centres; sizes are ``(width, height)``; depth is float32 metres with 0 = no measurement.
Every function accepts numpy arrays or torch tensors (with any leading batch dimensions) and
returns the same kind.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import cv2
import numpy as np

from mapsam.errors import InputError

if TYPE_CHECKING:
    import torch

Array = TypeVar("Array", np.ndarray, "torch.Tensor")
Size = tuple[int, int]
"""Image size as (width, height), the way people write it: 320x240."""

RIGID_TOLERANCE = 1e-3
"""How far R^T R may stray from identity (max abs entry) before a pose counts as not rigid."""


def parse_size(text: str | Size) -> Size:
    """'320x240' -> (320, 240); tuples pass through after checking."""
    if isinstance(text, str):
        m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
        if not m:
            raise InputError(f"size {text!r}: expected WIDTHxHEIGHT, e.g. 320x240")
        size = (int(m.group(1)), int(m.group(2)))
    else:
        size = (int(text[0]), int(text[1]))
    if size[0] <= 0 or size[1] <= 0:
        raise InputError(f"size {size[0]}x{size[1]}: width and height must be positive")
    return size


def format_size(size: Size) -> str:
    return f"{size[0]}x{size[1]}"


ASPECT_TOLERANCE = 0.01
"""Two sizes show the same view when their aspect ratios differ by at most this share."""


def check_same_aspect(a: Size, b: Size, what: str) -> None:
    """InputError unless ``a`` and ``b`` are one picture at two scales."""
    ra, rb = a[0] / a[1], b[0] / b[1]
    if abs(ra - rb) > ASPECT_TOLERANCE * rb:
        raise InputError(
            f"{what}: sizes {format_size(a)} and {format_size(b)} differ in aspect ratio "
            "(they must show the same view, at most at a different scale)"
        )


def _is_tensor(x: Any) -> bool:
    """True for a torch tensor; torch is not imported for it (a tensor exists only once torch
    is loaded), so that numpy-only callers such as the CLI start fast."""
    torch = sys.modules.get("torch")
    return torch is not None and isinstance(x, torch.Tensor)


def is_finite_pose(pose: np.ndarray | torch.Tensor) -> bool:
    """False for the -inf / NaN poses ScanNet uses to mark frames without tracking."""
    if _is_tensor(pose):
        return bool(pose.isfinite().all())
    return bool(np.isfinite(pose).all())


def check_pose(pose: np.ndarray, what: str = "pose") -> np.ndarray:
    """Return ``pose`` as float64 4x4 after checking it is a finite rigid transform.

    Non-finite poses are not errors in a scene (frames are skipped); callers that hold one
    here have a bug, so it raises like any other bad pose.
    """
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (4, 4):
        raise InputError(f"{what}: expected a 4x4 matrix, got shape {pose.shape}")
    if not is_finite_pose(pose):
        raise InputError(f"{what}: pose holds inf or NaN")
    rot = pose[:3, :3]
    err = np.abs(rot.T @ rot - np.eye(3)).max()
    if err > RIGID_TOLERANCE:
        raise InputError(f"{what}: rotation is not orthonormal (|R^T R - I| = {err:.2e})")
    det = np.linalg.det(rot)
    if det < 0:
        raise InputError(
            f"{what}: rotation is a reflection (determinant {det:.3g}, a rotation has +1): a "
            "mirrored pose, as from a left-handed frame convention"
        )
    if np.abs(pose[3] - (0, 0, 0, 1)).max() > RIGID_TOLERANCE:
        raise InputError(f"{what}: last row must be 0 0 0 1, got {pose[3].tolist()}")
    return pose


def pose_matrices(translation: np.ndarray, quaternion: np.ndarray) -> np.ndarray:
    """(N, 3) translations and (N, 4) quaternions (x, y, z, w, as ROS and TUM order them) ->
    (N, 4, 4).

    Quaternions are normalised; a zero or non-finite one gives a NaN pose, so that the frame is
    skipped as untracked instead of failing the whole recording.
    """
    from scipy.spatial.transform import Rotation  # 0.2 s: only for callers that read quaternions

    translation = np.asarray(translation, dtype=np.float64).reshape(-1, 3)
    quaternion = np.asarray(quaternion, dtype=np.float64).reshape(-1, 4)
    poses = np.full((len(translation), 4, 4), np.nan)
    poses[:, 3] = (0, 0, 0, 1)
    norm = np.linalg.norm(quaternion, axis=1)
    ok = np.isfinite(norm) & (norm > 1e-9)
    if ok.any():
        poses[ok, :3, :3] = Rotation.from_quat(quaternion[ok]).as_matrix()
    poses[:, :3, 3] = np.where(ok[:, None], translation, np.nan)
    return poses


def parse_extrinsic(text: str, what: str = "camera extrinsic") -> np.ndarray | None:
    """A fixed transform as a user writes it (a rig's depth-to-colour, a body-to-optical
    frame): ``x y z qx qy qz qw``, 16 numbers (a row-major 4x4) or a file of 4x4 numbers ->
    checked 4x4; empty -> None. ``what`` names the option in a file's errors."""
    if not text.strip():
        return None
    if Path(text).is_file():
        values = np.array(Path(text).read_text().split(), dtype=np.float64)
        if values.size != 16:
            raise InputError(f"{text}: {what} must hold 4x4 numbers, found {values.size}")
        return check_pose(values.reshape(4, 4), f"{text}: {what}")
    try:
        values = np.array(text.replace(",", " ").split(), dtype=np.float64)
    except ValueError:
        raise InputError(f"camera extrinsic {text!r}: not a list of numbers") from None
    if values.size == 7:
        pose = pose_matrices(values[:3], values[3:])[0]
    elif values.size == 16:
        pose = values.reshape(4, 4)
    else:
        raise InputError(
            f"camera extrinsic {text!r}: expected 7 numbers (x y z qx qy qz qw) or 16 (a 4x4), "
            f"got {values.size}"
        )
    return check_pose(pose, f"camera extrinsic {text!r}")


def check_intrinsics(K: np.ndarray, what: str = "intrinsics") -> np.ndarray:
    """Return ``K`` as float64 3x3 after checking it is a finite pinhole matrix."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape == (4, 4):
        K = K[:3, :3]
    if K.shape != (3, 3):
        raise InputError(f"{what}: expected a 3x3 (or 4x4) matrix, got shape {K.shape}")
    if not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError(f"{what}: focal lengths must be finite and positive, got {K.tolist()}")
    return K


def check_intrinsics_fit(K: np.ndarray, size: Size, what: str) -> np.ndarray:
    """``K`` unless it was made for images of another size: its principal point must lie in the
    middle half of a ``size`` image (a K for twice or half the size puts it near a corner or
    outside, and would warp every pixel to the wrong ray)."""
    w, h = size
    cx, cy = K[0, 2], K[1, 2]
    if abs(cx - (w - 1) / 2) > w / 4 or abs(cy - (h - 1) / 2) > h / 4:
        raise InputError(
            f"{what}: principal point ({cx:g}, {cy:g}) is far from the centre of the {w}x{h} "
            "images it describes: the intrinsics are for images of another size"
        )
    return K


def scale_intrinsics(K: Array, from_size: Size, to_size: Size) -> Array:
    """Intrinsics of an image resized from ``from_size`` to ``to_size`` (both (w, h)).

    Pixel centres sit at integer coordinates, so a resize by s maps u to (u + 0.5) s - 0.5;
    this is what area and bilinear resampling (align_corners=False) do to the image.
    """
    sx, sy = to_size[0] / from_size[0], to_size[1] / from_size[1]
    S = np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1]])
    if _is_tensor(K):
        return K.new_tensor(S) @ K
    return S @ np.asarray(K, dtype=np.float64)


def invert_pose(pose: Array) -> Array:
    """Inverse of rigid transforms (..., 4, 4) without a general matrix inverse."""
    rot, t = pose[..., :3, :3], pose[..., :3, 3:]
    rot_t = rot.transpose(-1, -2) if _is_tensor(pose) else np.swapaxes(rot, -1, -2)
    out = pose * 0
    out[..., :3, :3] = rot_t
    out[..., :3, 3:] = -(rot_t @ t)
    out[..., 3, 3] = 1
    return out


def transform_points(points: Array, pose: Array) -> Array:
    """Apply 4x4 transforms (..., 4, 4) to points (..., N, 3)."""
    return points @ pose[..., :3, :3].swapaxes(-1, -2) + pose[..., None, :3, 3]


def pixel_grid(width: int, height: int, like: Array) -> tuple[Array, Array]:
    """(u, v) coordinates of every pixel, each (height, width), of the same kind as ``like``."""
    if _is_tensor(like):
        import torch

        v, u = torch.meshgrid(
            torch.arange(height, dtype=like.dtype, device=like.device),
            torch.arange(width, dtype=like.dtype, device=like.device),
            indexing="ij",
        )
        return u, v
    v, u = np.mgrid[0:height, 0:width].astype(like.dtype)
    return u, v


def _stack_like(x: Any) -> Any:
    return sys.modules["torch"].stack if _is_tensor(x) else np.stack


def pixel_rays(K: Array, size: Size, like: Array) -> Array:
    """Ray direction (..., H, W, 3) through every pixel centre in the camera frame, with z = 1
    (so a point at depth d along the ray is ``d * ray``); the kind and dtype of ``like``."""
    w, h = size
    u, v = pixel_grid(w, h, like)
    K = K[..., None, None, :, :]
    x = (u - K[..., 0, 2]) / K[..., 0, 0]
    y = (v - K[..., 1, 2]) / K[..., 1, 1]
    ones = sys.modules["torch"].ones_like(x) if _is_tensor(x) else np.ones_like(x)
    return _stack_like(like)([x, y, ones], -1)


def backproject(depth: Array, K: Array, pose: Array | None = None) -> Array:
    """Depth (..., H, W) -> 3-D points (..., H, W, 3) in the camera frame, or world if ``pose``.

    Pixels with depth 0 give the camera centre; mask them with ``depth > 0``.
    """
    h, w = depth.shape[-2:]
    points = pixel_rays(K, (w, h), depth) * depth[..., None]
    if pose is None:
        return points
    flat = points.reshape(*points.shape[:-3], h * w, 3)
    return transform_points(flat, pose).reshape(points.shape)


def project(points: Array, K: Array, pose: Array | None = None) -> tuple[Array, Array]:
    """World (or camera, if ``pose`` is None) points (..., N, 3) -> pixels (..., N, 2) and depth.

    ``pose`` is camera-to-world. Points behind the camera get depth <= 0; their pixel
    coordinates are meaningless, so callers mask them with ``z > 0``.
    """
    if pose is not None:
        points = transform_points(points, invert_pose(pose))
    z = points[..., 2]
    safe = z.where(z > 0, 1) if _is_tensor(z) else np.where(z > 0, z, 1)
    u = K[..., None, 0, 0] * points[..., 0] / safe + K[..., None, 0, 2]
    v = K[..., None, 1, 1] * points[..., 1] / safe + K[..., None, 1, 2]
    stack = _stack_like(points)
    return stack([u, v], -1), z


def warp_to_intrinsics(
    image: np.ndarray, K_src: np.ndarray, K_dst: np.ndarray, dst_size: Size, nearest: bool
) -> np.ndarray:
    """Resample an image into another pinhole camera at the same pose.

    Two cameras sharing a centre differ by the pixel map K_src K_dst^-1, whatever the depth, so
    ScanNet's depth image (own intrinsics) is brought into the colour camera exactly this way.
    Depth and labels take ``nearest`` so that no value is invented between surfaces; outside
    the source image the result is 0 (no measurement / unknown).
    """
    M = (np.asarray(K_src, dtype=np.float64) @ np.linalg.inv(K_dst))[:2]
    flags = (cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR) | cv2.WARP_INVERSE_MAP
    return cv2.warpAffine(image, M, dst_size, flags=flags, borderMode=cv2.BORDER_CONSTANT)


def register_depth(
    depth: np.ndarray, K_src: np.ndarray, K_dst: np.ndarray, dst_size: Size, src_to_dst: np.ndarray
) -> np.ndarray:
    """Depth of one camera as the other camera of the rig sees it (Kinect-style colour and depth
    cameras a few centimetres apart).

    The image is first brought to the destination intrinsics (:func:`warp_to_intrinsics`, so
    that resolution changes leave no holes); then every measured pixel is back-projected, moved
    by ``src_to_dst`` (4x4, source to destination camera coordinates) and projected to its
    nearest pixel, the nearest surface winning where several land. Pixels nothing lands on
    (occluded from the depth camera, or outside it) get 0, no measurement.
    """
    w, h = dst_size
    same_centre = warp_to_intrinsics(depth, K_src, K_dst, dst_size, nearest=True)
    measured = same_centre > 0
    points = backproject(same_centre.astype(np.float64), K_dst)[measured]
    uv, z = project(transform_points(points, np.asarray(src_to_dst, dtype=np.float64)), K_dst)
    u, v = np.rint(uv[:, 0]).astype(np.int64), np.rint(uv[:, 1]).astype(np.int64)
    inside = (z > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    out = np.full(h * w, np.inf)
    np.minimum.at(out, v[inside] * w + u[inside], z[inside])
    out[np.isinf(out)] = 0
    return out.reshape(h, w).astype(np.float32)

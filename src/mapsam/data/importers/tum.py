"""A TUM RGB-D sequence (``rgb.txt``, ``depth.txt``, ``groundtruth.txt``) as a scene.

The three streams are stamped independently (colour and depth at ~30 Hz, motion capture at
100 Hz), so each colour image takes the nearest depth image and the nearest pose, and is kept
only when both lie within ``--tolerance`` seconds (TUM's own association uses 0.02 s).
Poses are ``tx ty tz qx qy qz qw``, the colour camera's optical centre in the world. Depth is
registered to colour by the Kinect driver and scaled by 5000 per metre. Intrinsics come from
TUM's calibration of the sequence's camera (``freiburg1/2/3`` in the folder name), else TUM's
default 525 / 319.5 / 239.5; image distortion is not modelled.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mapsam.camera import check_pose, is_finite_pose, pose_matrices
from mapsam.config import option
from mapsam.data.frame import Frame
from mapsam.data.importers.depth import read_raw_depth
from mapsam.data.importers.source import ImportOptions, ImportSource, parse_intrinsics
from mapsam.data.rosbag.sync import NS, nearest
from mapsam.errors import InputError
from mapsam.io import read_rgb

HELP = "TUM RGB-D sequence (rgb.txt, depth.txt, groundtruth.txt; stamps associated)"
DEPTH_FACTOR = 5000.0
CAMERA_INTRINSICS = {
    "freiburg1": "517.3 516.5 318.6 255.3",
    "freiburg2": "520.9 521.0 325.1 249.7",
    "freiburg3": "535.4 539.2 320.1 247.6",
}
"""TUM's calibrated colour intrinsics of each sequence's Kinect (640x480)."""
DEFAULT_INTRINSICS = "525.0 525.0 319.5 239.5"


@dataclass
class TumOptions:
    tolerance: float = option(0.02, "seconds a depth image or pose may lie from its colour stamp")
    intrinsics: str = option(
        "auto",
        "fx fy cx cy, 9 numbers (3x3) or a file; auto: by freiburg1/2/3 in the folder name, "
        "else TUM's default 525 525 319.5 239.5",
    )

    def __post_init__(self) -> None:
        if not self.tolerance >= 0:
            raise InputError(f"--tolerance must be >= 0 seconds, got {self.tolerance}")


def read_list(path: Path, columns: int) -> tuple[np.ndarray, list[list[str]]]:
    """A TUM list file: stamps (ns) and the remaining columns of each non-comment line."""
    if not path.is_file():
        raise InputError(f"{path}: file not found")
    stamps, rows = [], []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        fields = line.split()
        if not fields or fields[0].startswith("#"):
            continue
        if len(fields) != columns + 1:
            raise InputError(f"{path}:{n}: expected {columns + 1} columns, got {len(fields)}")
        try:
            stamps.append(round(float(fields[0]) * NS))
        except ValueError:
            raise InputError(f"{path}:{n}: stamp {fields[0]!r} is not a number") from None
        rows.append(fields[1:])
    if not rows:
        raise InputError(f"{path}: holds no entries")
    return np.array(stamps, dtype=np.int64), rows


def sequence_intrinsics(root: Path, text: str) -> tuple[np.ndarray, str]:
    """K and where it came from (the camera name, 'default' or 'given')."""
    if text != "auto":
        return parse_intrinsics(text, "--intrinsics"), "given"
    name = root.resolve().name
    camera = next((c for c in CAMERA_INTRINSICS if c in name), None)
    chosen = CAMERA_INTRINSICS[camera] if camera else DEFAULT_INTRINSICS
    return parse_intrinsics(chosen, "TUM intrinsics"), camera or "default"


def open_source(src: Path, opts: TumOptions, common: ImportOptions) -> ImportSource:
    root = Path(src)
    if not root.is_dir():
        raise InputError(f"{root}: TUM sequence folder not found")
    rgb_stamps, rgb_rows = read_list(root / "rgb.txt", 1)
    depth_stamps, depth_rows = read_list(root / "depth.txt", 1)
    gt_stamps, gt_rows = read_list(root / "groundtruth.txt", 7)
    try:
        values = np.array(gt_rows, dtype=np.float64)
    except ValueError:
        raise InputError(f"{root / 'groundtruth.txt'}: poses do not parse as numbers") from None
    poses = pose_matrices(values[:, :3], values[:, 3:])
    depth_index, depth_gap = nearest(depth_stamps, rgb_stamps)
    pose_index, pose_gap = nearest(gt_stamps, rgb_stamps)
    with_depth = depth_gap <= opts.tolerance
    keep = np.flatnonzero(with_depth & (pose_gap <= opts.tolerance))
    if not len(keep):
        raise InputError(
            f"{root / 'rgb.txt'}: no colour image has a depth image (depth.txt) and a pose "
            f"(groundtruth.txt) within {opts.tolerance:g} s; smallest gaps: depth "
            f"{depth_gap.min():.3f} s, pose {pose_gap.min():.3f} s (raise --tolerance?)"
        )
    K, origin = sequence_intrinsics(root, opts.intrinsics)
    scale, invalid = common.scale(DEPTH_FACTOR), common.invalid()

    def load(frame_id: int) -> Frame:
        k = keep[frame_id]
        pose = poses[pose_index[k]]
        if is_finite_pose(pose):
            stamp = gt_stamps[pose_index[k]] / NS
            pose = check_pose(pose, f"{root / 'groundtruth.txt'}: pose at {stamp} s")
        return Frame(
            index=frame_id,
            rgb=read_rgb(root / rgb_rows[k][0]),
            depth=common.depth_metres(
                read_raw_depth(root / depth_rows[depth_index[k]][0]), scale, invalid
            ),
            pose=pose,
            K_color=K,
            K_depth=K,
        )

    return ImportSource(
        format="tum",
        path=root,
        frame_ids=list(range(len(keep))),
        load=load,
        depth_scale=scale,
        invalid_depth=invalid,
        info={
            "intrinsics": origin,
            "tolerance_s": opts.tolerance,
            "color_images": len(rgb_rows),
            "skipped_no_depth": int((~with_depth).sum()),
            "skipped_no_pose": int((with_depth & (pose_gap > opts.tolerance)).sum()),
            "max_depth_gap_s": float(depth_gap[keep].max()),
            "max_pose_gap_s": float(pose_gap[keep].max()),
            "frame_stamps_s": (rgb_stamps[keep] / NS).tolist(),
        },
    )


OPTIONS = TumOptions
"""The dataclass of this format's flags."""

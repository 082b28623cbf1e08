"""A Microsoft 7-Scenes sequence (``seq-XX/``) as a scene.

Each frame is ``frame-XXXXXX.color.png`` (or ``.color.jpg``), ``frame-XXXXXX.depth.png``
(uint16 millimetres, 65535 = no measurement) and ``frame-XXXXXX.pose.txt`` (4x4
camera-to-world). The data set ships no calibration; its documented values (fx = fy = 585,
principal point 320, 240 at 640x480) are the default for both cameras. The colour and depth
cameras are not registered: when you know their offset, ``--depth-to-color`` moves depth into
the colour camera (the poses, which are the depth camera's, then become the colour camera's).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

from mapsam.camera import check_pose, invert_pose, is_finite_pose
from mapsam.config import option
from mapsam.data.frame import Frame
from mapsam.data.importers.depth import read_raw_depth
from mapsam.data.importers.source import ImportOptions, ImportSource, rig_cameras
from mapsam.errors import InputError
from mapsam.io import read_matrix, read_rgb

HELP = "Microsoft 7-Scenes sequence (frame-XXXXXX.color.png or .jpg / .depth.png / .pose.txt)"
FRAME = re.compile(r"frame-(\d+)\.color\.(png|jpg)")
INVALID_DEPTH = 65535
DEFAULT_INTRINSICS = "585 585 320 240"


@dataclass
class SevenScenesOptions:
    intrinsics: str = option(
        DEFAULT_INTRINSICS, "colour camera: fx fy cx cy, 9 numbers (3x3) or a 3x3/4x4 file"
    )
    depth_intrinsics: str = option("", "depth camera, as --intrinsics (empty: the same)")
    depth_to_color: str = option(
        "",
        "depth-to-colour transform: x y z qx qy qz qw, 16 numbers or a 4x4 file "
        "(empty: the cameras share a centre)",
    )


def open_source(src: Path, opts: SevenScenesOptions, common: ImportOptions) -> ImportSource:
    root = Path(src)
    if not root.is_dir():
        raise InputError(f"{root}: 7-Scenes sequence folder not found")
    stems: dict[int, str] = {}
    colors: dict[int, Path] = {}
    for path in sorted(root.iterdir()):
        if m := FRAME.fullmatch(path.name):
            frame_id = int(m.group(1))
            if frame_id in colors:
                raise InputError(f"{path}: a second colour image for frame {frame_id}")
            stems[frame_id], colors[frame_id] = m.group(1), path
    if not stems:
        raise InputError(
            f"{root}: no frame-XXXXXX.color.png or .color.jpg files (not a 7-Scenes sequence)"
        )
    for stem in stems.values():
        for part in ("depth.png", "pose.txt"):
            if not (root / f"frame-{stem}.{part}").is_file():
                raise InputError(f"{root / f'frame-{stem}.{part}'}: file not found")
    K_color, K_depth, offset = rig_cameras(
        opts.intrinsics, opts.depth_intrinsics, opts.depth_to_color
    )
    to_color = invert_pose(offset) if offset is not None else None
    scale, invalid = common.scale(1000.0), common.invalid(INVALID_DEPTH)

    def load(frame_id: int) -> Frame:
        base = root / f"frame-{stems[frame_id]}"
        pose_path = Path(f"{base}.pose.txt")
        pose = read_matrix(pose_path, (4, 4), "pose")
        if is_finite_pose(pose):
            pose = check_pose(pose, str(pose_path))
        return Frame(
            index=frame_id,
            rgb=read_rgb(colors[frame_id]),
            depth=common.depth_metres(read_raw_depth(f"{base}.depth.png"), scale, invalid),
            pose=pose @ to_color if to_color is not None else pose,
            K_color=K_color,
            K_depth=K_depth,
        )

    return ImportSource(
        format="7scenes",
        path=root,
        frame_ids=sorted(stems),
        load=load,
        depth_scale=scale,
        depth_to_color=offset,
        invalid_depth=invalid,
        info={"intrinsics": opts.intrinsics, "depth_intrinsics": opts.depth_intrinsics or None},
    )


OPTIONS = SevenScenesOptions
"""The dataclass of this format's flags."""

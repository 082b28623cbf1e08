"""Any folder of per-frame files, found by name patterns, as a scene.

A pattern is a path relative to the source folder in which ``{id}`` stands for the frame's
number, e.g. ``rgb/frame_{id}.png``. Frames are the colour files that match; each needs its
depth image (uint16, ``--depth-scale`` units per metre, 0 = no measurement) and its pose (a
4x4 camera-to-world text file, OpenCV axes) under the same number as written (so
``000042`` finds ``depth/000042.png``). Labels, when a pattern is given, are uint8 NYU40 ids,
or any ids mapped to NYU40 at import through a table in the form of ScanNet's label map.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mapsam import labels as nyu40
from mapsam.camera import check_pose, invert_pose, is_finite_pose
from mapsam.config import option
from mapsam.data.frame import Frame
from mapsam.data.importers.depth import read_raw_depth
from mapsam.data.importers.source import ImportOptions, ImportSource, rig_cameras
from mapsam.errors import InputError
from mapsam.io import read_matrix, read_rgb, read_single_channel

HELP = "any frame folder, by name patterns with {id} (colour, depth, pose, labels)"
ID = "{id}"


@dataclass
class FolderOptions:
    color: str = option("color/{id}.jpg", "colour image pattern")
    depth: str = option("depth/{id}.png", "depth image pattern (uint16)")
    pose: str = option("pose/{id}.txt", "pose pattern (4x4 camera-to-world text)")
    labels: str = option("", "NYU40 label image pattern (uint8; empty: no labels)")
    label_map: Path | None = option(
        None,
        "a table of your label ids -> NYU40 ids (a TSV with columns id and nyu40id, like "
        "ScanNet's scannetv2-labels.combined.tsv): --labels images then hold your ids (uint8 "
        "or uint16), stored as NYU40; ids it does not list become unknown",
    )
    intrinsics: str = option("", "colour camera: fx fy cx cy, 9 numbers (3x3) or a 3x3/4x4 file")
    depth_intrinsics: str = option("", "depth camera, as --intrinsics (empty: the same)")
    depth_to_color: str = option(
        "",
        "depth-to-colour transform: x y z qx qy qz qw, 16 numbers or a 4x4 file; poses are "
        "then the depth camera's (empty: the cameras share a centre)",
    )

    def __post_init__(self) -> None:
        patterns = [self.color, self.depth, self.pose] + ([self.labels] if self.labels else [])
        for pattern in patterns:
            if pattern.count(ID) != 1:
                raise InputError(f"pattern {pattern!r}: must hold {ID} exactly once")
        if self.label_map is not None and not self.labels:
            raise InputError("--label-map needs --labels (the label image pattern)")


def match_frames(root: Path, pattern: str) -> dict[int, str]:
    """Frame number -> the digits as written, for every file that matches ``pattern``."""
    regex = re.compile(re.escape(pattern).replace(re.escape(ID), r"(\d+)"))
    found: dict[int, str] = {}
    for path in root.glob(pattern.replace(ID, "*")):
        m = regex.fullmatch(path.relative_to(root).as_posix())
        if m:
            if int(m.group(1)) in found:
                raise InputError(f"{path}: a second file for frame {int(m.group(1))}")
            found[int(m.group(1))] = m.group(1)
    return dict(sorted(found.items()))


def open_source(src: Path, opts: FolderOptions, common: ImportOptions) -> ImportSource:
    root = Path(src)
    if not root.is_dir():
        raise InputError(f"{root}: frame folder not found")
    if not opts.intrinsics:
        raise InputError("--intrinsics is required (fx fy cx cy, a 3x3, or a file)")
    digits = match_frames(root, opts.color)
    if not digits:
        raise InputError(f"{root}: no file matches --color {opts.color!r}")

    def file(pattern: str, frame_id: int) -> Path:
        return root / pattern.replace(ID, digits[frame_id])

    for i in digits:
        for pattern in (opts.depth, opts.pose):
            if not file(pattern, i).is_file():
                raise InputError(f"{file(pattern, i)}: file not found (frame {i})")
    K_color, K_depth, offset = rig_cameras(
        opts.intrinsics, opts.depth_intrinsics, opts.depth_to_color
    )
    to_color = invert_pose(offset) if offset is not None else None
    scale, invalid = common.scale(1000.0), common.invalid()
    table = nyu40.load_scannet_mapping(opts.label_map) if opts.label_map else None

    def read_labels(path: Path) -> np.ndarray:
        if table is None:
            raw = read_single_channel(path, (np.uint8,), "NYU40 label image")
            return nyu40.check_label_image(raw, str(path))
        raw = read_single_channel(path, (np.uint8, np.uint16), "label image")
        return nyu40.map_raw_labels(raw, table)

    def load(frame_id: int) -> Frame:
        pose_path = file(opts.pose, frame_id)
        pose = read_matrix(pose_path, (4, 4), "pose")
        if is_finite_pose(pose):
            pose = check_pose(pose, str(pose_path))
            pose = pose @ to_color if to_color is not None else pose
        gt = None
        if opts.labels and file(opts.labels, frame_id).is_file():
            gt = read_labels(file(opts.labels, frame_id))
        return Frame(
            index=frame_id,
            rgb=read_rgb(file(opts.color, frame_id)),
            depth=common.depth_metres(read_raw_depth(file(opts.depth, frame_id)), scale, invalid),
            pose=pose,
            K_color=K_color,
            K_depth=K_depth,
            gt=gt,
        )

    return ImportSource(
        format="folder",
        path=root,
        frame_ids=list(digits),
        load=load,
        depth_scale=scale,
        depth_to_color=offset,
        invalid_depth=invalid,
        info={
            "patterns": {"color": opts.color, "depth": opts.depth, "pose": opts.pose},
            "label_map": str(opts.label_map) if opts.label_map else None,
        },
    )


OPTIONS = FolderOptions
"""The dataclass of this format's flags."""

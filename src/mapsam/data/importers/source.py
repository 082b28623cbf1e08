"""What every importer hands over (:class:`ImportSource`) and how it becomes a scene.

A source lists its frame ids and loads one frame on demand, so that ``--every`` and
``--limit`` cost nothing for the frames they drop. The scene is written into a hidden folder
beside ``--out`` and renamed into place when complete: a failed import (a corrupt file halfway
through) leaves no half scene that a later command would read as a whole one.
"""

from __future__ import annotations

import math
import os
import shutil
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from mapsam.camera import check_intrinsics, check_intrinsics_fit, parse_extrinsic
from mapsam.config import option
from mapsam.data.depth_check import common_scale, measurement_record
from mapsam.data.depth_scale import DepthView, choose_pairs, measure_depth_factor
from mapsam.data.frame import Frame
from mapsam.data.importers.depth import parse_decoding, raw_to_metres
from mapsam.data.scannet import SceneWriter, read_intrinsics
from mapsam.errors import InputError
from mapsam.progress import progress

AUTO = "auto"


@dataclass
class ImportOptions:
    """Flags every format takes."""

    every: int = option(1, "take every k-th frame of the recording")
    limit: int = option(0, "write at most this many frames (0: all)")
    depth_scale: str = option(
        "0",
        "raw depth units per metre (0: the format's own: 1000 for millimetres, TUM 5000, "
        "a .sens file's header; auto: the scale at which neighbouring views agree, measured "
        "from the poses, which must be in metres)",
    )
    depth_decode: str = option(
        "none",
        "how stored depth values hold the units, undone before --depth-scale: none, shift:N "
        "(value >> N: flags in the low bits) or rotate:N (the 16 bits rotated right by N)",
    )
    invalid_depth: int = option(
        0,
        "a stored depth value that means no measurement, besides 0 (e.g. 65535; "
        "0: the format's own, 7-Scenes 65535)",
    )
    color_ext: Literal["jpg", "png"] = option(
        "jpg", "colour image format: jpg like ScanNet, or png lossless"
    )

    def __post_init__(self) -> None:
        if self.every < 1:
            raise InputError(f"--every must be >= 1, got {self.every}")
        if self.limit < 0:
            raise InputError(f"--limit must be >= 0, got {self.limit}")
        if self.depth_scale != AUTO:
            try:
                value = float(self.depth_scale)
            except ValueError:
                value = -1.0
            if not (math.isfinite(value) and value >= 0):
                raise InputError(
                    f"--depth-scale must be a number >= 0 or auto, got {self.depth_scale!r}"
                )
        parse_decoding(self.depth_decode)
        if not 0 <= self.invalid_depth <= 65535:
            raise InputError(f"--invalid-depth must lie in 0..65535, got {self.invalid_depth}")

    def scale(self, native: float) -> float:
        """The depth scale to read with: the flag's when given, else the format's ``native``
        one (also for auto, which :func:`write_scene` then corrects by the measurement)."""
        return native if self.depth_scale == AUTO else float(self.depth_scale) or native

    def invalid(self, native: int = 0) -> int:
        """The stored value that means no depth (besides 0): the flag's, else the format's."""
        return self.invalid_depth or native

    def depth_metres(self, raw: np.ndarray, scale: float, invalid: int) -> np.ndarray:
        """Stored depth values -> float32 metres as these flags decode them."""
        return raw_to_metres(raw, scale, self.depth_decode, invalid)


@dataclass
class ImportSource:
    """A recording ready to be written: its frames (loaded lazily) and its cameras' layout."""

    format: str
    path: Path
    frame_ids: list[int]
    load: Callable[[int], Frame]
    depth_scale: float
    depth_to_color: np.ndarray | None = None
    invalid_depth: int = 0
    label_space: str = "nyu40"
    info: dict[str, Any] = field(default_factory=dict)
    """Format-specific facts for the summary and ``mapsam.json`` (counts, camera origin...)."""


def parse_intrinsics(text: str, what: str) -> np.ndarray:
    """``fx fy cx cy``, nine numbers (a row-major 3x3), or a 3x3 / 4x4 text file -> 3x3 K."""
    if Path(text).is_file():
        return read_intrinsics(Path(text), what)
    try:
        values = np.array(text.replace(",", " ").split(), dtype=np.float64)
    except ValueError:
        raise InputError(f"{what} {text!r}: not numbers and not a file") from None
    if values.size == 4:
        fx, fy, cx, cy = values
        return check_intrinsics(np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]]), what)
    if values.size == 9:
        return check_intrinsics(values.reshape(3, 3), what)
    raise InputError(f"{what} {text!r}: expected fx fy cx cy, 9 numbers (3x3) or a file")


def rig_cameras(
    intrinsics: str, depth_intrinsics: str, depth_to_color: str
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """``--intrinsics``, ``--depth-intrinsics`` and ``--depth-to-color`` of the formats whose
    files carry no calibration -> K_color, K_depth (empty: the colour camera's) and the
    depth-to-colour transform (None: the cameras share a centre)."""
    K_color = parse_intrinsics(intrinsics, "--intrinsics")
    K_depth = K_color
    if depth_intrinsics:
        K_depth = parse_intrinsics(depth_intrinsics, "--depth-intrinsics")
    return K_color, K_depth, parse_extrinsic(depth_to_color, "--depth-to-color")


def measure_source_scale(source: ImportSource, ids: list[int]) -> dict[str, Any]:
    """The depth units per metre at which the recording's views agree, over frame pairs among
    ``ids`` (:mod:`mapsam.data.depth_scale`), before anything is written."""
    views: dict[int, DepthView] = {}

    def view(i: int) -> DepthView:
        if i not in views:
            frame = source.load(i)
            views[i] = DepthView.of_frame(
                frame.depth, frame.K_depth, frame.pose, source.depth_to_color
            )
        return views[i]

    pairs = choose_pairs(ids, lambda i: view(i).pose)
    found = measure_depth_factor([(view(a), view(b)) for a, b in pairs])
    return measurement_record(found, source.depth_scale)


def rescaled(load: Callable[[int], Frame], factor: np.float32) -> Callable[[int], Frame]:
    """``load`` with its frames' depth multiplied by ``factor``."""

    def load_rescaled(i: int) -> Frame:
        frame = load(i)
        frame.depth = frame.depth * factor
        return frame

    return load_rescaled


def scene_exists(out: Path) -> bool:
    return out.exists() and (not out.is_dir() or any(out.iterdir()))


def write_scene(source: ImportSource, out: str | Path, opts: ImportOptions) -> dict[str, Any]:
    """Write the frames ``opts`` selects; returns the summary also saved in ``mapsam.json``."""
    out = Path(out)
    if scene_exists(out):
        raise InputError(f"{out}: already exists and is not empty; choose another --out")
    ids = source.frame_ids[:: opts.every]
    ids = ids[: opts.limit] if opts.limit else ids
    if not ids:
        raise InputError(f"{source.path}: no frames to import")
    load, scale, measured = source.load, source.depth_scale, None
    if opts.depth_scale == AUTO:
        measured = measure_source_scale(source, ids)
        if measured["units_per_metre"] is None:
            raise InputError(
                f"{source.path}: --depth-scale auto cannot measure the depth scale: "
                f"{measured['reason']}; give the scale as a number"
            )
        scale = common_scale(measured["units_per_metre"])
        load = rescaled(source.load, np.float32(source.depth_scale / scale))
    summary = {
        "format": source.format,
        "source": str(source.path),
        "frames_in_source": len(source.frame_ids),
        "every": opts.every,
        "limit": opts.limit,
        "frames_written": len(ids),
        "depth_scale": scale,
        "depth_scale_measured": measured,
        "depth_decode": opts.depth_decode,
        "invalid_depth": source.invalid_depth,
        "depth_to_color": None if source.depth_to_color is None else source.depth_to_color.tolist(),
        **source.info,
    }
    first = load(ids[0])  # the intrinsics against the images, before a file is written
    h, w = first.rgb.shape[:2]
    check_intrinsics_fit(first.K_color, (w, h), f"{source.path}: colour intrinsics")
    check_intrinsics_fit(first.K_depth, first.depth.shape[::-1], f"{source.path}: depth intrinsics")
    staging = out.parent / f".{out.name}.importing"
    if staging.exists():
        shutil.rmtree(staging)
    try:
        writer = SceneWriter(
            staging,
            meta={"source": summary},
            color_ext=opts.color_ext,
            depth_to_color=source.depth_to_color,
            label_space=source.label_space,
        )
        tracked = 0
        for i in progress(ids, f"import {source.format}"):
            frame = load(i)
            tracked += frame.has_valid_pose
            writer.write(frame)
        if not tracked:  # every later command would refuse the scene
            raise InputError(
                f"{source.path}: none of the {len(ids)} frames has a valid (finite, rigid) "
                "pose, so no stage could use the scene; nothing was written"
            )
        if out.is_dir():
            out.rmdir()
        os.replace(staging, out)
    finally:
        if staging.exists():
            shutil.rmtree(staging)
    return {"scene": str(out), **summary}

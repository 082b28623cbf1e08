"""ScanNet's ``.sens`` stream (format version 4, little-endian) as a scene.

The file is a header and then one record per frame::

    uint32 version (4) | uint64 n, n bytes sensor name
    float32[16] colour intrinsics, colour extrinsics, depth intrinsics, depth extrinsics (4x4)
    int32 colour compression (0 raw, 1 png, 2 jpeg) | int32 depth compression (0 raw, 1 zlib)
    uint32 colour width, height, depth width, height | float32 depth shift | uint64 frames
    per frame: float32[16] camera-to-world | uint64 colour stamp, depth stamp,
               colour bytes, depth bytes | the colour and depth data

Depth data is uint16 (zlib-compressed or raw) divided by the depth shift (1000: millimetres);
poses are -inf for frames without tracking. The index pass reads only the frame headers and
checks every record lies inside the file, so a truncated download fails before anything is
written. ScanNet's ``<scene>_2d-label-filt.zip`` (``label-filt/<i>.png``, raw ScanNet ids)
can be imported beside it as GT.
"""

from __future__ import annotations

import struct
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import cv2
import numpy as np

from mapsam import labels as nyu40
from mapsam.camera import check_intrinsics, check_pose, invert_pose
from mapsam.config import option
from mapsam.data.frame import Frame
from mapsam.data.importers.source import ImportOptions, ImportSource
from mapsam.errors import InputError

HELP = "ScanNet .sens stream (JPEG colour, zlib depth, poses; optional *_2d-label-filt.zip)"
VERSION = 4
COLOR_CODECS = {0: "raw", 1: "png", 2: "jpeg"}
DEPTH_CODECS = {0: "raw_ushort", 1: "zlib_ushort"}
FRAME_HEADER = struct.Struct("<16f4Q")


@dataclass
class SensOptions:
    labels: Path | None = option(
        None, "ScanNet's <scene>_2d-label-filt.zip to import as GT (raw ScanNet ids)"
    )
    label_map: Path | None = option(
        None, "scannetv2-labels.combined.tsv: store that GT as NYU40 ids instead of raw ids"
    )


@dataclass
class SensHeader:
    sensor: str
    K_color: np.ndarray
    extrinsic_color: np.ndarray
    K_depth: np.ndarray
    extrinsic_depth: np.ndarray
    color_codec: str
    depth_codec: str
    color_size: tuple[int, int]
    depth_size: tuple[int, int]
    depth_shift: float
    frames: int


def _read(f: BinaryIO, n: int, path: Path, what: str) -> bytes:
    data = f.read(n)
    if len(data) != n:
        raise InputError(f"{path}: truncated in {what} (needs {n} bytes, found {len(data)})")
    return data


def read_header(f: BinaryIO, path: Path) -> SensHeader:
    (version,) = struct.unpack("<I", _read(f, 4, path, "the header"))
    if version != VERSION:
        raise InputError(f"{path}: .sens version {version}; only version {VERSION} is known")
    (name_len,) = struct.unpack("<Q", _read(f, 8, path, "the header"))
    if name_len > 4096:
        raise InputError(f"{path}: sensor name of {name_len} bytes: not a .sens file")
    name = _read(f, name_len, path, "the header").decode("utf-8", "replace")
    mats = np.frombuffer(_read(f, 4 * 64, path, "the calibration"), "<f4").reshape(4, 4, 4)
    color_c, depth_c, cw, ch, dw, dh = struct.unpack("<2i4I", _read(f, 24, path, "the header"))
    (shift,) = struct.unpack("<f", _read(f, 4, path, "the header"))
    (frames,) = struct.unpack("<Q", _read(f, 8, path, "the header"))
    if color_c not in COLOR_CODECS or depth_c not in DEPTH_CODECS:
        raise InputError(
            f"{path}: colour compression {color_c} / depth compression {depth_c} not supported "
            f"(colour {COLOR_CODECS}, depth {DEPTH_CODECS})"
        )
    if not shift > 0:
        raise InputError(f"{path}: depth shift {shift} must be positive")
    return SensHeader(
        sensor=name,
        K_color=check_intrinsics(mats[0], f"{path}: colour intrinsics"),
        extrinsic_color=mats[1].astype(np.float64),
        K_depth=check_intrinsics(mats[2], f"{path}: depth intrinsics"),
        extrinsic_depth=mats[3].astype(np.float64),
        color_codec=COLOR_CODECS[color_c],
        depth_codec=DEPTH_CODECS[depth_c],
        color_size=(cw, ch),
        depth_size=(dw, dh),
        depth_shift=float(shift),
        frames=frames,
    )


def index_frames(f: BinaryIO, path: Path, count: int) -> list[tuple[int, np.ndarray, int, int]]:
    """(offset of the colour data, pose, colour bytes, depth bytes) of every frame."""
    size = path.stat().st_size
    records = []
    for k in range(count):
        head = f.read(FRAME_HEADER.size)
        if len(head) != FRAME_HEADER.size:
            raise InputError(f"{path}: truncated: frame {k} of {count} is missing")
        values = FRAME_HEADER.unpack(head)
        pose = np.array(values[:16], dtype=np.float32).astype(np.float64).reshape(4, 4)
        color_bytes, depth_bytes = values[18], values[19]
        start = f.tell()
        if start + color_bytes + depth_bytes > size:
            raise InputError(
                f"{path}: truncated: frame {k} of {count} needs bytes up to "
                f"{start + color_bytes + depth_bytes}, the file has {size}"
            )
        records.append((start, pose, color_bytes, depth_bytes))
        f.seek(color_bytes + depth_bytes, 1)
    return records


def _rig_offset(header: SensHeader, path: Path) -> np.ndarray | None:
    """Depth-to-colour transform from the header's extrinsics (all zeros: not calibrated)."""
    mats = [header.extrinsic_color, header.extrinsic_depth]
    if any(not m.any() for m in mats):
        return None
    color = check_pose(mats[0], f"{path}: colour extrinsic")
    depth = check_pose(mats[1], f"{path}: depth extrinsic")
    offset = invert_pose(color) @ depth
    return None if np.allclose(offset, np.eye(4), rtol=0, atol=1e-9) else offset


def _label_reader(zip_path: Path, label_map: Path | None):
    """frame id -> label image (raw ids, or NYU40 with ``label_map``) from the label zip."""
    try:
        archive = zipfile.ZipFile(zip_path)
    except (OSError, zipfile.BadZipFile) as e:
        raise InputError(f"{zip_path}: not a readable zip file ({e})") from None
    members = {}
    for name in archive.namelist():
        stem, ext = Path(name).stem, Path(name).suffix
        if ext == ".png" and stem.isdigit():
            members[int(stem)] = name
    if not members:
        raise InputError(f"{zip_path}: holds no <frame>.png label images")
    table = nyu40.load_scannet_mapping(label_map) if label_map else None

    def read(frame_id: int) -> np.ndarray | None:
        if frame_id not in members:
            return None
        data = np.frombuffer(archive.read(members[frame_id]), np.uint8)
        raw = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
        where = f"{zip_path}:{members[frame_id]}"
        if raw is None or raw.ndim != 2 or raw.dtype not in (np.uint8, np.uint16):
            raise InputError(f"{where}: not a single-channel uint8/uint16 label PNG")
        return nyu40.map_raw_labels(raw, table) if table is not None else raw.astype(np.uint16)

    return read, len(members)


def open_source(src: Path, opts: SensOptions, common: ImportOptions) -> ImportSource:
    path = Path(src)
    if not path.is_file():
        raise InputError(f"{path}: .sens file not found")
    with path.open("rb") as f:
        header = read_header(f, path)
        records = index_frames(f, path, header.frames)
    read_labels, label_count = (None, 0)
    if opts.labels is not None:
        read_labels, label_count = _label_reader(Path(opts.labels), opts.label_map)
    elif opts.label_map is not None:
        raise InputError("--label-map needs --labels (the label zip)")
    scale, invalid = common.scale(header.depth_shift), common.invalid()

    def load(frame_id: int) -> Frame:
        start, pose, color_bytes, depth_bytes = records[frame_id]
        where = f"{path}: frame {frame_id}"
        with path.open("rb") as f:
            f.seek(start)
            color_data, depth_data = f.read(color_bytes), f.read(depth_bytes)
        w, h = header.color_size
        if header.color_codec == "raw":
            rgb = np.frombuffer(color_data, np.uint8)
            if rgb.size != w * h * 3:
                raise InputError(f"{where}: raw colour holds {rgb.size} bytes, not {w}x{h}x3")
            rgb = rgb.reshape(h, w, 3)
        else:
            bgr = cv2.imdecode(np.frombuffer(color_data, np.uint8), cv2.IMREAD_COLOR)
            if bgr is None:
                raise InputError(f"{where}: colour is not a readable {header.color_codec} image")
            rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        if (rgb.shape[1], rgb.shape[0]) != header.color_size:
            raise InputError(f"{where}: colour is {rgb.shape[1]}x{rgb.shape[0]}, header {w}x{h}")
        if header.depth_codec == "zlib_ushort":
            try:
                depth_data = zlib.decompress(depth_data)
            except zlib.error as e:
                raise InputError(f"{where}: depth does not decompress ({e})") from None
        dw, dh = header.depth_size
        if len(depth_data) != dw * dh * 2:
            raise InputError(f"{where}: depth holds {len(depth_data)} bytes, not {dw}x{dh} uint16")
        raw = np.frombuffer(depth_data, "<u2").reshape(dh, dw)
        return Frame(
            index=frame_id,
            rgb=rgb,
            depth=common.depth_metres(raw, scale, invalid),
            pose=pose,
            K_color=header.K_color,
            K_depth=header.K_depth,
            gt=read_labels(frame_id) if read_labels else None,
        )

    return ImportSource(
        format="scannet-sens",
        path=path,
        frame_ids=list(range(len(records))),
        load=load,
        depth_scale=scale,
        depth_to_color=_rig_offset(header, path),
        invalid_depth=invalid,
        label_space="nyu40" if opts.label_map or not opts.labels else "scannet",
        info={
            "sensor": header.sensor,
            "color_size": list(header.color_size),
            "depth_size": list(header.depth_size),
            "label_images": label_count,
        },
    )


OPTIONS = SensOptions
"""The dataclass of this format's flags."""

"""The ScanNet scene layout: reading it lazily and writing it (the one owner of file names).

``<scene>/color/<i>.jpg`` (or .png), ``depth/<i>.png`` (uint16 mm), ``pose/<i>.txt`` (4x4
camera-to-world of the colour camera), ``intrinsic/intrinsic_color.txt`` and
``intrinsic_depth.txt`` (3x3 or 4x4), optionally ``intrinsic/extrinsic_color.txt`` and
``extrinsic_depth.txt`` (4x4 pose of each camera on the rig, as ScanNet exports them; depth is
moved into the colour camera when they differ), ``label-filt/<i>.png`` (uint16 ScanNet ids, or
NYU40 ids when ``mapsam.json`` says ``"label_space": "nyu40"``). The writer uses unpadded
integer names; the reader also takes zero-padded ones (``color/000042.jpg`` with
``pose/000042.txt``), the frame id being the integer.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from mapsam import labels as nyu40
from mapsam.camera import (
    Size,
    check_intrinsics,
    check_intrinsics_fit,
    check_pose,
    invert_pose,
    is_finite_pose,
    register_depth,
    scale_intrinsics,
    warp_to_intrinsics,
)
from mapsam.data.frame import Frame
from mapsam.errors import InputError
from mapsam.io import (
    image_file_size,
    read_json,
    read_matrix,
    read_numbers,
    read_rgb,
    read_single_channel,
    write_image,
    write_json,
    write_matrix,
)

COLOR_DIR, DEPTH_DIR, POSE_DIR, LABEL_DIR = "color", "depth", "pose", "label-filt"
INTRINSIC_COLOR = Path("intrinsic", "intrinsic_color.txt")
INTRINSIC_DEPTH = Path("intrinsic", "intrinsic_depth.txt")
EXTRINSIC_COLOR = Path("intrinsic", "extrinsic_color.txt")
EXTRINSIC_DEPTH = Path("intrinsic", "extrinsic_depth.txt")
META_FILE = "mapsam.json"
DEPTH_SHIFT = 1000.0
"""ScanNet stores depth as uint16 millimetres."""
COLOR_EXTENSIONS = (".jpg", ".png")
LABEL_SPACES = ("scannet", "nyu40")
TSV_NAME = "scannetv2-labels.combined.tsv"
TSV_ENV = "MAPSAM_SCANNET_TSV"
DEFAULT_SIZE: Size = (320, 240)
"""The working resolution of the thesis' evaluation."""


def _frame_ids(color_dir: Path) -> dict[int, Path]:
    """Colour files by frame id; names are integers, zero-padded or not, but one per id."""
    found: dict[int, Path] = {}
    for p in color_dir.iterdir():
        if p.suffix.lower() in COLOR_EXTENSIONS and p.stem.isdigit():
            if int(p.stem) in found:
                raise InputError(
                    f"{p}: frame {int(p.stem)} already has {found[int(p.stem)].name}; "
                    "one colour image per frame id"
                )
            found[int(p.stem)] = p
    return dict(sorted(found.items()))


def read_intrinsics(path: Path, what: str) -> np.ndarray:
    """A 3x3 or 4x4 (ScanNet) intrinsics text file as a checked 3x3 K."""
    values = read_numbers(path, what)
    if values.size not in (9, 16):
        raise InputError(f"{path}: {what} must hold 3x3 or 4x4 numbers, found {values.size}")
    side = 3 if values.size == 9 else 4
    return check_intrinsics(values.reshape(side, side), str(path))


def _check_size(found: Size, expected: Size, path: Path, what: str) -> None:
    if tuple(found) != tuple(expected):
        raise InputError(
            f"{path}: {what} is {found[0]}x{found[1]}, "
            f"but this scene's {what} is {expected[0]}x{expected[1]}"
        )


class Scene:
    """A lazily read ScanNet-layout scene: ``len()``, indexing by position, iteration.

    Frames come at one working resolution ``size`` (default 320x240; ``None`` keeps the colour
    size): colour is area-resized, GT nearest-resized, and depth is resampled into the colour
    camera (``register_depth``, default) so that depth, colour and labels line up pixel for pixel
    and ``K_depth == K_color``. With ``register_depth=False`` depth is only resized and keeps its
    own (scaled) intrinsics.
    """

    def __init__(
        self,
        root: str | Path,
        size: Size | None = DEFAULT_SIZE,
        label_map: str | Path | None = None,
        register_depth: bool = True,
    ) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise InputError(f"{self.root}: scene folder not found")
        for sub in (COLOR_DIR, DEPTH_DIR, POSE_DIR):
            if not (self.root / sub).is_dir():
                raise InputError(f"{self.root / sub}: folder missing (not a ScanNet-layout scene)")
        self.size = size
        self.register_depth = register_depth
        self._label_map_path = Path(label_map) if label_map else None
        self._color_files = _frame_ids(self.root / COLOR_DIR)
        self.frame_ids: list[int] = list(self._color_files)
        meta_path = self.root / META_FILE
        self.meta: dict[str, Any] = (
            read_json(meta_path, "scene metadata") if meta_path.exists() else {}
        )
        if self.meta.get("complete") is False:
            raise InputError(
                f"{self.root}: an incomplete scene ({meta_path.name} says complete: false): the "
                f"command writing it stopped after {len(self.frame_ids)} frames; generate it "
                "again with --overwrite"
            )
        self.label_space: str = self.meta.get("label_space", "scannet")
        if self.label_space not in LABEL_SPACES:
            raise InputError(
                f"{meta_path}: label_space must be one of {LABEL_SPACES}, got {self.label_space!r}"
            )

    @property
    def name(self) -> str:
        return self.root.name

    @property
    def has_gt(self) -> bool:
        return (self.root / LABEL_DIR).is_dir()

    def __len__(self) -> int:
        return len(self.frame_ids)

    def __getitem__(self, position: int) -> Frame:
        return self.frame(self.frame_ids[position])

    def __iter__(self) -> Iterator[Frame]:
        for i in self.frame_ids:
            yield self.frame(i)

    def __repr__(self) -> str:
        return f"Scene({str(self.root)!r}, frames={len(self)}, label_space={self.label_space!r})"

    # -- geometry -------------------------------------------------------------------------
    @functools.cached_property
    def K_color_native(self) -> np.ndarray:
        K = read_intrinsics(self.root / INTRINSIC_COLOR, "colour intrinsics")
        return check_intrinsics_fit(K, self.color_size, str(self.root / INTRINSIC_COLOR))

    @functools.cached_property
    def K_depth_native(self) -> np.ndarray:
        K = read_intrinsics(self.root / INTRINSIC_DEPTH, "depth intrinsics")
        return check_intrinsics_fit(K, self.depth_size, str(self.root / INTRINSIC_DEPTH))

    @functools.cached_property
    def depth_to_color(self) -> np.ndarray | None:
        """4x4 transform from depth-camera to colour-camera coordinates, or None when the
        scene has no extrinsics or they coincide (the cameras share a centre)."""
        paths = [self.root / EXTRINSIC_COLOR, self.root / EXTRINSIC_DEPTH]
        if not all(p.exists() for p in paths):
            return None
        color, depth = (check_pose(read_matrix(p, (4, 4), "extrinsic"), str(p)) for p in paths)
        offset = invert_pose(color) @ depth
        return None if np.allclose(offset, np.eye(4), rtol=0, atol=1e-9) else offset

    @functools.cached_property
    def color_size(self) -> Size:
        """Native colour size, from the first frame (every frame must match it)."""
        rgb = read_rgb(self._color_files[self.frame_ids[0]]) if self.frame_ids else None
        if rgb is None:
            raise InputError(f"{self.root / COLOR_DIR}: no colour images")
        return (rgb.shape[1], rgb.shape[0])

    @functools.cached_property
    def depth_size(self) -> Size:
        """Native depth size, from the first frame (every frame must match it)."""
        depth = self._read_depth_raw(self.frame_ids[0])
        return (depth.shape[1], depth.shape[0])

    @property
    def working_size(self) -> Size:
        return self.size or self.color_size

    @property
    def K_color(self) -> np.ndarray:
        """Colour intrinsics at the working size."""
        return scale_intrinsics(self.K_color_native, self.color_size, self.working_size)

    @property
    def K_depth(self) -> np.ndarray:
        """Intrinsics of the depth images this scene returns."""
        if self.register_depth:
            return self.K_color
        return scale_intrinsics(self.K_depth_native, self.depth_size, self.working_size)

    def _frame_file(self, folder: str, frame_id: int, suffix: str) -> Path:
        """A frame's file in ``folder``, named like its colour image (zero-padded or not)."""
        colour = self._color_files.get(frame_id)
        path = self.root / folder / f"{colour.stem if colour else frame_id}{suffix}"
        plain = self.root / folder / f"{frame_id}{suffix}"
        return plain if not path.exists() and plain.exists() else path

    def read_pose(self, frame_id: int) -> np.ndarray:
        """Camera-to-world pose; non-finite poses are returned as they are (frames to skip)."""
        path = self._frame_file(POSE_DIR, frame_id, ".txt")
        pose = read_matrix(path, (4, 4), "pose")
        return check_pose(pose, str(path)) if is_finite_pose(pose) else pose

    # -- images ---------------------------------------------------------------------------
    def depth_path(self, frame_id: int) -> Path:
        return self._frame_file(DEPTH_DIR, frame_id, ".png")

    def _read_depth_raw(self, frame_id: int) -> np.ndarray:
        path = self.depth_path(frame_id)
        return read_single_channel(path, (np.uint16,), "depth (uint16 millimetres)")

    def _check_size(self, image: np.ndarray, expected: Size, path: Path, what: str) -> None:
        _check_size((image.shape[1], image.shape[0]), expected, path, what)

    def check_files(self, frame_ids: Iterable[int]) -> None:
        """Raise InputError for what would stop a command part-way: intrinsics or extrinsics
        that are missing, not finite or for images of another size, and colour or depth images
        of ``frame_ids`` that are empty, cut short or of another size than the first frame's.
        Reads only file headers and tails (about 0.1 ms a file), so that ``run`` and ``info``
        can check every frame before any work."""
        _ = self.K_color_native, self.K_depth_native, self.depth_to_color
        for i in frame_ids:
            for path, size, what in (
                (self.color_path(i), self.color_size, "colour image"),
                (self.depth_path(i), self.depth_size, "depth"),
            ):
                _check_size(image_file_size(path), size, path, what)

    def color_path(self, frame_id: int) -> Path:
        return self._color_files.get(frame_id) or self.root / COLOR_DIR / f"{frame_id}.jpg"

    def gt_path(self, frame_id: int) -> Path:
        return self._frame_file(LABEL_DIR, frame_id, ".png")

    def read_rgb(self, frame_id: int) -> np.ndarray:
        path = self.color_path(frame_id)
        rgb = read_rgb(path)
        self._check_size(rgb, self.color_size, path, "colour image")
        if self.working_size == self.color_size:
            return rgb
        return cv2.resize(rgb, self.working_size, interpolation=cv2.INTER_AREA)

    def read_depth_native(self, frame_id: int) -> np.ndarray:
        """Depth in metres as stored: the depth camera's own size and intrinsics."""
        raw = self._read_depth_raw(frame_id)
        self._check_size(raw, self.depth_size, self.depth_path(frame_id), "depth")
        return raw.astype(np.float32) / DEPTH_SHIFT

    def read_depth(self, frame_id: int) -> np.ndarray:
        """Depth in metres at the working size (in the colour camera when registered).

        Unregistered depth stays in the depth camera, whose pose is ``pose @ depth_to_color``
        when the scene has extrinsics.
        """
        depth = self.read_depth_native(frame_id)
        if self.register_depth:
            K_src, K_dst, size = self.K_depth_native, self.K_color, self.working_size
            if self.depth_to_color is not None:
                return register_depth(depth, K_src, K_dst, size, self.depth_to_color)
            return warp_to_intrinsics(depth, K_src, K_dst, size, nearest=True)
        if self.working_size == self.depth_size:
            return depth
        return cv2.resize(depth, self.working_size, interpolation=cv2.INTER_NEAREST)

    @functools.cached_property
    def _label_table(self) -> np.ndarray:
        candidates = [self._label_map_path] if self._label_map_path else []
        if not candidates and os.environ.get(TSV_ENV):
            candidates = [Path(os.environ[TSV_ENV])]
        if not candidates:
            candidates = [d / TSV_NAME for d in (self.root, *self.root.parents[:2])]
        for path in candidates:
            if path.is_file() or path == self._label_map_path:
                return nyu40.load_scannet_mapping(path)
        raise InputError(
            f"{self.root}: GT holds raw ScanNet ids; give the path of ScanNet's {TSV_NAME} "
            f"(--label-map, or the {TSV_ENV} environment variable) to map them to NYU40"
        )

    def read_gt(self, frame_id: int) -> np.ndarray | None:
        """NYU40 GT at the working size, or None when the scene has no labels for this frame."""
        path = self.gt_path(frame_id)
        if not path.exists():
            return None
        raw = read_single_channel(path, (np.uint8, np.uint16), "label image")
        if self.label_space == "nyu40":
            gt = nyu40.check_label_image(raw, str(path))
        else:
            gt = nyu40.map_raw_labels(raw, self._label_table)
        w, h = self.color_size
        if abs(gt.shape[1] / gt.shape[0] - w / h) > 0.01 * w / h:
            raise InputError(
                f"{path}: label image is {gt.shape[1]}x{gt.shape[0]}, "
                f"not the aspect ratio of the colour images ({w}x{h})"
            )
        if (gt.shape[1], gt.shape[0]) == self.working_size:
            return gt
        return cv2.resize(gt, self.working_size, interpolation=cv2.INTER_NEAREST)

    def frame(self, frame_id: int) -> Frame:
        """Read one frame by its id (the integer in its file names)."""
        if frame_id not in self._color_files:
            raise InputError(f"{self.root}: no frame {frame_id} (no file in {COLOR_DIR}/)")
        return Frame(
            index=frame_id,
            rgb=self.read_rgb(frame_id),
            depth=self.read_depth(frame_id),
            pose=self.read_pose(frame_id),
            K_color=self.K_color,
            K_depth=self.K_depth,
            gt=self.read_gt(frame_id),
        )


class SceneWriter:
    """Write frames into the ScanNet layout, each file atomically.

    Intrinsics are written with the first frame; later frames must share them. GT labels are
    written as NYU40 ids (``label_space="scannet"``: raw uint16 ScanNet ids, kept as they are)
    and ``mapsam.json`` says which, with any extra ``meta`` the caller gives. Colour goes to
    JPEG like ScanNet (``color_ext="png"`` for a lossless copy). ``depth_to_color`` (4x4,
    depth-camera to colour-camera coordinates) is written as ScanNet's extrinsics when the
    cameras do not share a centre; poses are then the colour camera's.
    """

    def __init__(
        self,
        root: str | Path,
        meta: dict[str, Any] | None = None,
        color_ext: str = "jpg",
        jpeg_quality: int = 95,
        depth_to_color: np.ndarray | None = None,
        label_space: str = "nyu40",
    ) -> None:
        if color_ext not in ("jpg", "png"):
            raise InputError(f"color_ext must be 'jpg' or 'png', got {color_ext!r}")
        if label_space not in LABEL_SPACES:
            raise InputError(f"label_space must be one of {LABEL_SPACES}, got {label_space!r}")
        self.root = Path(root)
        self.color_ext = color_ext
        self.jpeg_quality = jpeg_quality
        self.label_space = label_space
        self._K: tuple[np.ndarray, np.ndarray] | None = None
        write_json(self.root / META_FILE, {"label_space": label_space, **(meta or {})})
        if depth_to_color is not None:
            offset = check_pose(depth_to_color, "depth-to-colour extrinsic")
            write_matrix(self.root / EXTRINSIC_COLOR, np.eye(4))
            write_matrix(self.root / EXTRINSIC_DEPTH, offset)

    def write(self, frame: Frame) -> None:
        if self._K is None:
            self._K = (frame.K_color, frame.K_depth)
            for rel, K in ((INTRINSIC_COLOR, frame.K_color), (INTRINSIC_DEPTH, frame.K_depth)):
                K4 = np.eye(4)
                K4[:3, :3] = check_intrinsics(K, str(self.root / rel))
                write_matrix(self.root / rel, K4)
        elif not (
            np.allclose(self._K[0], frame.K_color) and np.allclose(self._K[1], frame.K_depth)
        ):
            raise InputError(f"frame {frame.index}: intrinsics differ from the scene's first frame")
        i = frame.index
        write_image(self.root / COLOR_DIR / f"{i}.{self.color_ext}", frame.rgb, self.jpeg_quality)
        if frame.depth.dtype.kind != "f" or frame.depth.ndim != 2:
            raise InputError(f"frame {i}: depth must be HxW float metres, got {frame.depth.dtype}")
        mm = np.clip(np.round(np.nan_to_num(frame.depth) * DEPTH_SHIFT), 0, 65535)
        write_image(self.root / DEPTH_DIR / f"{i}.png", mm.astype(np.uint16))
        write_matrix(self.root / POSE_DIR / f"{i}.txt", frame.pose)
        if frame.gt is not None:
            if self.label_space == "nyu40":
                gt = nyu40.check_label_image(frame.gt, f"frame {i} GT")
            elif frame.gt.dtype != np.uint16 or frame.gt.ndim != 2:
                raise InputError(f"frame {i}: raw ScanNet labels must be HxW uint16")
            else:
                gt = frame.gt
            write_image(self.root / LABEL_DIR / f"{i}.png", gt)

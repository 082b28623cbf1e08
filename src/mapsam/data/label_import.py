"""Another network's saved predictions as a label folder that ``mapsam run --labels-from`` takes.

The predictions are files found by patterns below a source folder, in which ``{id}`` stands
for the frame number (as ``mapsam import folder`` reads them) and ``{class}`` for a class name:

- probabilities, one image per class and frame (``masks/frame-{id}.{class}.png``: uint8 or
  uint16 PNG at full scale = 1, or a float ``.npy``), or one ``.npy`` array per frame
  holding every class (C x H x W, or H x W x C), channel c being class ``c``;
- label images of the network's ids (``pred/{id}.png``: uint8 / uint16 PNG or integer
  ``.npy``), which carry no confidence.

A class map (:mod:`mapsam.data.network_labels`) turns classes into NYU40 ids. Every tracked
frame of the scene needs its files, at the colour image's aspect ratio (any scale: they are
resized to the working size). Frames are converted into a hidden folder first and moved into
place only when all of them are done, so a bad file halfway leaves the old labels whole.
"""

from __future__ import annotations

import re
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np

from mapsam.camera import Size, format_size
from mapsam.config import option
from mapsam.data.importers.folder import ID, match_frames
from mapsam.data.label_folder import (
    confidence_path,
    frame_ids,
    label_path,
    read_confidence_image,
    write_labels,
)
from mapsam.data.network_labels import (
    channel_table,
    fuse_probabilities,
    id_table,
    map_label_ids,
    nyu40_id,
    read_class_map,
    resize_scores,
    softmax,
)
from mapsam.data.scannet import Scene
from mapsam.errors import InputError
from mapsam.io import make_dirs, read_single_channel
from mapsam.progress import progress

CLASS = "{class}"
STAGING_DIR = ".importing"


@dataclass
class LabelImportConfig:
    """What the network's files are and how its classes become NYU40."""

    classes: Path | None = option(
        None,
        "class map (required): one 'CLASS NYU40' pair a line (NYU40 as id or name; CLASS the "
        "network's channel / label id, or the {class} word of --probabilities), or JSON",
    )
    probabilities: str = option(
        "",
        "probability files: a pattern with {id} and {class} (one image per class: uint8/uint16 "
        "PNG at full scale = 1, or float .npy), or with {id} alone (one .npy of every class)",
    )
    labels: str = option(
        "", "label images of the network's ids: a pattern with {id} (PNG or integer .npy)"
    )
    channels_last: bool = option(False, "a --probabilities array is HxWxC, not CxHxW")
    scores: Literal["probabilities", "logits"] = option(
        "probabilities", "what --probabilities files hold; logits get a softmax over classes"
    )
    background: str = option(
        "",
        "NYU40 id or name that gets 1 - the largest class probability (for networks that "
        "score each object alone, without a background class)",
    )
    background_threshold: float = option(
        0.5,
        "with --background: pixels where no class's probability reaches this are background "
        "(0.5: where 1 - the largest is the most probable; or the network's own threshold)",
    )

    def validate(self) -> LabelImportConfig:
        if self.classes is None:
            raise InputError("--classes MAP is required (network class -> NYU40 pairs)")
        if bool(self.probabilities) == bool(self.labels):
            raise InputError("give exactly one of --probabilities PATTERN and --labels PATTERN")
        pattern = self.probabilities or self.labels
        if pattern.count(ID) != 1:
            raise InputError(f"pattern {pattern!r}: must hold {ID} exactly once")
        if pattern.count(CLASS) > (1 if self.probabilities else 0):
            raise InputError(f"pattern {pattern!r}: {CLASS} may stand once, in --probabilities")
        if self.background and self.labels:
            raise InputError("--background applies to --probabilities only")
        if not 0 < self.background_threshold <= 1:
            raise InputError(f"--background-threshold {self.background_threshold}: not in (0, 1]")
        return self


def read_array(path: Path, what: str) -> np.ndarray:
    """A ``.npy`` array (no pickled objects)."""
    if not path.is_file():
        raise InputError(f"{path}: file not found")
    try:
        return np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as e:
        raise InputError(f"{path}: not a readable .npy {what} ({e})") from None


def read_probability(path: Path) -> np.ndarray:
    """One class's probability image as float32 HxW."""
    if path.suffix == ".npy":
        array = read_array(path, "probability image")
        if array.ndim != 2 or array.dtype.kind != "f":
            raise InputError(
                f"{path}: expected an HxW float array, got {array.dtype} {array.shape}"
            )
        return array.astype(np.float32)
    return read_confidence_image(path)


def read_network_ids(path: Path) -> np.ndarray:
    """A label image of the network's ids, HxW integers."""
    if path.suffix == ".npy":
        array = read_array(path, "label image")
        if array.ndim != 2 or array.dtype.kind not in "iu":
            raise InputError(
                f"{path}: expected an HxW integer array, got {array.dtype} {array.shape}"
            )
        return array
    return read_single_channel(path, (np.uint8, np.uint16), "label image (network ids)")


class NetworkFiles:
    """The source's files for each frame, indexed and checked before anything is read."""

    def __init__(self, src: Path, cfg: LabelImportConfig) -> None:
        self.root = Path(src)
        if not self.root.is_dir():
            raise InputError(f"{self.root}: folder of network outputs not found")
        self.cfg = cfg.validate()
        self.map_file = Path(cfg.classes)
        self.class_map = read_class_map(self.map_file)
        self.background = nyu40_id(cfg.background, "--background") if cfg.background else None
        self.pattern = cfg.probabilities or cfg.labels
        self.per_class = CLASS in self.pattern
        self.ids = id_table(self.class_map, str(self.map_file)) if cfg.labels else {}
        if self.per_class:
            self._check_classes()
            self.digits = {c: self._match(self.pattern.replace(CLASS, c)) for c in self.class_map}
        else:
            self.digits = {"": self._match(self.pattern)}

    def _match(self, pattern: str) -> dict[int, str]:
        found = match_frames(self.root, pattern)
        if not found:
            raise InputError(f"{self.root}: no file matches {pattern!r}")
        return found

    def _check_classes(self) -> None:
        """Every ``{class}`` word on disk must be in the class map."""
        glob = self.pattern.replace(ID, "*").replace(CLASS, "*")
        regex = re.compile(
            re.escape(self.pattern).replace(re.escape(ID), r"\d+").replace(re.escape(CLASS), "(.+)")
        )
        for path in sorted(self.root.glob(glob)):
            m = regex.fullmatch(path.relative_to(self.root).as_posix())
            if m and m.group(1) not in self.class_map:
                raise InputError(
                    f"{path}: class {m.group(1)!r} is not in the class map {self.map_file}"
                )

    def frames(self) -> list[int]:
        """Frame ids that have every file."""
        return sorted(set.intersection(*(set(d) for d in self.digits.values())))

    def path(self, frame_id: int, key: str = "") -> Path:
        """The file of ``frame_id`` (and class ``key``); for a missing one, the name expected."""
        digits = self.digits[key]
        width = len(next(iter(digits.values())))
        written = digits.get(frame_id, str(frame_id).zfill(width))
        return self.root / self.pattern.replace(CLASS, key).replace(ID, written)

    def require(self, ids: list[int]) -> None:
        """An error naming the first file missing for one of ``ids``."""
        for key, digits in self.digits.items():
            missing = [i for i in ids if i not in digits]
            if missing:
                raise InputError(
                    f"{self.path(missing[0], key)}: not found: no network output for frame "
                    f"{missing[0]} ({len(missing)} of {len(ids)} frames missing)"
                )

    def _check_scores(self, scores: np.ndarray, path: Path) -> None:
        """Refuse NaN or infinite scores, and probabilities outside [0, 1] (logits given as
        probabilities would make every pixel the largest logit's class, silently)."""
        finite = np.isfinite(scores)
        if not finite.all():
            raise InputError(
                f"{path}: {int((~finite).sum())} scores are NaN or infinite; the network's "
                "output is broken there"
            )
        lo, hi = float(scores.min()), float(scores.max())
        if self.cfg.scores == "probabilities" and (lo < -1e-3 or hi > 1 + 1e-3):
            raise InputError(
                f"{path}: scores in [{lo:.3g}, {hi:.3g}], not probabilities in [0, 1]; if the "
                "files hold logits, give --scores logits"
            )

    def load(
        self, frame_id: int, size: Size, check: Callable[[np.ndarray, Path], None]
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """NYU40 labels and confidence (None for label images) of one frame at ``size``;
        ``check`` refuses an image of the wrong size."""
        if self.cfg.labels:
            path = self.path(frame_id)
            raw = read_network_ids(path)
            check(raw, path)
            labels = map_label_ids(raw, self.ids, str(path))
            return cv2.resize(labels, tuple(size), interpolation=cv2.INTER_NEAREST), None
        if self.per_class:
            keys = list(self.class_map)
            planes = []
            for key in keys:
                path = self.path(frame_id, key)
                planes.append(read_probability(path))
                check(planes[-1], path)
                if planes[-1].shape != planes[0].shape:
                    first, this = (format_size(p.shape[::-1]) for p in (planes[0], planes[-1]))
                    raise InputError(
                        f"{path}: {this}, but {self.path(frame_id, keys[0])} is {first}"
                    )
            scores, nyu_of = np.stack(planes), [self.class_map[k] for k in keys]
        else:
            path = self.path(frame_id)
            scores = read_array(path, "probability array")
            if scores.ndim != 3 or scores.dtype.kind != "f":
                raise InputError(
                    f"{path}: expected a 3-D float array, got {scores.dtype} {scores.shape}"
                )
            scores = np.moveaxis(scores, -1, 0) if self.cfg.channels_last else scores
            check(scores[0], path)
            nyu_of = channel_table(self.class_map, len(scores), str(path), self.map_file)
        self._check_scores(scores, path if not self.per_class else self.path(frame_id, keys[0]))
        scores = resize_scores(scores.astype(np.float32), size)
        if self.cfg.scores == "logits":
            scores = softmax(scores)
        return fuse_probabilities(scores, nyu_of, self.background, self.cfg.background_threshold)


def size_checker(scene: Scene) -> Callable[[np.ndarray, Path], None]:
    """Refuses an image that does not show the colour image's view (other aspect ratio)."""
    from mapsam.camera import check_same_aspect

    def check(image: np.ndarray, path: Path) -> None:
        check_same_aspect(
            (image.shape[1], image.shape[0]), scene.color_size, f"{path} vs the colour images"
        )

    return check


def publish(staging: Path, out: Path, ids: list[int]) -> None:
    """Move the converted frames from ``staging`` into ``out``; drop the files of frames the
    import no longer holds, and confidence the new labels do not have."""
    for i in sorted(set(ids) | set(frame_ids(out))):
        new_conf, new_label = confidence_path(staging, i), label_path(staging, i)
        if new_conf.exists():
            make_dirs(confidence_path(out, i).parent)
            new_conf.replace(confidence_path(out, i))
        else:
            confidence_path(out, i).unlink(missing_ok=True)
        if new_label.exists():
            new_label.replace(label_path(out, i))
        else:
            label_path(out, i).unlink(missing_ok=True)


def import_labels(scene: Scene, ids: list[int], files: NetworkFiles, out: Path) -> dict[str, Any]:
    """Convert the network's files of ``ids`` into the label folder ``out`` (which the caller
    owns and has locked); returns the summary."""
    files.require(ids)
    staging = Path(out) / STAGING_DIR
    if staging.exists():
        shutil.rmtree(staging)  # a killed import's; the caller holds the folder's lock
    check = size_checker(scene)
    try:
        for i in progress(ids, f"{scene.name}: import-labels"):
            labels, confidence = files.load(i, scene.working_size, check)
            write_labels(staging, i, labels, confidence)
        publish(staging, Path(out), ids)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return {
        "source": "import-labels",
        "network_outputs": str(files.root),
        "pattern": files.pattern,
        "kind": "labels" if files.cfg.labels else "probabilities",
        "classes": str(files.map_file),
        "class_map": files.class_map,
        "background": files.background,
        "background_threshold": files.cfg.background_threshold if files.background else None,
        "confidence": not files.cfg.labels,
        "working_size": format_size(scene.working_size),
        "scene": str(scene.root),
        "frames": len(ids),
        "frames_in_source": len(files.frames()),
    }

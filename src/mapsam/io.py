"""File reading and writing with clear errors and atomic replacement.

Every writer goes through :func:`atomic_path`: data lands in a temporary file beside the target
and is renamed over it only when complete, so an interrupted run never leaves a half-written
file that a resumed run would trust.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from mapsam.errors import InputError

_UMASK = os.umask(0)
os.umask(_UMASK)
cv2.setNumThreads(1)  # frames are small; thread start-up costs more than it saves on 2 cores


TEMP_PREFIX = ".mapsam-tmp-"
"""Temporary files are ``.mapsam-tmp-<pid>.<name>.<random><suffix>``: the pid says whether the
process that writes one is still alive, so a later run can remove those a kill left behind."""


def pid_alive(pid: int) -> bool:
    """Whether a process with this id exists on this machine."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # it exists, under another user
    return True


WRITE_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EROFS, errno.EIO)
"""OSErrors of writing a file's data (a full disk, a quota, ...): the file is not replaced."""
NOTHING_LOST = (
    "nothing was lost: every file is written to a temporary file and renamed over the old one "
    "only when complete, so the files already there are whole; {fix} and run the command "
    "again, it resumes"
)
_FIX = {errno.EROFS: "the file system is read-only: write to another --out",
        errno.EIO: "the disk reported an input/output error: check it"}  # fmt: skip


def not_written(path: str | Path | None, reason: str, code: int | None = None) -> InputError:
    """A file's data could not be written (a full disk, a read-only file system, ...): says
    which file, why, that nothing was lost, and what to do."""
    fix = _FIX.get(code, "free space") if code is not None else "free space"
    where = f"{path}: could not be written" if path else "a file could not be written"
    return InputError(f"{where} ({reason}); {NOTHING_LOST.format(fix=fix)}")


def output_error(path: Path, e: OSError) -> InputError:
    """An OSError of writing as an InputError that names the path and says what is wrong."""
    if isinstance(e, NotADirectoryError | FileExistsError):
        broken = (p for p in (path, *path.parents) if p.is_symlink() and not p.exists())
        dangling = next(broken, None)
        if dangling is not None:
            return InputError(
                f"{path}: cannot write here: {dangling} is a symbolic link to "
                f"{os.readlink(dangling)}, which does not exist"
            )
        return InputError(f"{path}: cannot write here: a file stands where a folder is expected")
    if e.errno in WRITE_ERRNOS:
        return not_written(path, e.strerror or str(e), e.errno)
    return InputError(f"{path}: cannot write here ({e.strerror or e})")


def make_dirs(folder: str | Path) -> Path:
    """``mkdir -p`` whose failures (a file in the way, no permission) are InputErrors."""
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise output_error(folder, e) from None
    return folder


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path to write to; it replaces ``path`` when the block succeeds."""
    path = Path(path)
    make_dirs(path.parent)
    try:
        fd, tmp = tempfile.mkstemp(
            prefix=f"{TEMP_PREFIX}{os.getpid()}.{path.stem}.", suffix=path.suffix, dir=path.parent
        )
    except OSError as e:
        raise output_error(path, e) from None
    os.close(fd)
    try:
        try:
            yield Path(tmp)
        except OSError as e:
            if e.errno not in WRITE_ERRNOS:
                raise
            raise output_error(path, e) from None  # a full disk: say which file, and that ...
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600; outputs are ordinary files
        try:
            os.replace(tmp, path)
        except OSError as e:
            raise output_error(path, e) from None
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def remove_stale_temporaries(folder: str | Path, recursive: bool = True) -> list[Path]:
    """Delete, in ``folder`` (and its sub-folders), the temporary files of processes that no
    longer run (killed mid-write); returns what was removed. Live processes' files stay."""
    removed = []
    for root, dirs, files in os.walk(folder):
        if not recursive:
            dirs.clear()
        for name in files:
            if not name.startswith(TEMP_PREFIX):
                continue
            pid = name[len(TEMP_PREFIX) :].split(".", 1)[0]
            if pid.isdigit() and not pid_alive(int(pid)):
                path = Path(root, name)
                path.unlink(missing_ok=True)
                removed.append(path)
    return removed


def write_image(path: str | Path, image: np.ndarray, jpeg_quality: int = 95) -> None:
    """Write an RGB (HxWx3 uint8) or single-channel (uint8 / uint16) image; format from suffix."""
    path = Path(path)
    if image.ndim == 3:
        image = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2BGR)
    params = [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality] if path.suffix in (".jpg", ".jpeg") else []
    with atomic_path(path) as tmp:
        ok, buf = cv2.imencode(path.suffix, image, params)
        if not ok:
            raise InputError(f"{path}: could not encode a {image.dtype} {image.shape} image")
        tmp.write_bytes(buf.tobytes())


PNG_START, PNG_END = b"\x89PNG\r\n\x1a\n", b"IEND\xaeB`\x82"
JPEG_START, JPEG_END = b"\xff\xd8", b"\xff\xd9"
TAIL_BYTES = 64
"""A JPEG's end-of-image marker may be followed by a few bytes of padding."""


def check_image_end(path: Path, head: bytes, tail: bytes) -> None:
    """InputError when a PNG or JPEG file ends before its format's end marker (a copy or a
    download cut short): decoders fill the missing rows with grey and say nothing. A file that
    does not start like its format is left to the decoder (not an image at all)."""
    if head.startswith(JPEG_START) and JPEG_END not in tail[-TAIL_BYTES:]:
        raise InputError(f"{path}: truncated JPEG (no end-of-image marker): the file is cut short")
    if head.startswith(PNG_START) and not tail.endswith(PNG_END):
        raise InputError(f"{path}: truncated PNG (no IEND chunk): the file is cut short")


def image_file_size(path: str | Path) -> tuple[int, int]:
    """Width and height from an image file's header, once the file is known to be whole; no
    decoding, so that every frame of a scene can be checked before any work."""
    from PIL import Image, UnidentifiedImageError

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: file not found")
    with path.open("rb") as f:
        head = f.read(len(PNG_START))
        end = f.seek(0, os.SEEK_END)
        f.seek(max(0, end - TAIL_BYTES))
        tail = f.read()
    if end == 0:
        raise InputError(f"{path}: not a readable image (empty file)")
    check_image_end(path, head, tail)
    try:
        with Image.open(path) as image:
            return image.size
    except (UnidentifiedImageError, OSError, ValueError) as e:
        raise InputError(f"{path}: not a readable image ({e})") from None


def _read(path: Path, flags: int) -> np.ndarray:
    if not path.is_file():
        raise InputError(f"{path}: file not found")
    data = np.fromfile(path, dtype=np.uint8)
    if data.size:
        check_image_end(path, data[: len(PNG_START)].tobytes(), data[-TAIL_BYTES:].tobytes())
    image = cv2.imdecode(data, flags) if data.size else None
    if image is None:
        raise InputError(f"{path}: not a readable image (empty or corrupt)")
    return image


def read_rgb(path: str | Path) -> np.ndarray:
    """Read a colour image as HxWx3 uint8 RGB."""
    image = _read(Path(path), cv2.IMREAD_COLOR)
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def read_single_channel(path: str | Path, dtypes: tuple[type, ...], what: str) -> np.ndarray:
    """Read a one-channel image whose dtype must be one of ``dtypes`` (e.g. uint16 depth)."""
    path = Path(path)
    image = _read(path, cv2.IMREAD_UNCHANGED)
    if image.ndim != 2:
        raise InputError(f"{path}: {what} must be a single-channel image, got shape {image.shape}")
    if image.dtype not in dtypes:
        names = " or ".join(np.dtype(d).name for d in dtypes)
        raise InputError(f"{path}: {what} must be {names}, got {image.dtype}")
    return image


def read_numbers(path: str | Path, what: str) -> np.ndarray:
    """Read the whitespace-separated numbers of a text file, flat, as float64."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: {what} file not found")
    try:
        return np.array(path.read_text().split(), dtype=np.float64)
    except (ValueError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: {what} does not parse as numbers ({e})") from None


def read_matrix(path: str | Path, shape: tuple[int, int], what: str) -> np.ndarray:
    """Read a whitespace-separated text matrix (ScanNet poses and intrinsics)."""
    path = Path(path)
    values = read_numbers(path, what)
    if values.size != shape[0] * shape[1]:
        raise InputError(
            f"{path}: {what} must hold {shape[0]}x{shape[1]} numbers, found {values.size}"
        )
    return values.reshape(shape)


def write_matrix(path: str | Path, matrix: np.ndarray) -> None:
    """Write a text matrix with the shortest digits that read back to the same floats."""
    rows = (" ".join(repr(float(x)) for x in row) for row in np.atleast_2d(matrix))
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(rows) + "\n")


def write_bytes(path: str | Path, data: bytes) -> None:
    """Write a file (a PNG figure, ...) atomically."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_text(path: str | Path, text: str) -> None:
    """Write a text file (a report, ...) atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_json(path: str | Path, obj: Any) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=2, sort_keys=False) + "\n")


def file_sha256(path: str | Path) -> str:
    """The sha256 of a file's bytes, read in 1 MiB chunks."""
    h = hashlib.sha256()
    with Path(path).open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def read_json(path: str | Path, what: str = "JSON file") -> dict[str, Any]:
    """The JSON object in ``path``; InputError naming the file when it is missing, not JSON, or
    not an object."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: {what} not found")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: {what} is not valid JSON ({e})") from None
    if not isinstance(data, dict):  # every file mapsam reads is an object
        raise InputError(f"{path}: {what} must be a JSON object, found {type(data).__name__}")
    return data

"""Output folders that mapsam owns: a marker with the folder's identity, one writer at a time.

mapsam writes into a folder only when it created it, or when the folder carries its marker
(``.mapsam.json``: the kind of folder, a random id, when it was made). A non-empty folder
without the marker holds someone else's files, and is refused rather than written over. While
a command writes, it holds an exclusive lock (``.mapsam.lock``: an ``flock`` on the file, which
names the holding process): a second command on the same folder stops with an error naming the
holder. The kernel drops the lock when its process dies, so a lock left by a kill is stale and
is taken over; so are the temporary files such a kill left behind.
"""

from __future__ import annotations

import contextlib
import datetime
import fcntl
import json
import os
import shlex
import sys
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mapsam.errors import InputError
from mapsam.io import make_dirs, output_error, read_json, remove_stale_temporaries, write_json

MARKER_FILE = ".mapsam.json"
LOCK_FILE = ".mapsam.lock"
ADOPTABLE_KINDS = ("run", "adapt")
"""Kinds whose commands take ``--adopt`` (older mapsam versions made such folders unmarked)."""


def _now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


@dataclass(frozen=True)
class LegacyRecord:
    """The record file an older mapsam left in a folder of a kind, and the keys it always held:
    what ``--adopt`` checks before it takes an unmarked folder over."""

    name: str
    keys: tuple[str, ...]

    def missing(self, folder: Path) -> list[str] | None:
        """The keys ``folder``'s record lacks (empty when it is one), None when it is not a
        JSON object at all."""
        try:
            record = json.loads((folder / self.name).read_text())
        except (OSError, ValueError):
            return None
        return [k for k in self.keys if k not in record] if isinstance(record, dict) else None


ADOPT_HINT = "a folder an older mapsam made (no marker yet) is taken over with --adopt"


def claim(
    folder: str | Path, kind: str, legacy_record: LegacyRecord | None = None
) -> dict[str, Any]:
    """Make ``folder`` (or take it over) as a mapsam ``kind`` folder; returns its marker.

    Refuses a file, a folder of another kind, and a non-empty folder without the marker.
    ``legacy_record`` is given only when the user asked to adopt such a folder (``--adopt``):
    it is then taken over if it holds that record file with the keys an older mapsam wrote.
    """
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise InputError(f"{folder}: is a file; the output must be a folder")
    marker = folder / MARKER_FILE
    if marker.is_file():
        record = read_json(marker, "mapsam folder marker")
        if record.get("kind") != kind:
            raise InputError(
                f"{folder}: a mapsam {record.get('kind')} folder, not a {kind} folder; "
                "choose another folder"
            )
        return record
    if folder.is_dir() and any(folder.iterdir()):
        if legacy_record is None:
            raise InputError(
                f"{folder}: not empty and not a mapsam {kind} folder (no {MARKER_FILE}); mapsam "
                "does not write over files it did not make: choose a new or empty folder"
                + (f"; {ADOPT_HINT}" if kind in ADOPTABLE_KINDS else "")
            )
        missing = legacy_record.missing(folder)
        if missing is None:
            raise InputError(
                f"{folder}: --adopt takes over only a folder an older mapsam made, and this one "
                f"holds no {legacy_record.name}; choose a new or empty folder"
            )
        if missing:
            raise InputError(
                f"{folder / legacy_record.name}: not a record mapsam wrote (no "
                f"{', '.join(missing)}), so {folder} is not taken over; choose a new or empty "
                "folder"
            )
        print(f"notice: {folder}: adopted as a {kind} folder (--adopt)", file=sys.stderr)
    make_dirs(folder)
    record = {"kind": kind, "id": uuid.uuid4().hex, "created": _now()}
    write_json(marker, record)
    return record


class FolderLock:
    """An exclusive lock on a folder, held from :meth:`acquire` to :meth:`release`."""

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)
        self.path = self.folder / LOCK_FILE
        self._fd: int | None = None

    def _open_locked(self) -> int:
        while True:
            try:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            except OSError as e:
                raise output_error(self.path, e) from None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = _read_holder(fd)
                os.close(fd)
                raise InputError(
                    f"{self.folder}: in use by process {holder.get('pid', '?')} "
                    f"({holder.get('command', 'mapsam')}, since {holder.get('started', '?')}); "
                    "wait for it to finish or write into another folder"
                ) from None
            try:
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False  # its holder released and removed it between our open and flock
            if same:
                return fd
            os.close(fd)

    def acquire(self) -> FolderLock:
        fd = self._open_locked()
        stale = _read_holder(fd)
        if stale.get("pid"):
            print(
                f"notice: {self.path}: taking over the lock of process {stale['pid']}, "
                "which stopped without releasing it",
                file=sys.stderr,
            )
        holder = {"pid": os.getpid(), "command": shlex.join(sys.argv)[:200], "started": _now()}
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(holder).encode(), 0)
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is None:
            return
        self.path.unlink(missing_ok=True)
        os.close(self._fd)
        self._fd = None


def _read_holder(fd: int) -> dict[str, Any]:
    try:
        record = json.loads(os.pread(fd, 4096, 0) or b"{}")
    except ValueError:
        return {}
    return record if isinstance(record, dict) else {}


@contextlib.contextmanager
def owned_folder(
    folder: str | Path, kind: str, legacy_record: LegacyRecord | None = None
) -> Iterator[dict[str, Any]]:
    """Claim ``folder`` (see :func:`claim`), lock it, and clear temporary files a killed run
    left in it; yields the marker. The lock is released when the block ends. A folder this
    call made is removed again when the block fails before writing anything into it, so a
    refused command leaves no marker-only folder behind."""
    folder = Path(folder)
    made = [p for p in (folder, *folder.parents) if not p.exists()]  # deepest first
    fresh = bool(made) or (folder.is_dir() and not any(folder.iterdir()))
    claim(folder, kind, legacy_record)
    lock = FolderLock(folder).acquire()
    try:
        marker = claim(folder, kind)  # read again, now that no one else writes
        remove_stale_temporaries(folder)
        yield marker
    except BaseException:
        lock.release()
        if fresh and {p.name for p in folder.iterdir()} <= {MARKER_FILE}:
            (folder / MARKER_FILE).unlink(missing_ok=True)
            for made_here in made:
                with contextlib.suppress(OSError):  # another process wrote into it meanwhile
                    made_here.rmdir()
        raise
    finally:
        lock.release()


LEDGER_FILE = ".mapsam-written.json"
"""In a folder mapsam does not own, the names of the files it wrote there (``--out FILE``)."""


def _ledger(folder: Path) -> dict[str, Any]:
    path = folder / LEDGER_FILE
    try:
        record = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return record if isinstance(record, dict) else {}


def claim_files(paths: dict[Path, Callable[[Path], bool] | None], command: str) -> list[Path]:
    """Let ``command`` write the single files ``paths`` into folders it does not own: each must
    be new, one a mapsam command recorded writing there (``.mapsam-written.json`` beside it),
    or one its predicate shows by its content to be mapsam's (an older mapsam wrote it before
    the record existed). Anything else is refused, naming the file, before a byte is written;
    the files are then recorded as this command's. Returns the paths."""
    theirs = []
    for path, is_ours in paths.items():
        if path.is_dir():
            raise InputError(f"{path}: is a folder; give the file to write")
        recorded = path.name in _ledger(path.parent)
        if path.exists() and not recorded and (is_ours is None or not is_ours(path)):
            theirs.append(path)
    if theirs:
        names = ", ".join(str(p) for p in theirs)
        raise InputError(
            f"{names}: exists and was not written by mapsam, so it is not replaced: move it "
            "away or choose another --out"
        )
    for folder in {p.parent for p in paths}:
        ledger = _ledger(folder)
        ledger.update({p.name: command for p in paths if p.parent == folder})
        write_json(folder / LEDGER_FILE, ledger)
    return list(paths)


def json_with(*keys: str) -> Callable[[Path], bool]:
    """A predicate of :func:`claim_files`: the file is a JSON object holding ``keys``."""

    def check(path: Path) -> bool:
        try:
            record = json.loads(path.read_text())
        except (OSError, ValueError):
            return False
        return isinstance(record, dict) and all(k in record for k in keys)

    return check

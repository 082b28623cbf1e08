"""A stage's output folder that knows what produced it, so runs reuse and resume safely.

Each folder holds ``stage.json``: the parameters that determine its content (including those of
the stages it was computed from, and fingerprints of the scene files it read), whether it is
complete, the frames computed under those parameters and the time they took over every session.
A folder with the same parameters but not complete was interrupted: its recorded frames are kept
and only the others are computed. A folder whose parameters differ is stale: nothing is deleted
first; every frame is computed again and replaces its file atomically, and when the stage
completes the stale frames it did not recompute are removed (files mapsam wrote, which
``stage.json`` lists). A folder without ``stage.json`` that holds files is not mapsam's and is
refused.
"""

from __future__ import annotations

import hashlib
import json
import sys
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, Protocol

from mapsam.data.fingerprint import file_blake2b
from mapsam.errors import InputError
from mapsam.io import make_dirs, read_json, write_json

STAGE_FILE = "stage.json"
OWN_PREFIX = ".mapsam"
"""mapsam's own files in a folder: its marker, lock, hash cache and temporary files."""
FLUSH_SECONDS = 1.0
"""How often progress is written to ``stage.json`` (frames not yet recorded are redone)."""


def is_complete(folder: str | Path, key: str) -> bool:
    """Whether ``folder`` holds a complete stage computed with the parameters of ``key``."""
    f = Path(folder) / STAGE_FILE
    rec = read_json(f, "stage record") if f.exists() else None
    return rec is not None and rec.get("key") == key and bool(rec.get("complete"))


def changed_files(folder: str | Path) -> list[Path]:
    """The files of a complete stage whose content is not what it recorded when it finished
    (edited, replaced or gone since); empty for a stage that recorded none."""
    folder = Path(folder)
    f = folder / STAGE_FILE
    content = (read_json(f, "stage record") if f.exists() else {}).get("content", {})
    return [
        folder / name
        for name, digest in content.items()
        if not (folder / name).is_file() or file_blake2b(folder / name) != digest
    ]


def check_stage_folder(folder: str | Path) -> None:
    """Refuse a stage folder that holds files but no ``stage.json``: mapsam did not write
    them, and does not replace them (mapsam's own ``.mapsam*`` files, such as an owned folder's
    marker and lock, do not count: a command's output folder, such as ``mapsam refine``'s, may
    be its stage folder)."""
    folder = Path(folder)
    if (
        not (folder / STAGE_FILE).exists()
        and folder.is_dir()
        and any(not p.name.startswith(OWN_PREFIX) for p in folder.iterdir())
    ):
        raise InputError(
            f"{folder}: holds files but no {STAGE_FILE}, so mapsam did not write them and "
            "will not replace them; move them out of the run folder"
        )


def params_key(params: dict[str, Any]) -> str:
    """A short stable hash of JSON-ready parameters."""
    text = json.dumps(params, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:12]


class FrameLog(Protocol):
    """Where a per-frame stage reports its finished frames: a :class:`StageDir` or a
    :class:`Tally`."""

    def record(
        self, ids: Iterable[int], seconds: float, totals: dict[str, float] | None = None
    ) -> None: ...

    def timing(self) -> dict[str, Any]: ...

    @property
    def totals(self) -> dict[str, float]: ...


def frame_timing(frames: int, seconds: float) -> dict[str, Any]:
    """The timing part of a per-frame stage's summary."""
    return {
        "frames_computed": frames,
        "seconds": seconds,
        "seconds_per_frame": seconds / frames if frames else None,
    }


def add_totals(into: dict[str, float], totals: dict[str, float] | None) -> None:
    for k, v in (totals or {}).items():
        into[k] = into.get(k, 0.0) + v


class Tally:
    """A :class:`FrameLog` in memory, for a one-stage command: this session's frames only."""

    def __init__(self) -> None:
        self.frames: set[int] = set()
        self.seconds = 0.0
        self._totals: dict[str, float] = {}

    def record(
        self, ids: Iterable[int], seconds: float, totals: dict[str, float] | None = None
    ) -> None:
        self.frames.update(ids)
        self.seconds += seconds
        add_totals(self._totals, totals)

    def timing(self) -> dict[str, Any]:
        return frame_timing(len(self.frames), self.seconds)

    @property
    def totals(self) -> dict[str, float]:
        return dict(self._totals)


class StageDir:
    """``frame_files(i)`` lists the files a per-frame stage writes for frame ``i``; ``files``
    those of a stage that writes one result (a map). Reuse checks content: a file edited or
    replaced since the stage recorded it is computed again (its frame, or the whole stage)."""

    def __init__(
        self,
        path: str | Path,
        params: dict[str, Any],
        frame_files: Callable[[int], Iterable[Path]] | None = None,
        files: Iterable[Path] = (),
    ) -> None:
        self.path = Path(path)
        self.params = params
        self.key = params_key(params)
        self.frame_files = frame_files
        self.files = list(files)
        self._changed: list[Path] | None = None
        self._state: dict[str, Any] | None = None
        self._done: set[int] = set()  # frames computed under these parameters
        self._written: set[int] = set()  # frames whose files mapsam wrote here, any parameters
        self._flushed = 0.0

    def _record(self) -> dict[str, Any] | None:
        f = self.path / STAGE_FILE
        return read_json(f, "stage record") if f.exists() else None

    @property
    def complete(self) -> bool:
        if self._state is None:
            return is_complete(self.path, self.key) and not self.changed()
        return bool(self._state["complete"])

    def changed(self) -> list[Path]:
        """The files of this complete stage that differ from what it recorded (hashed once)."""
        if self._changed is None:
            self._changed = changed_files(self.path) if is_complete(self.path, self.key) else []
        return self._changed

    def begin(self) -> bool:
        """Prepare the folder; returns True when the stage is already complete (nothing to do)."""
        rec = self._record()
        if rec is not None and rec.get("key") == self.key:
            self._state = rec
            self._done, self._written = set(rec.get("done", [])), set(rec.get("written", []))
            changed = self.changed()
            if changed:
                self._redo(changed)
            return bool(self._state["complete"])
        if rec is None:
            check_stage_folder(self.path)
        make_dirs(self.path)
        old = rec or {}
        self._done, self._written = set(), set(old.get("written", [])) | set(old.get("done", []))
        self._state = {
            "key": self.key,
            "complete": False,
            "params": self.params,
            "seconds": 0.0,
            "totals": {},
        }
        self._write()
        return False

    def _redo(self, changed: list[Path]) -> None:
        """Mark what ``changed`` belongs to as not computed: its frames, or every frame when a
        stage-wide file changed; say so."""
        names = {p.name for p in changed}
        if self.frame_files is None or names & {p.name for p in self.files}:
            self._done = set()
        else:
            changed_set = set(changed)
            self._done = {i for i in self._done if not changed_set & set(self.frame_files(i))}
        self._state["complete"] = False
        shown = ", ".join(sorted(names)[:3]) + (" ..." if len(names) > 3 else "")
        print(
            f"notice: {self.path}: {len(changed)} file(s) differ from what mapsam wrote "
            f"({shown}: edited or replaced since); computing them again",
            file=sys.stderr,
        )  # stage.json is rewritten as the frames are: until then it describes what is there

    def _write(self) -> None:
        self._state.update(done=sorted(self._done), written=sorted(self._written))
        write_json(self.path / STAGE_FILE, self._state)
        self._flushed = time.perf_counter()

    def todo(self, ids: Iterable[int]) -> list[int]:
        """The frames of ``ids`` not computed under these parameters (or whose files are gone)."""
        files = self.frame_files or (lambda i: ())
        return [i for i in ids if i not in self._done or not all(f.exists() for f in files(i))]

    def record(
        self, ids: Iterable[int], seconds: float, totals: dict[str, float] | None = None
    ) -> None:
        """Frames ``ids`` are written, in ``seconds``; ``totals`` add up per-stage counters."""
        state = self._state
        self._done.update(ids)
        self._written.update(ids)
        state["seconds"] += seconds
        add_totals(state["totals"], totals)
        if time.perf_counter() - self._flushed >= FLUSH_SECONDS:
            self._write()

    def timing(self) -> dict[str, Any]:
        """Frames computed under these parameters and their time, over every session."""
        return frame_timing(len(self._done), self._state["seconds"])

    @property
    def totals(self) -> dict[str, float]:
        return dict(self._state["totals"])

    def finish(self, summary: dict[str, Any] | None = None) -> dict[str, Any]:
        """Mark complete with ``summary``; removes stale frames' files (see the module) and
        records the content hash of every image it keeps, so that a later edit is found (not of
        JSON records, which hold timings and so differ from run to run)."""
        if self.frame_files is not None:
            for i in self._written - self._done:
                for f in self.frame_files(i):
                    f.unlink(missing_ok=True)
            kept = [f for i in sorted(self._done) for f in self.frame_files(i)
                    if f.suffix != ".json" and f.exists()]  # fmt: skip
        else:
            kept = []
        kept += [f for f in self.files if f.exists()]
        self._state["content"] = {str(f.relative_to(self.path)): file_blake2b(f) for f in kept}
        self._written, self._changed = set(self._done), []
        self._state.update(complete=True, summary=summary or {})
        self._write()
        return self._state["summary"]

    @property
    def summary(self) -> dict[str, Any]:
        rec = self._state or self._record()
        return (rec or {}).get("summary", {})

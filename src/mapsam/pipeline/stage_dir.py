"""A stage's output folder that knows what produced it, so runs reuse and resume safely.

Each folder holds ``stage.json``: the parameters that determine its content (including those of
the stages it was computed from) and whether it is complete. A folder whose parameters differ
from the ones asked for is stale and is emptied before work starts; a folder with the same
parameters but not complete was interrupted, and its per-frame files (each written atomically,
so never half-written) are kept and only the missing frames are computed.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path
from typing import Any

from mapsam.io import read_json, write_json

STAGE_FILE = "stage.json"


def params_key(params: dict[str, Any]) -> str:
    """A short stable hash of JSON-ready parameters."""
    text = json.dumps(params, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:12]


class StageDir:
    def __init__(self, path: str | Path, params: dict[str, Any]) -> None:
        self.path = Path(path)
        self.params = params
        self.key = params_key(params)

    def _record(self) -> dict[str, Any] | None:
        f = self.path / STAGE_FILE
        return read_json(f, "stage record") if f.exists() else None

    @property
    def complete(self) -> bool:
        rec = self._record()
        return rec is not None and rec.get("key") == self.key and rec.get("complete", False)

    def begin(self) -> bool:
        """Prepare the folder; returns True when the stage is already complete (nothing to do)."""
        rec = self._record()
        if rec is not None and rec.get("key") == self.key:
            return bool(rec.get("complete"))
        if self.path.exists():
            shutil.rmtree(self.path)
        self.path.mkdir(parents=True)
        write_json(
            self.path / STAGE_FILE, {"key": self.key, "complete": False, "params": self.params}
        )
        return False

    def finish(self, summary: dict[str, Any] | None = None) -> None:
        write_json(
            self.path / STAGE_FILE,
            {"key": self.key, "complete": True, "params": self.params, "summary": summary or {}},
        )

    @property
    def summary(self) -> dict[str, Any]:
        rec = self._record()
        return (rec or {}).get("summary", {})

"""Saving and loading a map exactly: one .npz (written atomically) holding the config, the
block coordinates in slot order and every per-voxel field, so a loaded map renders bit for bit
like the saved one.

This module knows the file, not the map: it reads and writes a :class:`StoredMap`, and
:class:`~mapsam.mapping.semantic_map.SemanticMap` turns its voxels into one and back."""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mapsam.config import from_args, to_dict
from mapsam.errors import InputError
from mapsam.io import atomic_path
from mapsam.mapping.config import MapConfig

FORMAT = "mapsam-semantic-map/1"
SUFFIX = ".npz"
FIELD_PREFIX = "field_"
"""Before each per-voxel field's name among the file's arrays (beside ``meta`` and ``coords``)."""


RECORD_KIND = "mapsam map record"
"""The ``record`` of the .json that ``mapsam map`` writes beside a map."""


def mesh_and_record(path: Path) -> tuple[Path, Path]:
    """The mesh (.ply) and the run record (.json) that ``mapsam map`` writes beside ``path``."""
    return path.with_suffix(".ply"), path.with_suffix(".json")


def file_stamp(path: Path) -> dict[str, int]:
    """Size and modification time: what tells a file mapsam wrote from one put in its place."""
    st = path.stat()
    return {"size": st.st_size, "mtime_ns": st.st_mtime_ns}


def _map_record(path: Path) -> dict | None:
    """The record beside the map ``path`` when mapsam wrote it, else None."""
    _, record_path = mesh_and_record(path)
    try:
        record = json.loads(record_path.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(record, dict):
        return None
    older = {"map", "mesh", "config", "counters"} <= record.keys()  # before RECORD_KIND
    return record if record.get("record") == RECORD_KIND or older else None


def recorded_mesh(path: Path) -> Path | None:
    """The mesh beside the map ``path`` when it is the one the last ``mapsam map`` wrote there
    (its record names it, with the size and time it had), else None."""
    mesh, _ = mesh_and_record(path)
    record = _map_record(path)
    if record is None or not mesh.is_file() or not record.get("mesh"):
        return None
    if Path(record["mesh"]).name != mesh.name:
        return None
    stamp = record.get("mesh_stamp")
    return mesh if stamp is None or stamp == file_stamp(mesh) else None


def check_map_target(path: Path, mesh: bool = True) -> Path:
    """``path`` if a map may be written there: it ends in .npz (the mesh and the record go
    beside it as .ply and .json, so any other name would have them overwrite the map), it is
    not a folder or a file that is not a mapsam map, and the record and (with ``mesh``) the
    mesh beside it are absent or the ones ``mapsam map`` wrote: a user's room.json or room.ply
    is never replaced."""
    mesh_path, record_path = mesh_and_record(path)
    if path.suffix != SUFFIX:
        raise InputError(
            f"{path}: the map file must end in {SUFFIX} (its mesh and record are written beside "
            f"it as {mesh_path.name} and {record_path.name})"
        )
    if path.is_dir():
        raise InputError(f"{path}: is a folder; give the map file to write")
    if path.exists():
        load_meta(path)  # raises unless it is a map mapsam wrote, which may be replaced
    theirs = []
    if record_path.exists() and _map_record(path) is None:
        theirs.append(record_path)
    if mesh and mesh_path.exists() and recorded_mesh(path) is None:
        theirs.append(mesh_path)
    if theirs:
        names = " and ".join(str(p) for p in theirs)
        raise InputError(
            f"{names}: not written by mapsam map for {path.name} (no record of it), so not "
            "replaced: move it away or choose another --out"
        )
    return path


@dataclass
class StoredMap:
    """What a map file holds, as numpy arrays on the CPU."""

    config: MapConfig
    counters: dict[str, int]
    scene_id: str | None
    box: tuple[list[int], list[int]]
    """The block index's (origin, dims): ray casting works relative to it."""
    coords: np.ndarray
    """(N, 3) int64 block coordinates in slot order."""
    fields: dict[str, np.ndarray]
    """Each per-voxel field, (N, R^3, ...); the map checks them against its own fields."""


def save_map(stored: StoredMap, path: str | Path) -> None:
    """Write ``stored`` atomically: a save cut short leaves the old map in place."""
    origin, dims = stored.box
    meta = {
        "format": FORMAT,
        "config": to_dict(stored.config),
        "counters": stored.counters,
        "scene_id": stored.scene_id,
        "index_origin": origin,
        "index_dims": dims,
    }
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.savez(
            f,
            meta=np.array(json.dumps(meta)),
            coords=stored.coords,
            **{FIELD_PREFIX + name: a for name, a in stored.fields.items()},
        )


def _read_npz(path: Path, names: tuple[str, ...] | None = None) -> dict[str, np.ndarray]:
    if not path.is_file():
        raise InputError(f"{path}: map file not found")
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files if names is None or k in names}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        raise InputError(f"{path}: not a mapsam map (.npz) ({e or type(e).__name__})") from None


def _meta(path: Path, files: dict[str, np.ndarray]) -> dict:
    if "meta" not in files:
        raise InputError(f"{path}: not a mapsam map (missing meta / coords)")
    try:
        meta = json.loads(str(files["meta"]))
    except ValueError:
        meta = None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        found = meta.get("format") if isinstance(meta, dict) else None
        raise InputError(f"{path}: map format {found!r}, expected {FORMAT!r}")
    return meta


def load_meta(path: str | Path) -> dict:
    """The map's metadata (format, config, counters) without reading its voxels."""
    path = Path(path)
    return _meta(path, _read_npz(path, ("meta",)))


def load_map(path: str | Path) -> StoredMap:
    """The arrays of a map file, checked as far as the file alone allows (format, config); the
    map built from them checks the fields against that config."""
    path = Path(path)
    files = _read_npz(path)
    if "meta" not in files or "coords" not in files:
        raise InputError(f"{path}: not a mapsam map (missing meta / coords)")
    meta = _meta(path, files)
    return StoredMap(
        config=from_args(MapConfig, meta["config"]),
        counters=meta.get("counters", {}),
        scene_id=meta.get("scene_id"),
        box=(meta.get("index_origin", [0, 0, 0]), meta.get("index_dims", [0, 0, 0])),
        coords=files["coords"],
        fields={
            k.removeprefix(FIELD_PREFIX): a for k, a in files.items() if k.startswith(FIELD_PREFIX)
        },
    )

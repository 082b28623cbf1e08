"""What a scene's files are: fingerprints that cached stages key on, and the scene's stable id.

Colour images are fingerprinted by their content (blake2b of the bytes), so that a new image is
noticed even when it keeps the old one's size and modification time (re-encoded, padded, or
``touch -r``). Hashes are cached (:data:`HASH_CACHE`, in the output folder, never the scene's)
under each file's size, modification time, inode and change time: a file the system says is
unchanged is not read again, and ``ctime`` changes on every write, whatever ``mtime`` says.
Depth images are fingerprinted by name, size and modification time; poses and intrinsics,
small text files, by their content. Replacing a frame's colour image therefore changes
``color``, a fixed pose changes ``poses``, and a stage keyed on them is computed again.

A scene's id says which scene a run's outputs belong to, whatever its folder is called: the
``scene_id`` of its ``mapsam.json`` when it names one, else a hash of its poses and intrinsics
(its trajectory, which a copy or a renamed folder keeps and another room does not share).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

from mapsam.data.scannet import COLOR_DIR, DEPTH_DIR, INTRINSIC_COLOR, POSE_DIR, Scene
from mapsam.io import write_json


def _files(folder: Path, suffix: str | None = None) -> list[Path]:
    if not folder.is_dir():
        return []
    return sorted(
        p
        for p in folder.iterdir()
        if p.is_file() and not p.name.startswith(".") and suffix in (None, p.suffix)
    )


def stat_digest(folder: Path) -> str:
    """Hash of every file's name, size and modification time (ns) in ``folder``."""
    h = hashlib.sha256()
    for p in _files(folder):
        st = p.stat()
        h.update(f"{p.name}\t{st.st_size}\t{st.st_mtime_ns}\n".encode())
    return h.hexdigest()[:16]


def content_digest(folder: Path) -> str:
    """Hash of every file's name and bytes in ``folder``."""
    h = hashlib.sha256()
    for p in _files(folder):
        data = p.read_bytes()
        h.update(f"{p.name}\t{len(data)}\n".encode())
        h.update(data)
    return h.hexdigest()[:16]


HASH_CACHE = ".mapsam-hashes.json"
"""The content hashes of a scene's colour images with the stat they had, in an output folder."""


def _stamp(path: Path) -> list[int]:
    st = path.stat()
    return [st.st_size, st.st_mtime_ns, st.st_ino, st.st_ctime_ns]


def file_blake2b(path: Path) -> str:
    """blake2b (128 bits) of a file's bytes, read in 1 MiB chunks."""
    h = hashlib.blake2b(digest_size=16)
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def hashed_digest(folder: Path, cache: Path | None = None, suffix: str | None = None) -> str:
    """Hash of every file's name and content hash in ``folder`` (those ending in ``suffix``
    when given); with ``cache`` (a JSON file),
    a file whose size, mtime, inode and ctime are those recorded there is not read again, and
    the cache is rewritten when anything changed."""
    old: dict = {}
    if cache is not None and cache.is_file():
        try:
            old = json.loads(cache.read_text())
        except ValueError:
            old = {}  # a cache that a kill cut short: hash again
    entries = {}
    h = hashlib.sha256()
    for p in _files(folder, suffix):
        stamp, entry = _stamp(p), old.get(p.name) if isinstance(old, dict) else None
        if not (isinstance(entry, dict) and entry.get("stat") == stamp and entry.get("blake2b")):
            entry = {"stat": stamp, "blake2b": file_blake2b(p)}
        entries[p.name] = entry
        h.update(f"{p.name}\t{entry['blake2b']}\n".encode())
    if cache is not None and entries != old:
        write_json(cache, entries)
    return h.hexdigest()[:16]


@dataclass(frozen=True)
class SceneFingerprint:
    """One digest per kind of input file; stages key on the kinds they read."""

    color: str
    depth: str
    poses: str
    intrinsics: str

    @classmethod
    def of(cls, scene: Scene, hash_cache: Path | None = None) -> SceneFingerprint:
        """The scene's fingerprint; ``hash_cache``: where its colour hashes are kept (see the
        module; without one every colour image is read)."""
        root = scene.root
        return cls(
            color=hashed_digest(root / COLOR_DIR, hash_cache),
            depth=stat_digest(root / DEPTH_DIR),
            poses=content_digest(root / POSE_DIR),
            intrinsics=content_digest(root / INTRINSIC_COLOR.parent),
        )

    @property
    def geometry(self) -> dict[str, str]:
        """What a map of the scene depends on besides its labels."""
        return {"depth": self.depth, "poses": self.poses, "intrinsics": self.intrinsics}


def scene_id(scene: Scene, fingerprint: SceneFingerprint | None = None) -> str:
    """The scene's stable id (see the module)."""
    given = scene.meta.get("scene_id")
    if given:
        return str(given)
    if fingerprint is not None:
        poses, intrinsics = fingerprint.poses, fingerprint.intrinsics
    else:  # no colour image needs reading for these
        poses = content_digest(scene.root / POSE_DIR)
        intrinsics = content_digest(scene.root / INTRINSIC_COLOR.parent)
    return "trajectory:" + hashlib.sha256(f"{poses}{intrinsics}".encode()).hexdigest()[:16]

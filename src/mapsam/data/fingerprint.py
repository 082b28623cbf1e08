"""What a scene's files are: fingerprints that cached stages key on, and the scene's stable id.

Images are fingerprinted by the name, size and modification time of every file (reading
thousands of JPEGs on every run would cost more than the stages it saves); poses and intrinsics,
small text files, by their content. Replacing a frame's colour image therefore changes
``color``, a fixed pose changes ``poses``, and a stage keyed on them is computed again.

A scene's id says which scene a run's outputs belong to, whatever its folder is called: the
``scene_id`` of its ``mapsam.json`` when it names one, else a hash of its poses and intrinsics
(its trajectory, which a copy or a renamed folder keeps and another room does not share).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

from mapsam.data.scannet import COLOR_DIR, DEPTH_DIR, INTRINSIC_COLOR, POSE_DIR, Scene


def _files(folder: Path) -> list[Path]:
    if not folder.is_dir():
        return []
    return sorted(p for p in folder.iterdir() if p.is_file() and not p.name.startswith("."))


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


@dataclass(frozen=True)
class SceneFingerprint:
    """One digest per kind of input file; stages key on the kinds they read."""

    color: str
    depth: str
    poses: str
    intrinsics: str

    @classmethod
    def of(cls, scene: Scene) -> SceneFingerprint:
        root = scene.root
        return cls(
            color=stat_digest(root / COLOR_DIR),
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
    fp = fingerprint or SceneFingerprint.of(scene)
    return "trajectory:" + hashlib.sha256(f"{fp.poses}{fp.intrinsics}".encode()).hexdigest()[:16]

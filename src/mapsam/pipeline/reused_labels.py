"""DeepLab labels from an earlier ``mapsam segment`` used as the run's segment stage.

``--labels-from DIR`` names the folder ``mapsam segment --out`` wrote (one scene), or a folder
holding one such folder per scene, named like the scene. The folder is read, never written; its
stage key is a fingerprint of the label files the run uses (name, size, modification time), so
later stages recompute when the labels change.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

from mapsam.camera import format_size
from mapsam.data.fingerprint import scene_id
from mapsam.data.label_folder import confidence_path, label_path, read_labels
from mapsam.data.scannet import Scene
from mapsam.errors import InputError
from mapsam.io import read_json
from mapsam.pipeline.layout import METRICS_FILE, SEGMENT_RECORD
from mapsam.pipeline.stage_dir import StageDir


def folder_record(folder: Path) -> dict:
    """What made a label folder, from its record: ``segment.json`` (segment, import-labels),
    ``render.json`` (render), or, for a run's stage folder, the scene's ``metrics.json`` one
    level up; empty when none names a scene."""
    for record in (folder / SEGMENT_RECORD, folder / "render.json", folder.parent / METRICS_FILE):
        if record.is_file():
            made = read_json(record, "label folder record")
            if made.get("scene_id"):
                return made
    return {}


def labels_folder(root: Path, scene_name: str) -> Path:
    """``root/<scene>`` when it exists, else ``root`` itself."""
    per_scene = Path(root) / scene_name
    return per_scene if per_scene.is_dir() else Path(root)


def reused_labels(root: Path, scene: Scene, ids: list[int], colour: str | None = None) -> StageDir:
    """The label folder for ``scene`` as a stage, after checking it covers ``ids`` at the
    scene's working size and, when both are known, was made of the scene's colour images as
    they are now (``colour``: their content digest)."""
    folder = labels_folder(root, scene.name)
    if not folder.is_dir():
        raise InputError(f"--labels-from {root}: folder not found")
    missing = [i for i in ids if not label_path(folder, i).exists()]
    if missing:
        raise InputError(
            f"{label_path(folder, missing[0])}: label image not found ({len(missing)} of "
            f"{len(ids)} frames missing; run `mapsam segment` with the same --size and --every 1)"
        )
    size = format_size(scene.working_size)
    made = folder_record(folder)
    if made.get("scene_id") not in (None, scene_id(scene)):
        raise InputError(
            f"{folder}: labels of another scene ({made.get('scene', 'id ' + made['scene_id'])}, "
            f"id {made['scene_id']}); {scene.root} is id {scene_id(scene)}: segment this scene"
        )
    if colour is not None and made.get("colour") not in (None, colour):
        raise InputError(
            f"{folder}: labels of {scene.root}'s colour images as they were when `mapsam "
            "segment` ran; the images changed since: segment the scene again"
        )
    written = made.get("working_size")
    shape = read_labels(folder, ids[0]).shape if ids else None
    if written not in (None, size) or (shape and format_size((shape[1], shape[0])) != size):
        raise InputError(
            f"{folder}: labels are {written or format_size((shape[1], shape[0]))}, but the run "
            f"works at {size}"
        )
    digest = hashlib.sha256()
    for i in ids:
        for path in (label_path(folder, i), confidence_path(folder, i)):
            if path.exists():
                st = path.stat()
                digest.update(f"{path.relative_to(folder)}:{st.st_size}:{st.st_mtime_ns};".encode())
    params = {"labels_from": str(folder.resolve()), "files": digest.hexdigest()[:16]}
    return StageDir(folder, params)

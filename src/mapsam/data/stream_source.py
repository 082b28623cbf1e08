"""A stream of frames from a scene folder or a ROS bag, as ``mapsam online`` takes them."""

from __future__ import annotations

from pathlib import Path

from mapsam.data.rosbag import BagSource, BagSync, BagTopics
from mapsam.data.scannet import COLOR_DIR, Scene
from mapsam.data.scene_config import SceneConfig
from mapsam.errors import InputError


def open_stream(
    path: str | Path, scene: SceneConfig, topics: BagTopics, sync: BagSync
) -> Scene | BagSource:
    """A Scene when ``path`` is a scene folder (it has ``color/``), else a bag read frame by
    frame at the scene settings' working size."""
    path = Path(path)
    if (path / COLOR_DIR).is_dir():
        return scene.open(path)
    if path.is_dir() and not (path / "metadata.yaml").is_file():
        raise InputError(
            f"{path}: neither a scene folder (no {COLOR_DIR}/) nor a ROS 2 bag (no "
            "metadata.yaml): give a ScanNet-layout scene, a .bag file or a ROS 2 bag folder"
        )
    return BagSource(path, topics, scene.size, sync)

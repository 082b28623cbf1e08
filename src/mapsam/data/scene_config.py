"""How a command reads a scene: the flags every scene-reading command shares."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from mapsam.camera import Size
from mapsam.config import option
from mapsam.data.scannet import DEFAULT_SIZE, Scene


@dataclass
class SceneConfig:
    """The working resolution and the GT's label mapping of a ScanNet-layout scene."""

    size: Size = option(DEFAULT_SIZE, "working resolution of every image, WIDTHxHEIGHT")
    label_map: Path | None = option(None, "ScanNet's scannetv2-labels.combined.tsv (raw-id GT)")

    def open(self, path: str | Path) -> Scene:
        """The scene at ``path`` read as these settings say, so that every command (and every
        scene of one command) reads a scene alike."""
        return Scene(path, size=self.size, label_map=self.label_map)

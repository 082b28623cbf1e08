"""Settings of ``mapsam generate``, kept light so that the CLI can build its flags quickly."""

from __future__ import annotations

from dataclasses import dataclass

from mapsam.config import option
from mapsam.data.synthetic.style import ROOM_TYPES


@dataclass
class GenerateConfig:
    """Settings of ``mapsam generate`` (one record per run, saved beside the scenes)."""

    domain: str = option("source", "domain style: source, target-A, target-B, target-C")
    scenes: int = option(1, "number of scenes to generate")
    frames: int = option(300, "frames per scene")
    seed: int = option(0, "random seed; scene i uses a seed derived from (seed, i)")
    color_size: tuple[int, int] = option((640, 480), "colour image size WIDTHxHEIGHT")
    depth_size: tuple[int, int] = option((640, 480), "depth image size WIDTHxHEIGHT")
    room_type: str | None = option(
        None, "room type (default: drawn from the domain's list)", choices=ROOM_TYPES
    )
    noise: bool = option(True, "sensor noise: depth noise and holes, colour noise, blur, exposure")
    preview: bool = option(False, "also write preview.png (RGB | depth | labels) per scene")

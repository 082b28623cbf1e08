"""Flags and output helpers that several commands share."""

from __future__ import annotations

import argparse
import json
import math
from typing import Any


def add_scene_arguments(parser: argparse.ArgumentParser) -> None:
    """How to read a scene (:class:`~mapsam.data.scene_config.SceneConfig`): working size and
    ScanNet label mapping."""
    from mapsam.config import add_arguments
    from mapsam.data.scene_config import SceneConfig

    add_arguments(parser, SceneConfig)


def add_map_stage_arguments(parser: argparse.ArgumentParser) -> None:
    """What ``mapsam map`` and ``render`` share: which frames, the torch device and threads of
    the map loops (:class:`~mapsam.mapping.config.MapStageConfig`), ``--json`` and the scene
    flags."""
    from mapsam.config import add_arguments
    from mapsam.mapping.config import MapStageConfig

    add_arguments(parser, MapStageConfig)
    parser.add_argument(
        "--json", action="store_true", help="print the run record as one JSON object"
    )
    add_scene_arguments(parser)


def open_scene(path: str, args: argparse.Namespace):
    """The scene at ``path``, read as the scene flags say."""
    from mapsam.config import from_args
    from mapsam.data.scene_config import SceneConfig

    return from_args(SceneConfig, args).open(path)


def print_json(obj: Any) -> None:
    """Print as one JSON object; NaN becomes null so that every JSON reader accepts it."""

    def clean(v: Any) -> Any:
        if isinstance(v, float) and math.isnan(v):
            return None
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, list | tuple):
            return [clean(x) for x in v]
        return v

    print(json.dumps(clean(obj), indent=2))

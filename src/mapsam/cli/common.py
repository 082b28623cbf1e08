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


def add_other_scene_argument(parser: argparse.ArgumentParser, what: str) -> None:
    parser.add_argument(
        "--other-scene",
        action="store_true",
        help=f"use {what} made of another scene than SCENE (refused without)",
    )


def check_folder_scene(folder, scene, other_scene: bool, flag: str) -> None:
    """Refuse a label folder made of another scene than ``scene`` (its record, segment.json or
    render.json, or the run's metrics.json of a run's stage folder, names the scene it was made
    of) unless ``other_scene``: another room's labels would be fused or refined along this
    room's poses. A folder that records no scene is not checked."""
    from pathlib import Path

    from mapsam.data.fingerprint import scene_id
    from mapsam.errors import InputError
    from mapsam.pipeline.reused_labels import folder_record

    folder = Path(folder)
    made_of = folder_record(folder).get("scene_id")
    here = scene_id(scene)
    if made_of and made_of != here and not other_scene:
        raise InputError(
            f"{flag} {folder}: made of scene {made_of}, not {scene.root} ({here}); give "
            "--other-scene to use it all the same"
        )

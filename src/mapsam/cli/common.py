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


def positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def add_every_argument(parser: argparse.ArgumentParser, what: str) -> None:
    """``--every K``: the command's stage takes every k-th tracked frame."""
    parser.add_argument(
        "--every", type=positive_int, default=1, help=f"{what} every k-th frame (default: 1)"
    )


def add_map_stage_arguments(parser: argparse.ArgumentParser, verb: str) -> None:
    """What ``mapsam map`` and ``render`` share: which frames, the torch device, the map
    loops' threads, the scene flags and ``--json``."""
    add_every_argument(parser, verb)
    parser.add_argument(
        "--device", default="auto", help="auto, cpu, cuda or cuda:N (default: auto)"
    )
    parser.add_argument(
        "--map-threads",
        type=int,
        default=1,
        help="CPU threads of the compiled map loops (default: 1; the same map for any count)",
    )
    parser.add_argument(
        "--json", action="store_true", help="print the run record as one JSON object"
    )
    add_scene_arguments(parser)


def open_scene(path: str, args: argparse.Namespace):
    """The scene at ``path``, read as the scene flags say."""
    from mapsam.config import from_args
    from mapsam.data.scannet import Scene
    from mapsam.data.scene_config import SceneConfig

    cfg = from_args(SceneConfig, args)
    return Scene(path, size=cfg.size, label_map=cfg.label_map)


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

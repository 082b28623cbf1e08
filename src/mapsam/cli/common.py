"""Flags and output helpers that several commands share."""

from __future__ import annotations

import argparse
import json
import math
from typing import Any

from mapsam.camera import parse_size


def add_scene_arguments(parser: argparse.ArgumentParser) -> None:
    """How to read a scene: working size, ScanNet label mapping, depth registration."""
    parser.add_argument(
        "--size",
        type=parse_size,
        default=(320, 240),
        help="working resolution WIDTHxHEIGHT every image is brought to (default: 320x240)",
    )
    parser.add_argument(
        "--label-map",
        default=None,
        help="ScanNet's scannetv2-labels.combined.tsv, for scenes whose GT holds raw ScanNet ids",
    )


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

"""``mapsam import-bag BAG --out SCENE``: a ROS 1 / ROS 2 bag written as a ScanNet-layout scene.

Every later stage reads scenes, so converting once lets a bag go through the whole pipeline
(and be read lazily, many times) without rosbags in the loop.
"""

from __future__ import annotations

import argparse


def _size_or_native(text: str):
    from mapsam.camera import parse_size

    return None if text == "native" else parse_size(text)


HELP = "convert a ROS bag (colour, depth, camera info, pose) into a ScanNet-layout scene"


def register(sub: argparse._SubParsersAction) -> None:
    from mapsam.config import add_arguments
    from mapsam.data.rosbag.options import BagSync, BagTopics

    p = sub.add_parser(
        "import-bag",
        help=HELP,
    )
    p.add_argument("bag", help="ROS 1 .bag file, or ROS 2 bag folder (sqlite3 or mcap)")
    p.add_argument("--out", required=True, help="scene folder to write (must hold no scene yet)")
    p.add_argument(
        "--size",
        type=_size_or_native,
        default=None,
        help="resolution WIDTHxHEIGHT of the written scene, or 'native' (default: native "
        "colour size; readers resize later)",
    )
    p.add_argument(
        "--color-ext",
        choices=("jpg", "png"),
        default="jpg",
        help="colour image format: jpg like ScanNet, or png lossless (default: jpg)",
    )
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    add_arguments(p, BagTopics)
    add_arguments(p, BagSync)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from mapsam.cli.common import print_json
    from mapsam.config import from_args
    from mapsam.data import SceneWriter
    from mapsam.data.rosbag import BagSource, BagSync, BagTopics
    from mapsam.data.scannet import COLOR_DIR
    from mapsam.errors import InputError
    from mapsam.progress import progress

    out = Path(args.out)
    if (out / COLOR_DIR).is_dir() and any((out / COLOR_DIR).iterdir()):
        raise InputError(f"{out}: already holds a scene; choose another --out or remove it")
    source = BagSource(args.bag, from_args(BagTopics, args), args.size, from_args(BagSync, args))
    summary = source.summary()
    writer = SceneWriter(out, meta={"source": summary}, color_ext=args.color_ext)
    for frame in progress(source, "import-bag", total=len(source)):
        writer.write(frame)
    summary = {"scene": str(out), "frames_written": len(source), **summary}
    if args.json:
        print_json(summary)
        return 0
    c = source.counts
    print(
        f"{out}: wrote {len(source)} frames at {summary['working_size']} from "
        f"{c.color_messages} colour images ({c.selected} selected with --every {source.sync.every})"
    )
    print(
        f"skipped: {c.skipped_no_depth} without depth, {c.skipped_no_pose} without pose, "
        f"{c.skipped_nonfinite_pose} with a non-finite pose (tolerance {source.sync.tolerance:g} s;"
        f" largest gaps used: depth {c.max_depth_gap_s:.4f} s, pose {c.max_pose_gap_s:.4f} s)"
    )
    for warning in source.warnings:
        print(f"warning: {warning}")
    return 0

"""``mapsam evaluate SCENES... --checkpoint CKPT``: a network's mIoU per domain (domain shift)."""

from __future__ import annotations

import argparse
from pathlib import Path

from mapsam.cli.common import add_scene_arguments, print_json

HELP = "score a DeepLabV3 checkpoint on scenes with GT, per domain (the domain-shift table)"


def register(sub: argparse._SubParsersAction) -> None:
    from mapsam.config import add_arguments
    from mapsam.data.selection import SelectionConfig
    from mapsam.segmentation.config import NetworkConfig
    from mapsam.segmentation.scoring import GROUPINGS

    p = sub.add_parser(
        "evaluate",
        help=HELP,
        description="One confusion matrix per group of scenes over every valid frame; mIoU over "
        "each group's classes and over the classes shared by all groups, and the drop from the "
        "source group.",
    )
    p.add_argument("scenes", nargs="+", help="scene folders with GT (ScanNet layout)")
    add_scene_arguments(p)
    add_arguments(p, NetworkConfig, skip=("labels_from",))
    p.add_argument(
        "--group-by",
        default="domain",
        choices=GROUPINGS,
        help="domain (the scene's mapsam.json, else its name before the last _), scene, or all",
    )
    add_arguments(p, SelectionConfig)
    p.add_argument("--out", default=None, help="also write the result as JSON here")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from mapsam.config import from_args
    from mapsam.data.scene_config import SceneConfig
    from mapsam.data.selection import SelectionConfig
    from mapsam.io import write_json
    from mapsam.output_folder import claim_files, json_with
    from mapsam.segmentation.config import NetworkConfig
    from mapsam.segmentation.inference import load_labeler
    from mapsam.segmentation.scoring import format_table, score_groups

    every = from_args(SelectionConfig, args).validate().every
    labeler, ckpt = load_labeler(from_args(NetworkConfig, args))
    if args.out:  # before the work: a user's file at --out is never replaced
        claim_files({Path(args.out): json_with("checkpoint", "backbone", "groups")}, "evaluate")
    result = score_groups(labeler, args.scenes, args.group_by, every, from_args(SceneConfig, args))
    result = {"checkpoint": str(ckpt.path), "backbone": ckpt.backbone, **result}
    if args.out:
        write_json(args.out, result)
    if args.json:
        print_json(result)
    else:
        print(format_table(result))
    return 0

"""``mapsam evaluate SCENES... --checkpoint CKPT``: a network's mIoU per domain (domain shift)."""

from __future__ import annotations

import argparse

from mapsam.cli.common import add_scene_arguments, print_json
from mapsam.cli.segment import add_checkpoint_arguments

HELP = "score a DeepLabV3 checkpoint on scenes with GT, per domain (the domain-shift table)"


def register(sub: argparse._SubParsersAction) -> None:
    from mapsam.segmentation.scoring import GROUPINGS

    p = sub.add_parser(
        "evaluate",
        help=HELP,
        description="One confusion matrix per group of scenes over every valid frame; mIoU over "
        "each group's classes and over the classes shared by all groups, and the drop from the "
        "source group.",
    )
    p.add_argument("scenes", nargs="+", help="scene folders with GT (ScanNet layout)")
    add_checkpoint_arguments(p)
    add_scene_arguments(p)
    p.add_argument(
        "--group-by",
        default="domain",
        choices=GROUPINGS,
        help="domain (the scene's mapsam.json, else its name before the last _), scene, or all",
    )
    p.add_argument("--every", type=int, default=1, help="score every k-th frame (default: 1)")
    p.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N (default: auto)")
    p.add_argument("--batch-size", type=int, default=4, help="frames per forward (default: 4)")
    p.add_argument("--out", default=None, help="also write the result as JSON here")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from mapsam.io import write_json
    from mapsam.segmentation.checkpoint import load_checkpoint
    from mapsam.segmentation.inference import Segmenter
    from mapsam.segmentation.scoring import format_table, score_groups

    ckpt = load_checkpoint(args.checkpoint, backbone=args.backbone, trusted=args.trust_checkpoint)
    segmenter = Segmenter(
        ckpt.model,
        args.device,
        batch_size=args.batch_size,
        bn_domains=ckpt.bn_domains,
        domain=args.bn_domain,
    )
    result = score_groups(
        segmenter, args.scenes, args.group_by, args.every, args.size, args.label_map
    )
    result = {"checkpoint": str(ckpt.path), "backbone": ckpt.backbone, **result}
    if args.out:
        write_json(args.out, result)
    if args.json:
        print_json(result)
    else:
        print(format_table(result))
    return 0

"""``mapsam segment SCENE --checkpoint CKPT --out DIR``: DeepLabV3 labels for a scene's frames."""

from __future__ import annotations

import argparse

from mapsam.cli.common import add_scene_arguments, print_json


def add_checkpoint_arguments(parser: argparse.ArgumentParser) -> None:
    """How to load a DeepLabV3 checkpoint (shared by the commands that take one)."""
    parser.add_argument(
        "--checkpoint", required=True, help="mapsam, torchvision or Lightning checkpoint"
    )
    parser.add_argument(
        "--backbone",
        default=None,
        help="backbone of a plain state dict whose keys do not tell it (default: inferred)",
    )
    parser.add_argument(
        "--bn-domain",
        default="auto",
        help="batch-norm statistics of an adapted checkpoint: auto (the scene's domain when "
        "the checkpoint holds it, else the source's), source, or a domain name (default: auto)",
    )
    parser.add_argument(
        "--trust-checkpoint",
        action="store_true",
        help="allow checkpoints that hold pickled Python objects (only for files you trust)",
    )


HELP = "label a scene's frames with DeepLabV3 (PNGs + confidence)"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("segment", help=HELP)
    p.add_argument("scene", help="scene folder (ScanNet layout)")
    add_checkpoint_arguments(p)
    p.add_argument("--out", required=True, help="output folder for <frame_id>.png labels")
    add_scene_arguments(p)
    p.add_argument("--every", type=int, default=1, help="take every k-th frame (default: 1)")
    p.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N (default: auto)")
    p.add_argument("--fp16", action="store_true", help="half-precision inference (CUDA only)")
    p.add_argument(
        "--batch-size", type=int, default=4, help="frames per forward (default: 4; more on a GPU)"
    )
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from mapsam.camera import format_size
    from mapsam.data.scannet import Scene
    from mapsam.data.selection import require_frames, select_frames
    from mapsam.output_folder import owned_folder
    from mapsam.segmentation.checkpoint import load_checkpoint
    from mapsam.segmentation.inference import Segmenter, segment_scene

    scene = Scene(args.scene, size=args.size, label_map=args.label_map)
    ckpt = load_checkpoint(args.checkpoint, backbone=args.backbone, trusted=args.trust_checkpoint)
    segmenter = Segmenter(
        ckpt.model, args.device, args.fp16, args.batch_size, ckpt.bn_domains, args.bn_domain
    )
    frames = require_frames(scene, select_frames(scene, every=args.every, read_gt=False)).frames
    record = {
        "checkpoint": str(ckpt.path),
        "backbone": ckpt.backbone,
        "working_size": format_size(scene.working_size),
        "every": args.every,
        "bn_domain": segmenter.domain_for(scene),
    }
    with owned_folder(args.out, "segment"):
        summary = segment_scene(segmenter, scene, args.out, frames, record=record)
    if args.json:
        print_json(summary)
        return 0
    miou = summary["evaluation"]["miou"] if summary["evaluation"] else None
    print(
        f"{summary['frames']} frames -> {args.out} ({summary['frames_per_second']:.1f} frames/s"
        f" on {summary['device']})" + (f"; mIoU vs GT {miou:.1f}" if miou is not None else "")
    )
    return 0

"""``mapsam segment SCENE --checkpoint CKPT --out DIR``: DeepLabV3 labels for a scene's frames.

The segment stage of ``mapsam run`` on its own: DIR becomes a label folder
(:mod:`mapsam.data.label_folder`) plus ``segment.json`` (run record, with the mIoU against GT
over every frame given where the scene has GT). Flags and defaults are NetworkConfig's.
``--onnx MODEL --classes MAP`` runs another network exported to ONNX instead (OnnxConfig's
flags), and writes the same folder, which ``mapsam run --labels-from`` then takes.
"""

from __future__ import annotations

import argparse

from mapsam.cli.common import add_scene_arguments, print_json

HELP = "label a scene's frames with DeepLabV3 or an ONNX network (PNGs + confidence)"


def register(sub: argparse._SubParsersAction) -> None:
    from mapsam.config import add_arguments
    from mapsam.data.selection import SelectionConfig
    from mapsam.segmentation.config import NetworkConfig, OnnxConfig

    p = sub.add_parser("segment", help=HELP)
    p.add_argument("scene", help="scene folder (ScanNet layout)")
    p.add_argument("--out", required=True, help="output folder for <frame_id>.png labels")
    add_arguments(p, SelectionConfig)
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    add_scene_arguments(p)
    add_arguments(p, NetworkConfig, skip=("labels_from",))
    add_arguments(p, OnnxConfig)
    p.set_defaults(run=run)


def score(scene, frames: list[int], folder) -> dict:
    """mIoU of the labels in ``folder`` against GT over the frames that have it; raw ScanNet GT
    without its id mapping is not an error here (the labels are still written)."""
    from mapsam.errors import InputError
    from mapsam.pipeline import stages

    with_gt = [i for i in frames if scene.gt_path(i).exists()]
    if not with_gt:
        return {"scored_frames": 0, "evaluation": None}
    try:
        result = stages.evaluate(scene, with_gt, {"deeplab": folder})["deeplab"]
    except InputError as e:
        return {"scored_frames": 0, "evaluation": None, "not_scored": str(e)}
    return {"scored_frames": len(with_gt), "evaluation": result if result["pixels"] else None}


def load(args: argparse.Namespace, scene):
    """The labeler the flags name (DeepLab, or the ONNX network), its first frame tried."""
    from mapsam.config import from_args
    from mapsam.segmentation.config import NetworkConfig, OnnxConfig
    from mapsam.segmentation.frame_labeler import build_labeler

    onnx = from_args(OnnxConfig, args)
    labeler = build_labeler(from_args(NetworkConfig, args), onnx)
    if onnx.onnx is not None and scene.frame_ids:
        # one frame first: an output the class map cannot map fails before DIR is written
        labeler.predict(scene.read_rgb(scene.frame_ids[0]))
    return labeler


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from mapsam.camera import format_size
    from mapsam.cli.common import open_scene
    from mapsam.config import from_args
    from mapsam.data.fingerprint import HASH_CACHE, hashed_digest, scene_id
    from mapsam.data.scannet import COLOR_DIR
    from mapsam.data.selection import SelectionConfig, require_frames, select_frames
    from mapsam.io import write_json
    from mapsam.output_folder import owned_folder
    from mapsam.pipeline import stages
    from mapsam.pipeline.layout import SEGMENT_RECORD
    from mapsam.pipeline.stage_dir import Tally
    from mapsam.segmentation.config import NetworkConfig

    every = from_args(SelectionConfig, args).validate().every
    scene = open_scene(args.scene, args)
    from_args(NetworkConfig, args).validate()  # a bad value stops before the folder is made
    frames = require_frames(scene, select_frames(scene, every=every, read_gt=False)).frames
    scene.check_files(frames)
    out = Path(args.out)
    with owned_folder(out, "segment"):
        labeler = load(args, scene)  # once locked: a second segment here stops at once
        seconds = stages.segment(scene, frames, out, labeler, Tally())["seconds"]
        stale = stages.remove_other_frames(out, frames, stages.labelled_files(out))
        summary = {
            **labeler.describe(scene),
            "working_size": format_size(scene.working_size),
            "every": every,
            "scene": str(scene.root),
            "scene_id": scene_id(scene),
            "colour": hashed_digest(scene.root / COLOR_DIR, out / HASH_CACHE),
            "frames": len(frames),
            "removed_frames": len(stale),
            "seconds": seconds,
            "frames_per_second": len(frames) / seconds if seconds > 0 else None,
            **score(scene, frames, out),
        }
        write_json(out / SEGMENT_RECORD, summary)
    print_record(
        summary,
        args.json,
        f"{summary['frames']} frames -> {out} ({summary['frames_per_second'] or 0:.1f} frames/s"
        f" on {summary['device']})",
    )
    return 0


def print_record(summary: dict, as_json: bool, line: str) -> None:
    """The record as JSON, or ``line`` and the mIoU against GT where :func:`score` gave one."""
    if as_json:
        print_json(summary)
        return
    miou = summary["evaluation"]["miou"] if summary["evaluation"] else None
    print(line + (f"; mIoU vs GT {miou:.1f}" if miou is not None else ""))

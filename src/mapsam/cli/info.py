"""``mapsam info SCENE``: what a scene holds, before any work is spent on it."""

from __future__ import annotations

import argparse
import sys

import numpy as np

from mapsam.cli.common import add_scene_arguments, open_scene, print_json

HELP = "summarise a ScanNet-layout scene (frames, poses, sizes, depth statistics, GT)"


SHOWN_APART = ("gt_class_pixels", "depth", "depth_scale", "depth_warning", "suggested_voxel")
"""Summary keys printed on lines of their own, after the plain ones."""


def register(sub: argparse._SubParsersAction) -> None:
    from mapsam.config import add_arguments
    from mapsam.data.selection import SelectionConfig

    p = sub.add_parser("info", help=HELP)
    p.add_argument("scene", help="scene folder (ScanNet layout)")
    add_scene_arguments(p)
    add_arguments(p, SelectionConfig)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(run=run)


def scene_summary(scene, every: int = 1) -> dict:
    """Counts, sizes, depth statistics and its warning, and the GT class histogram (pixels at
    the working size, valid frames)."""
    from mapsam import labels as nyu40
    from mapsam.camera import format_size
    from mapsam.data.depth_check import (
        depth_statistics,
        depth_warning,
        measure_scene_depth_scale,
        scene_depth_scale,
    )
    from mapsam.data.selection import select_frames
    from mapsam.data.voxel_choice import VOXEL_SIZES, scene_voxel_choice
    from mapsam.progress import progress

    sel = select_frames(scene, every=every)
    hist = np.zeros(nyu40.NUM_CLASSES + 1, dtype=np.int64)
    for i in progress(sel.valid, "GT histogram"):
        hist += np.bincount(scene.read_gt(i).ravel(), minlength=len(hist))
    depth = depth_statistics(scene, sel.frames or scene.frame_ids)
    voxel = scene_voxel_choice(scene, stats=depth)
    measured = measure_scene_depth_scale(scene, sel.frames)
    scale = scene_depth_scale(scene)
    return {
        "scene": str(scene.root),
        "label_space": scene.label_space,
        "frames_total": len(scene),
        "every": every,
        "frames_selected": len(sel.frames) + len(sel.skipped_pose),
        "frames_with_pose": len(sel.frames),
        "skipped_poses": len(sel.skipped_pose),
        "valid_frames": len(sel.valid),
        "evaluation_frames": len(sel.evaluation),
        "validation_frames": len(sel.validation),
        "color_size": format_size(scene.color_size),
        "depth_size": format_size(scene.depth_size),
        "working_size": format_size(scene.working_size),
        "depth": depth,
        "depth_scale": {"read_with": scale, "measured": measured},
        "depth_warning": depth_warning(depth, scale, measured),
        "suggested_voxel": {
            **voxel.to_dict(),
            "footprints_px": {f"{s:g}": voxel.footprint_of(s) for s in VOXEL_SIZES},
        },
        "gt_class_pixels": {nyu40.NAMES[c]: int(hist[c]) for c in np.flatnonzero(hist[1:]) + 1},
    }


def scale_line(depth_scale: dict) -> str:
    """What the views say about the depth units, in one line."""
    from mapsam.data.depth_check import format_scale

    m, used = depth_scale["measured"], f"{depth_scale['read_with']:g}"
    if m["units_per_metre"] is None:
        return f"read with {used} units per metre; the views cannot tell: {m['reason']}"
    found = format_scale(m["units_per_metre"])
    low, high = (format_scale(s) for s in m["spread_units_per_metre"])
    return (
        f"read with {used} units per metre; the views agree at {found} "
        f"({low}-{high} about as well; {100 * m['agreeing_share']:.0f}% of the pixels of "
        f"{m['frame_pairs']} frame pairs agree)"
    )


def voxel_line(suggested: dict) -> str:
    """What ``--voxel auto`` would choose, and what each size spans, in one line."""
    from mapsam.data.voxel_choice import describe_choice

    line = f"{describe_choice(suggested)}, as --voxel auto chooses"
    spans = {size: px for size, px in suggested["footprints_px"].items() if px is not None}
    if spans:
        line += f"; {'/'.join(spans)} m span {'/'.join(f'{px:.1f}' for px in spans.values())} px"
    return line


def run(args: argparse.Namespace) -> int:
    from mapsam.config import from_args
    from mapsam.data.selection import SelectionConfig, require_frames, select_frames
    from mapsam.errors import InputError

    every = from_args(SelectionConfig, args).validate().every
    scene = open_scene(args.scene, args)
    try:  # the checks run makes before any work: what it refuses, info does not pass
        scene.check_files(require_frames(scene, select_frames(scene, read_gt=False)).frames)
    except InputError as e:
        raise InputError(f"{e} (run, map and the other commands refuse this scene)") from None
    summary = scene_summary(scene, every=every)
    if args.json:
        print_json(summary)
        return 0
    width = max(len(k) for k in summary)
    for key, value in summary.items():
        if key not in SHOWN_APART:
            print(f"{key:<{width}}  {value}")
    d = summary["depth"]
    print(f"{'depth':<{width}}  {100 * d['valid_share']:.1f}% valid", end="")
    if "median_m" in d:
        print(
            f", median {d['median_m']:.3f} m, 5-95% {d['p5_m']:.3f}-{d['p95_m']:.3f} m "
            f"({d['frames_sampled']} frames sampled)",
            end="",
        )
    print()
    print(f"{'depth_scale':<{width}}  {scale_line(summary['depth_scale'])}")
    print(f"{'suggested_voxel':<{width}}  {voxel_line(summary['suggested_voxel'])}")
    if summary["depth_warning"]:
        print(f"warning: {summary['depth_warning']}", file=sys.stderr)
    if not summary["gt_class_pixels"]:
        print(f"{'gt_classes':<{width}}  none (no frame has GT labels)")
        return 0
    total = sum(summary["gt_class_pixels"].values())
    print("GT classes (share of labelled pixels):")
    ranked = sorted(summary["gt_class_pixels"].items(), key=lambda kv: -kv[1])
    for name, count in ranked:
        print(f"  {name:<16} {100 * count / total:6.2f}%  {'#' * round(40 * count / total)}")
    return 0

"""``mapsam render MAP SCENE --out DIR``: ray-cast pseudo-labels for a scene's frames.

Writes, per selected frame with a pose, ``DIR/<frame_id>.png`` (uint8 NYU40 argmax of the
fused distribution, 0 where no labelled surface is hit) and ``DIR/confidence/<frame_id>.png``
(uint8, the label's posterior times 255, the layout ``mapsam segment`` uses), with --depth
also ``DIR/depth/<frame_id>.png`` (uint16 millimetres); ``DIR/render.json`` records the run.
Every pixel is cast at the scene's working size (``--size``, e.g. 1296x968);
``--smoothing-sigma`` blurs the rendered posterior before the argmax (the thesis' code: 1 px).
"""

from __future__ import annotations

import argparse

from mapsam.cli.common import add_scene_arguments, print_json

HELP = "ray cast a semantic map into a scene's frames"


def register(sub: argparse._SubParsersAction) -> None:
    from mapsam.config import add_arguments
    from mapsam.mapping.config import RenderConfig  # the mapping package imports torch

    p = sub.add_parser("render", help=HELP)
    p.add_argument("map", help="map file written by 'mapsam map'")
    p.add_argument("scene", help="scene folder (ScanNet layout) whose poses are rendered")
    p.add_argument("--out", required=True, help="output folder for <frame_id>.png pseudo-labels")
    p.add_argument("--every", type=int, default=1, help="render every k-th frame (default: 1)")
    p.add_argument("--depth", action="store_true", help="also write rendered depth (uint16 mm)")
    p.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N (default: auto)")
    p.add_argument("--json", action="store_true", help="print the run record as one JSON object")
    add_scene_arguments(p)
    add_arguments(p, RenderConfig)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    import time
    from pathlib import Path

    from mapsam.camera import format_size
    from mapsam.config import from_args, to_dict
    from mapsam.data.label_folder import write_depth, write_labels
    from mapsam.data.scannet import Scene
    from mapsam.data.selection import require_frames, select_frames
    from mapsam.device import pick_device
    from mapsam.errors import InputError
    from mapsam.io import write_json
    from mapsam.mapping import SemanticMap
    from mapsam.mapping.config import RenderConfig
    from mapsam.output_folder import owned_folder
    from mapsam.progress import progress

    if args.every < 1:
        raise InputError(f"--every must be >= 1, got {args.every}")
    smap = SemanticMap.load(args.map, pick_device(args.device))
    scene = Scene(args.scene, size=args.size, label_map=args.label_map)
    out = Path(args.out)
    sel = require_frames(scene, select_frames(scene, every=args.every, read_gt=False))
    render_cfg = from_args(RenderConfig, args)
    with owned_folder(out, "render"):
        K, size = scene.K_color, scene.working_size
        hit = labelled = pixels = 0
        start = time.perf_counter()
        for i in progress(sel.frames, f"{scene.name}: render"):
            r = smap.render(K, scene.read_pose(i), size, smoothing_sigma=render_cfg.smoothing_sigma)
            write_labels(out, i, r.label, r.confidence)
            if args.depth:
                write_depth(out, i, r.depth)
            hit += int(r.hit.sum())
            labelled += int((r.label > 0).sum())
            pixels += r.label.size
        seconds = time.perf_counter() - start
        record = {
            "map": str(args.map),
            "scene": str(scene.root),
            "size": format_size(size),
            "every": args.every,
            **to_dict(render_cfg),
            "frames": len(sel.frames),
            "skipped_pose": len(sel.skipped_pose),
            "hit_fraction": hit / pixels if pixels else None,
            "labelled_fraction": labelled / pixels if pixels else None,
            "seconds": seconds,
            "frames_per_second": len(sel.frames) / seconds if seconds else None,
            "device": str(smap.device),
        }
        write_json(out / "render.json", record)
    if args.json:
        print_json(record)
    else:
        fps = record["frames_per_second"] or 0.0
        print(f"{len(sel.frames)} frames rendered at {format_size(size)} ({fps:.1f}/s) -> {out}")
    return 0

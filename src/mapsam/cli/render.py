"""``mapsam render MAP SCENE --out DIR``: ray-cast pseudo-labels for a scene's frames.

MAP must have been built from SCENE (the map records the scene's id; ``--other-scene`` renders
it into another scene all the same).

The render stage of ``mapsam run`` on its own. Writes, per selected frame with a pose,
``DIR/<frame_id>.png`` (uint8 NYU40 argmax of the fused distribution, 0 where no labelled
surface is hit) and ``DIR/confidence/<frame_id>.png`` (uint8, the label's posterior times 255,
the layout ``mapsam segment`` uses), with --depth also ``DIR/depth/<frame_id>.png`` (uint16
millimetres); ``DIR/render.json`` records the run. Every pixel is cast at the scene's working
size (``--size``, e.g. 1296x968); ``--smoothing-sigma`` blurs the rendered posterior before the
argmax (the thesis' code: 1 px).
"""

from __future__ import annotations

import argparse

from mapsam.cli.common import add_map_stage_arguments, print_json

HELP = "ray cast a semantic map into a scene's frames"


def register(sub: argparse._SubParsersAction) -> None:
    from mapsam.config import add_arguments
    from mapsam.mapping.config import RenderConfig  # the mapping package imports torch

    p = sub.add_parser("render", help=HELP)
    p.add_argument("map", help="map file written by 'mapsam map'")
    p.add_argument("scene", help="scene folder (ScanNet layout) whose poses are rendered")
    p.add_argument("--out", required=True, help="output folder for <frame_id>.png pseudo-labels")
    p.add_argument("--depth", action="store_true", help="also write rendered depth (uint16 mm)")
    p.add_argument(
        "--other-scene",
        action="store_true",
        help="render a map into a scene other than the one it was built from (refused without)",
    )
    add_map_stage_arguments(p)
    add_arguments(p, RenderConfig)
    p.set_defaults(run=run)


def check_map_scene(map_path: str, map_scene: str | None, scene, other_scene: bool) -> None:
    """Refuse to render a map into a scene it was not built from (its poses would cast rays
    through another room) unless ``other_scene``; a map from before maps kept their scene's id
    gets a notice."""
    import sys

    from mapsam.data.fingerprint import scene_id
    from mapsam.errors import InputError

    here = scene_id(scene)
    if map_scene is None:
        print(f"notice: {map_path}: the map does not record its scene (an older mapsam made "
              f"it): not checked against {scene.root}", file=sys.stderr)  # fmt: skip
    elif map_scene != here and not other_scene:
        raise InputError(
            f"{map_path}: built from scene {map_scene}, not {scene.root} ({here}); give "
            "--other-scene to render it into this scene all the same"
        )


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from mapsam.camera import format_size
    from mapsam.cli.common import open_scene
    from mapsam.config import from_args, to_dict
    from mapsam.data.fingerprint import scene_id
    from mapsam.data.selection import require_frames, select_frames
    from mapsam.device import pick_device
    from mapsam.io import write_json
    from mapsam.mapping import SemanticMap
    from mapsam.mapping.config import MapStageConfig, RenderConfig
    from mapsam.mapping.storage import load_meta
    from mapsam.output_folder import owned_folder
    from mapsam.pipeline import stages
    from mapsam.pipeline.stage_dir import Tally

    stage = from_args(MapStageConfig, args).validate()
    device = pick_device(stage.device)
    scene = open_scene(args.scene, args)
    check_map_scene(args.map, load_meta(args.map).get("scene_id"), scene, args.other_scene)
    out = Path(args.out)
    sel = require_frames(scene, select_frames(scene, every=stage.every, read_gt=False))
    render_cfg = from_args(RenderConfig, args)
    with owned_folder(out, "render"):
        smap = SemanticMap.load(args.map, device, threads=stage.map_threads)  # once locked
        summary = stages.render(scene, sel.frames, out, render_cfg, smap, Tally(), args.depth)
        stale = stages.remove_other_frames(out, sel.frames, stages.rendered_files(out))
        seconds = summary["seconds"]
        record = {
            "map": str(args.map),
            "scene": str(scene.root),
            "scene_id": scene_id(scene),
            "size": format_size(scene.working_size),
            "every": stage.every,
            **to_dict(render_cfg),
            "frames": len(sel.frames),
            "removed_frames": len(stale),
            "skipped_pose": len(sel.skipped_pose),
            "hit_fraction": summary["hit_fraction"],
            "labelled_fraction": summary["labelled_fraction"],
            "seconds": seconds,
            "frames_per_second": len(sel.frames) / seconds if seconds else None,
            "device": str(smap.device),
            "threads": smap.threads,
        }
        write_json(out / "render.json", record)
    if args.json:
        print_json(record)
    else:
        fps = record["frames_per_second"] or 0.0
        print(f"{len(sel.frames)} frames rendered at {record['size']} ({fps:.1f}/s) -> {out}")
    return 0

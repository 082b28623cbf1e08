"""``mapsam map SCENE --labels gt|none|DIR --voxel 0.05 --out MAP``: build a semantic map.

The integrate stage of ``mapsam run`` on its own. Writes MAP (the map, .npz), MAP's .ply
(labelled mesh, unless --no-mesh) and MAP's .json (the run record: settings, counts, timing,
memory). Labels come from the scene's GT (checks), from a label folder of ``<frame_id>.png``
NYU40 label images with optional ``confidence/<frame_id>.png`` (as ``mapsam segment`` writes
them), or not at all (geometry only). Flags are MapConfig's, with the voxel fitted to the
scene's view by default (``--voxel auto``, :mod:`mapsam.data.voxel_choice`): the record holds
the size chosen and, under ``voxel_choice``, how.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from mapsam.cli.common import add_map_stage_arguments, add_other_scene_argument, print_json

HELP = "fuse a scene's depth and labels into a semantic TSDF map"


def register(sub: argparse._SubParsersAction) -> None:
    from mapsam.config import add_arguments
    from mapsam.mapping.config import MapConfig, scene_map_config

    p = sub.add_parser("map", help=HELP)
    p.add_argument("scene", help="scene folder (ScanNet layout)")
    p.add_argument(
        "--labels", default="gt", help="'gt', 'none', or a folder of <frame_id>.png label images"
    )
    p.add_argument(
        "--out",
        required=True,
        help="map file to write (.npz); mesh (.ply) and record (.json) beside",
    )
    p.add_argument("--no-mesh", action="store_true", help="do not export the mesh")
    add_other_scene_argument(p, "--labels")
    add_map_stage_arguments(p)
    add_arguments(p, MapConfig, base=scene_map_config())
    p.set_defaults(run=run)


def label_source(text: str, scene):
    """``--labels`` as the integrate stage takes it: 'gt', None or a label folder."""
    from mapsam.errors import InputError

    if text == "none":
        return None
    if text == "gt":
        if not scene.has_gt:
            raise InputError(f"{scene.root}: no GT labels (label-filt/); use --labels none or DIR")
        return "gt"
    if not Path(text).is_dir():
        raise InputError(f"--labels {text}: not 'gt', 'none' or a folder of label PNGs")
    return Path(text)


def run(args: argparse.Namespace) -> int:
    import dataclasses
    import sys
    import time

    from mapsam.cli.common import check_folder_scene, open_scene
    from mapsam.config import from_args, to_dict
    from mapsam.data.depth_check import check_scene_depth, depth_statistics
    from mapsam.data.fingerprint import scene_id
    from mapsam.data.selection import require_frames, select_frames
    from mapsam.data.voxel_choice import AUTO, resolve_voxel, scene_voxel_choice
    from mapsam.device import pick_device
    from mapsam.io import remove_stale_temporaries, write_json
    from mapsam.mapping import MapConfig, SemanticMap
    from mapsam.mapping.config import MapStageConfig, scene_map_config
    from mapsam.mapping.storage import (
        RECORD_KIND,
        check_map_target,
        file_stamp,
        mesh_and_record,
        recorded_mesh,
    )
    from mapsam.pipeline import stages

    start = time.perf_counter()  # end to end: reading the scene, integrating, saving, the mesh
    stage = from_args(MapStageConfig, args).validate()
    out = check_map_target(Path(args.out), mesh=not args.no_mesh)
    old_mesh = recorded_mesh(out)  # the mesh of the map this one replaces
    cfg = from_args(MapConfig, args, scene_map_config()).validate(auto=True)
    scene = open_scene(args.scene, args)
    labels = label_source(args.labels, scene)
    if isinstance(labels, Path):
        check_folder_scene(labels, scene, args.other_scene, "--labels")
    sel = require_frames(scene, select_frames(scene, every=stage.every, read_gt=False))
    scene.check_files(sel.frames)
    stats = depth_statistics(scene, sel.frames)
    warning = check_scene_depth(scene, sel.frames, stats=stats)
    if warning:
        print(f"warning: {scene.root}: {warning}", file=sys.stderr)
    choice = scene_voxel_choice(scene, sel.frames, stats)
    auto = cfg.voxel_size == AUTO
    voxel, voxel_warning = resolve_voxel(str(scene.root), cfg.voxel_size, choice)
    cfg = dataclasses.replace(cfg, voxel_size=voxel)
    smap = SemanticMap(cfg, pick_device(stage.device), threads=stage.map_threads)
    remove_stale_temporaries(out.parent, recursive=False)
    seconds = stages.integrate(scene, sel.frames, labels, smap)["seconds"]
    smap.counters["skipped_pose"] += len(sel.skipped_pose)
    smap.scene_id = scene_id(scene)
    smap.save(out)
    mesh_path, record_path = mesh_and_record(out)
    faces = None
    if not args.no_mesh:
        mesh = smap.to_mesh()
        mesh.write_ply(mesh_path)
        faces = len(mesh.faces)
    elif old_mesh is not None:
        old_mesh.unlink()  # the old map's mesh, which no longer shows this map
    frames = len(sel.frames)
    wall = time.perf_counter() - start
    record = {
        "record": RECORD_KIND,
        "scene": str(scene.root),
        "labels": args.labels,
        "every": stage.every,
        "map": str(out),
        "mesh": None if args.no_mesh else str(mesh_path),
        "mesh_stamp": None if args.no_mesh else file_stamp(mesh_path),
        "mesh_faces": faces,
        "scene_id": smap.scene_id,
        "frames": frames,
        "depth_warning": warning,
        "voxel_choice": choice.to_dict() if auto else None,
        "voxel_warning": voxel_warning,
        "counters": dict(smap.counters),
        "seconds": seconds,
        "frames_per_second": frames / seconds if seconds else None,
        "end_to_end_seconds": wall,
        "end_to_end_frames_per_second": frames / wall,
        "device": str(smap.device),
        "threads": smap.threads,
        "memory": smap.memory_stats(),
        "config": to_dict(cfg),
    }
    write_json(record_path, record)
    if args.json:
        print_json(record)
    else:
        mib = record["memory"]["allocated_bytes"] / 2**20
        print(
            f"{record['counters'].get('integrated', 0)} frames integrated: integration "
            f"{seconds:.1f} s ({record['frames_per_second'] or 0:.1f} frames/s), end to end "
            f"{wall:.1f} s ({frames / wall:.1f} frames/s); {record['memory']['blocks']} blocks, "
            f"{mib:.0f} MiB -> {out}"
        )
    return 0

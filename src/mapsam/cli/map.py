"""``mapsam map SCENE --labels gt|none|DIR --voxel 0.05 --out MAP``: build a semantic map.

Writes MAP (the map, .npz), MAP's .ply (labelled mesh, unless --no-mesh) and MAP's .json (the
run record: settings, counts, timing, memory). Labels come from the scene's GT (checks), from a
folder of ``<frame_id>.png`` NYU40 label images with optional ``confidence/<frame_id>.png``
(as ``mapsam segment`` writes them), or not at all (geometry only).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from mapsam.cli.common import add_scene_arguments, print_json

HELP = "fuse a scene's depth and labels into a semantic TSDF map"


def register(sub: argparse._SubParsersAction) -> None:
    from mapsam.config import add_arguments
    from mapsam.mapping.config import MapConfig

    p = sub.add_parser("map", help=HELP)
    p.add_argument("scene", help="scene folder (ScanNet layout)")
    p.add_argument(
        "--labels", default="gt", help="'gt', 'none', or a folder of <frame_id>.png label images"
    )
    p.add_argument("--voxel", type=float, default=0.05, help="voxel size in metres (default 0.05)")
    p.add_argument(
        "--out",
        required=True,
        help="map file to write (.npz); mesh (.ply) and record (.json) beside",
    )
    p.add_argument("--every", type=int, default=1, help="integrate every k-th frame (Kimera: 10)")
    p.add_argument("--no-mesh", action="store_true", help="do not export the mesh")
    p.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N (default: auto)")
    p.add_argument("--json", action="store_true", help="print the run record as one JSON object")
    add_scene_arguments(p)
    add_arguments(p, MapConfig, skip=("voxel_size",))
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    import sys
    import time

    from mapsam.config import from_args, to_dict
    from mapsam.data.depth_check import check_scene_depth
    from mapsam.data.label_folder import read_confidence, read_labels
    from mapsam.data.scannet import Scene
    from mapsam.data.selection import require_frames, select_frames
    from mapsam.device import pick_device
    from mapsam.errors import InputError
    from mapsam.io import remove_stale_temporaries, write_json
    from mapsam.mapping import MapConfig, SemanticMap
    from mapsam.mapping.storage import check_map_target
    from mapsam.progress import progress

    if args.every < 1:
        raise InputError(f"--every must be >= 1, got {args.every}")
    out = check_map_target(Path(args.out))
    cfg = from_args(MapConfig, {**vars(args), "voxel_size": args.voxel}).validate()
    scene = Scene(args.scene, size=args.size, label_map=args.label_map)
    source = args.labels
    folder = None if source in ("gt", "none") else Path(source)
    if folder is not None and not folder.is_dir():
        raise InputError(f"--labels {source}: not 'gt', 'none' or a folder of label PNGs")
    if source == "gt" and not scene.has_gt:
        raise InputError(f"{scene.root}: no GT labels (label-filt/); use --labels none or DIR")
    smap = SemanticMap(cfg, pick_device(args.device))
    sel = require_frames(scene, select_frames(scene, every=args.every, read_gt=False))
    warning = check_scene_depth(scene, sel.frames)
    if warning:
        print(f"warning: {scene.root}: {warning}", file=sys.stderr)
    remove_stale_temporaries(out.parent, recursive=False)
    start = time.perf_counter()
    for i in progress(sel.frames, f"{scene.name}: integrate"):
        labels = confidence = None
        if source == "gt":
            labels = scene.read_gt(i)
        elif folder is not None:
            labels, confidence = read_labels(folder, i), read_confidence(folder, i)
        smap.integrate(
            scene.read_depth(i), scene.K_depth, scene.read_pose(i), labels, confidence=confidence
        )
    seconds = time.perf_counter() - start
    smap.counters["skipped_pose"] += len(sel.skipped_pose)
    smap.save(out)
    mesh_path = out.with_suffix(".ply")
    faces = None
    if not args.no_mesh:
        mesh = smap.to_mesh()
        mesh.write_ply(mesh_path)
        faces = len(mesh.faces)
    record = {
        "scene": str(scene.root),
        "labels": source,
        "every": args.every,
        "map": str(out),
        "mesh": None if args.no_mesh else str(mesh_path),
        "mesh_faces": faces,
        "frames": len(sel.frames),
        "depth_warning": warning,
        "counters": dict(smap.counters),
        "seconds": seconds,
        "frames_per_second": len(sel.frames) / seconds if seconds else None,
        "device": str(smap.device),
        "memory": smap.memory_stats(),
        "config": to_dict(cfg),
    }
    write_json(out.with_suffix(".json"), record)
    if args.json:
        print_json(record)
    else:
        mib = record["memory"]["allocated_bytes"] / 2**20
        print(
            f"{record['counters'].get('integrated', 0)} frames integrated "
            f"({seconds:.1f} s), {record['memory']['blocks']} blocks, {mib:.0f} MiB -> {out}"
        )
    return 0

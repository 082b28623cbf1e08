"""``mapsam view RUN|SCENE``: the frames, poses, labels and semantic mesh in the Rerun viewer."""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = "look at a run or a scene in Rerun: frames, depth, poses, labels, the semantic mesh"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "view",
        help=HELP,
        description=HELP + ". Needs the view extra: pip install 'mapsam[view]'.",
    )
    p.add_argument("path", help="a `mapsam run` folder, or a scene folder (ScanNet layout)")
    p.add_argument(
        "--scene", action="append", default=None, metavar="NAME",
        help="of a run, only this scene (repeat for more; default: all)",
    )  # fmt: skip
    p.add_argument(
        "--save", type=Path, default=None, metavar="FILE.rrd",
        help="write a recording to open later (`rerun FILE.rrd`) instead of spawning the viewer",
    )  # fmt: skip
    p.add_argument("--every", type=int, default=1, help="log every k-th frame (default 1)")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    import time

    from mapsam.data.scannet import COLOR_DIR, Scene
    from mapsam.errors import InputError
    from mapsam.report.rerun_log import RerunLog, log_run, log_scene

    if args.every < 1:
        raise InputError(f"--every must be >= 1, got {args.every}")
    path = Path(args.path)
    start = time.perf_counter()
    if (path / COLOR_DIR).is_dir():
        if args.scene:
            raise InputError(f"{path}: --scene names a scene of a run; this is a scene folder")
        scene = Scene(path)
        with RerunLog(scene.name, args.save) as log:
            frames = log_scene(log, scene, list(scene.frame_ids)[:: args.every], {}, None)
    else:
        with RerunLog(path.name, args.save) as log:
            frames = log_run(log, path, args.scene, args.every)
    where = f"{args.save} ({args.save.stat().st_size / 1e6:.1f} MB)" if args.save else "the viewer"
    print(f"view: {frames} frames to {where} in {time.perf_counter() - start:.1f} s")
    return 0

"""``mapsam online SOURCE --checkpoint CKPT --out DIR``: the streaming loop over a scene or bag.

Frames are pushed one at a time into :class:`mapsam.adaptation.online.OnlineLoop`; a live status
line shows frames in, map size, training rounds, the last loss and the live model's mIoU beside
the source model's where GT exists. DIR receives the adapted model (model.pt: the source
weights and the stream's domain's set, as `mapsam adapt` saves it), the map (map.npz, mesh.ply)
and online.json (config, final counters, status after every training round, both scores of
every scored frame, and both over the last third of the stream).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

HELP = "stream a scene folder or ROS bag: segment, map, refine keyframes, train meanwhile"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("online", help=HELP)
    add_online_arguments(p)
    p.set_defaults(run=run)


def add_online_arguments(p: argparse.ArgumentParser, out_required: bool = True) -> None:
    """The stream, the checkpoint, the output and every loop setting (also `bench online`)."""
    from mapsam.adaptation.config import OnlineRunConfig
    from mapsam.cli.common import add_scene_arguments
    from mapsam.config import add_arguments
    from mapsam.data.rosbag.options import BagSync, BagTopics

    p.add_argument("source", help="scene folder (ScanNet layout) or ROS 1 / ROS 2 bag")
    p.add_argument("--out", required=out_required, help="folder for model.pt, map and online.json")
    add_scene_arguments(p)
    p.add_argument("--max-frames", type=int, default=None, help="stop after this many frames")
    p.add_argument(
        "--rerun", action="store_true",
        help="stream the loop to the Rerun viewer (frames, live labels, the map growing, both "
        "mIoU curves); needs the view extra: pip install 'mapsam[view]'",
    )  # fmt: skip
    p.add_argument(
        "--rerun-save", type=Path, default=None, metavar="FILE.rrd",
        help="as --rerun, into a recording to open later (`rerun FILE.rrd`)",
    )  # fmt: skip
    # a stream has no epochs and no known length for a learning-rate schedule
    skip = ("epochs", "workers", "poly_power", "warmup_steps")
    add_arguments(p, OnlineRunConfig, skip=skip)
    add_arguments(p, BagTopics)
    add_arguments(p, BagSync)


def open_source(path: str, args: argparse.Namespace):
    """A Scene when ``path`` is a scene folder, else a BagSource (frames, one at a time)."""
    from mapsam.cli.common import open_scene
    from mapsam.config import from_args
    from mapsam.data.rosbag import BagSource, BagSync, BagTopics
    from mapsam.data.scannet import COLOR_DIR
    from mapsam.errors import InputError

    if (Path(path) / COLOR_DIR).is_dir():
        return open_scene(path, args)
    if Path(path).is_dir() and not (Path(path) / "metadata.yaml").is_file():
        raise InputError(
            f"{path}: neither a scene folder (no {COLOR_DIR}/) nor a ROS 2 bag (no "
            "metadata.yaml): give a ScanNet-layout scene, a .bag file or a ROS 2 bag folder"
        )
    return BagSource(path, from_args(BagTopics, args), args.size, from_args(BagSync, args))


def stream(args: argparse.Namespace, out: Path) -> dict[str, Any]:
    """Stream ``args.source`` once through the loop into ``out``; returns online.json's record."""
    import contextlib
    import itertools

    from mapsam.adaptation.config import OnlineRunConfig
    from mapsam.adaptation.online import OnlineLoop, last_part
    from mapsam.adaptation.sequence import save_model
    from mapsam.config import from_args, to_dict
    from mapsam.data.scannet import Scene
    from mapsam.device import pick_device, seed_everything
    from mapsam.errors import InputError
    from mapsam.io import write_json
    from mapsam.output_folder import owned_folder
    from mapsam.progress import progress
    from mapsam.refinement.backends import build_sam
    from mapsam.segmentation.bn_domains import SOURCE, apply_bn_state, resolve_domain, scene_domain
    from mapsam.segmentation.checkpoint import load_checkpoint

    if args.max_frames is not None and args.max_frames < 1:
        raise InputError(f"--max-frames must be >= 1, got {args.max_frames}")
    run_cfg = from_args(OnlineRunConfig, args)
    cfg = run_cfg.online.validate()
    run_cfg.map.validate()  # before any work: a stream has no scene to choose --voxel auto from
    source = open_source(args.source, args)
    device = pick_device(cfg.train.device)
    seed_everything(cfg.train.seed)
    ckpt = load_checkpoint(run_cfg.checkpoint, device=device)
    domain = scene_domain(source) if isinstance(source, Scene) else cfg.domain
    domains = dict(ckpt.bn_domains)
    wanted = run_cfg.bn_domain
    if wanted == "auto":
        wanted = domain if domain in domains else SOURCE
    start = resolve_domain(domains, wanted)  # an unknown name is refused, listing those held
    if cfg.train_params == "all":  # the live model trains on from the set picked
        if start != SOURCE:
            apply_bn_state(ckpt.model, domains[start])
    elif start == SOURCE:  # the stream's domain starts from the source's own tensors
        domains.pop(domain, None)
    else:
        domains[domain] = domains[start]
    sam = build_sam(run_cfg.sam) if cfg.labels == "refined" else None
    viewer: contextlib.AbstractContextManager = contextlib.nullcontext()
    if args.rerun or args.rerun_save:
        from mapsam.report.rerun_log import RerunLog

        viewer = RerunLog(f"online-{Path(args.source).name}", args.rerun_save)
    with owned_folder(out, "online"), viewer as recording:
        loop = OnlineLoop(
            ckpt.model, sam, cfg, run_cfg.map, run_cfg.refine, device, domains, domain
        )
        rounds: list[dict] = []
        frames = itertools.islice(source, args.max_frames)
        total = min(len(source), args.max_frames or len(source))
        shown = None
        if recording is not None:
            from mapsam.report.rerun_log import StreamLog

            shown = StreamLog(recording, domain or "stream")
        for n, frame in enumerate(progress(frames, "online", total=total, status=loop.status.line)):
            done = loop.status.rounds_done
            live = loop.push(frame)
            if shown is not None:
                shown.frame(n, frame, live, loop)
            if loop.status.rounds_done > done:
                rounds.append(loop.status.to_dict())
        status = loop.close()
        if shown is not None:
            shown.close(loop)
        kept = loop.bn_domains if cfg.train_params != "all" else {}
        save_model(out / "model.pt", loop.model, ckpt.backbone, to_dict(run_cfg), kept,
                   status.to_dict())  # fmt: skip
        loop.map.save(out / "map.npz")
        loop.map.to_mesh().write_ply(out / "mesh.ply")
        scored = [s.to_dict() for s in loop.scored]
        record = {
            "source": str(Path(args.source).resolve()),
            "checkpoint": str(run_cfg.checkpoint.resolve()),
            "domain": domain,
            "started_from": start,
            "config": to_dict(run_cfg),
            "status": status.to_dict(),
            "last_third": last_part(scored, status.frames_in),
            "rounds": rounds,
            "scored": scored,
        }
        write_json(out / "online.json", record)
    return record


def run(args: argparse.Namespace) -> int:
    from mapsam.adaptation.online import OnlineStatus

    out = Path(args.out)
    record = stream(args, out)
    status, last = record["status"], record["last_third"]
    print(OnlineStatus(**status).line())
    if last["live"] is not None:
        print(
            f"last third (frames {last['from_frame']}+, {last['scored_frames']} scored): "
            f"live {last['live']:.2f} vs source {last['source']:.2f} mIoU ({last['gain']:+.2f})"
        )
    print(
        f"{status['frames_while_training']} of {status['frames_in']} frames came in while a "
        f"round was training; {status['model_swaps']} model swaps"
    )
    print(f"out: {out} (model.pt, map.npz, mesh.ply, online.json)")
    return 0

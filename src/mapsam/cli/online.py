"""``mapsam online SOURCE --checkpoint CKPT --out DIR``: the streaming loop over a scene or bag.

Frames are pushed one at a time into :class:`mapsam.adaptation.online.OnlineLoop`; a live status
line shows frames in, map size, training rounds, the last loss and the live model's mIoU where
GT exists. DIR receives the adapted model (model.pt), the map (map.npz, mesh.ply) and
online.json (config, final counters, status after every training round).
"""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = "stream a scene folder or ROS bag: segment, map, refine keyframes, train meanwhile"


def register(sub: argparse._SubParsersAction) -> None:
    from mapsam.adaptation.config import OnlineRunConfig
    from mapsam.cli.common import add_scene_arguments
    from mapsam.config import add_arguments
    from mapsam.data.rosbag.options import BagSync, BagTopics

    p = sub.add_parser(
        "online",
        help=HELP,
    )
    p.add_argument("source", help="scene folder (ScanNet layout) or ROS 1 / ROS 2 bag")
    p.add_argument("--checkpoint", required=True, help="the model to start from")
    p.add_argument("--out", required=True, help="folder for model.pt, map and online.json")
    add_scene_arguments(p)
    p.add_argument("--max-frames", type=int, default=None, help="stop after this many frames")
    p.add_argument(
        "--bn-domain",
        default="auto",
        help="batch-norm statistics of an adapted checkpoint to start from: auto (the scene's "
        "domain when the checkpoint holds it, else the source's), source, or a domain name",
    )
    # a stream has no epochs and no known length for a learning-rate schedule
    skip = ("epochs", "workers", "poly_power", "warmup_steps")
    add_arguments(p, OnlineRunConfig, skip=skip)
    add_arguments(p, BagTopics)
    add_arguments(p, BagSync)
    p.set_defaults(run=run)


def open_source(path: str, args: argparse.Namespace):
    """A Scene when ``path`` is a scene folder, else a BagSource (frames, one at a time)."""
    from mapsam.cli.common import open_scene
    from mapsam.config import from_args
    from mapsam.data.rosbag import BagSource, BagSync, BagTopics
    from mapsam.data.scannet import COLOR_DIR

    if (Path(path) / COLOR_DIR).is_dir():
        return open_scene(path, args)
    return BagSource(path, from_args(BagTopics, args), args.size, from_args(BagSync, args))


def run(args: argparse.Namespace) -> int:
    import itertools

    from mapsam.adaptation.config import OnlineRunConfig
    from mapsam.adaptation.online import OnlineLoop
    from mapsam.config import from_args, to_dict
    from mapsam.data.scannet import Scene
    from mapsam.device import pick_device, seed_everything
    from mapsam.io import write_json
    from mapsam.output_folder import owned_folder
    from mapsam.progress import progress
    from mapsam.refinement.backends import build_segmenter
    from mapsam.segmentation.bn_domains import apply_bn_state, pick_domain
    from mapsam.segmentation.checkpoint import load_checkpoint, save_checkpoint

    run_cfg = from_args(OnlineRunConfig, args)
    cfg = run_cfg.online
    source = open_source(args.source, args)
    device = pick_device(cfg.train.device)
    seed_everything(cfg.train.seed)
    ckpt = load_checkpoint(args.checkpoint, device=device)
    scene = source if isinstance(source, Scene) else None
    stats = pick_domain(ckpt.bn_domains, args.bn_domain, scene)
    if stats is not None:  # the live model trains on from this domain's statistics
        apply_bn_state(ckpt.model, stats)
    sam = build_segmenter(run_cfg.sam) if cfg.labels == "refined" else None
    out = Path(args.out)
    with owned_folder(out, "online"):
        loop = OnlineLoop(ckpt.model, sam, cfg, run_cfg.map, run_cfg.refine, device)
        rounds: list[dict] = []
        frames = itertools.islice(source, args.max_frames)
        total = min(len(source), args.max_frames or len(source))
        for frame in progress(frames, "online", total=total, status=loop.status.line):
            done = loop.status.rounds_done
            loop.push(frame)
            if loop.status.rounds_done > done:
                rounds.append(loop.status.to_dict())
        status = loop.close()
        save_checkpoint(
            out / "model.pt", loop.model, ckpt.backbone, to_dict(run_cfg), status.to_dict()
        )
        loop.map.save(out / "map.npz")
        loop.map.to_mesh().write_ply(out / "mesh.ply")
        record = {
            "source": str(Path(args.source).resolve()),
            "checkpoint": str(Path(args.checkpoint).resolve()),
            "config": to_dict(run_cfg),
            "status": status.to_dict(),
            "rounds": rounds,
        }
        write_json(out / "online.json", record)
    print(status.line())
    print(
        f"{status.frames_while_training} of {status.frames_in} frames came in while a round "
        f"was training; {status.model_swaps} model swaps"
    )
    print(f"out: {out} (model.pt, map.npz, mesh.ply, online.json)")
    return 0

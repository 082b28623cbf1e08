"""``mapsam online SOURCE --checkpoint CKPT --out DIR``: the streaming loop over a scene or bag.

Frames are pushed one at a time into :class:`mapsam.adaptation.online.OnlineLoop` by
:func:`mapsam.adaptation.online.run_online`; a live status line shows frames in, map size,
training rounds, the last loss and the live model's mIoU beside the source model's where GT
exists. DIR receives the adapted model (model.pt: the source weights and the stream's domain's
set, as `mapsam adapt` saves it), the map (map.npz, mesh.ply) and online.json (config, final
counters, status after every training round, both scores of every scored frame, and both over
the last third of the stream).
"""

from __future__ import annotations

import argparse
import contextlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

HELP = "stream a scene folder or ROS bag: segment, map, refine keyframes, train meanwhile"


def register(sub: argparse._SubParsersAction) -> None:
    from mapsam.adaptation.config import add_online_arguments

    p = sub.add_parser("online", help=HELP)
    add_online_arguments(p)
    p.set_defaults(run=run)


def stream(args: argparse.Namespace, out: Path) -> dict[str, Any]:
    """Stream ``args.source`` once into ``out``; returns online.json's record."""
    from mapsam.adaptation.config import OnlineRunConfig
    from mapsam.adaptation.online import run_online
    from mapsam.config import from_args

    watch = None
    if args.rerun or args.rerun_save:
        name, save = f"online-{Path(args.source).name}", args.rerun_save

        @contextlib.contextmanager
        def watch(domain: str) -> Iterator[Any]:
            from mapsam.report.rerun_log import RerunLog, StreamLog

            with RerunLog(name, save) as recording:
                yield StreamLog(recording, domain)

    return run_online(from_args(OnlineRunConfig, args), args.source, out, args.max_frames, watch)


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

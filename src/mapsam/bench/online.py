"""The online loop streamed once over a scene: live vs source mIoU on its last third, rounds.

Takes every `mapsam online` setting (defaults: the command's) and prints the figures the online
section of docs/adaptation.md reports: both models' mIoU on the scored frames of the last third
of the stream (where the rounds have had their time), rounds, keyframes, the frames taken in
while a round was training (intake never waits for it), wall time, peak memory of the process
(``ru_maxrss``) and the machine's load average before and after (the cores may be shared).
"""

from __future__ import annotations

import argparse
import os
import resource
import tempfile
import time
from pathlib import Path
from typing import Any


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from mapsam.adaptation.config import add_online_arguments

    add_online_arguments(parser, out_required=False)


def run(args: argparse.Namespace) -> dict[str, Any]:
    from mapsam.adaptation.config import OnlineRunConfig
    from mapsam.adaptation.online import run_online
    from mapsam.config import from_args

    run_cfg = from_args(OnlineRunConfig, args)
    load_before = os.getloadavg()
    start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="mapsam-bench-online-") as tmp:
        out = Path(args.out) if args.out else Path(tmp) / "online"
        record = run_online(run_cfg, args.source, out, args.max_frames)
    wall = time.perf_counter() - start
    status, last = record["status"], record["last_third"]
    return {
        "source": record["source"],
        "domain": record["domain"],
        "train_params": record["config"]["online"]["train_params"],
        "frames": status["frames_in"],
        "last_third_from_frame": last["from_frame"],
        "last_third_scored_frames": last["scored_frames"],
        "last_third_source_miou": last["source"],
        "last_third_live_miou": last["live"],
        "last_third_gain": last["gain"],
        "all_scored_source_miou": status["source_miou"],
        "all_scored_live_miou": status["miou"],
        "keyframe_label_miou": status["label_miou"],
        "keyframe_live_miou": status["keyframe_live_miou"],
        "keyframe_label_coverage": status["label_coverage"],
        "keyframe_label_miou_covered": status["label_miou_covered"],
        "keyframe_live_miou_covered": status["keyframe_live_miou_covered"],
        "rounds": status["rounds_done"],
        "keyframes": status["keyframes"],
        "frames_while_training": status["frames_while_training"],
        "wall_s": round(wall, 1),
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024),
        "load_before": [round(x, 2) for x in load_before],
        "load_after": [round(x, 2) for x in os.getloadavg()],
    }

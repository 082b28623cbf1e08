"""The whole loop on one scene: label it (`mapsam run`) and adapt to it (`mapsam adapt`), twice.

The first pass starts from an empty embedding folder (a temporary one, so the user's is left
alone); the second labels the same frames again into a new run folder with that folder warm,
as a rerun, a second round or another experiment would: every stage is computed again except
SAM's encoder. Prints per phase (segment, integrate, render, refine, adapt) the wall seconds,
the embedding hits and misses, the prompts per refined frame, and the process's CPU
utilisation (CPU seconds over wall seconds times the cores it may use), then both totals and
their ratio, and the adaptation's gain. Run it alone on the machine.
"""

from __future__ import annotations

import argparse
import os
import resource
import tempfile
import time
from pathlib import Path
from typing import Any

from mapsam.camera import parse_size
from mapsam.data.scannet import DEFAULT_SIZE


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scene", type=Path, help="scene folder (ScanNet layout) with GT")
    parser.add_argument("--checkpoint", type=Path, required=True, help="the source model")
    parser.add_argument("--every", type=int, default=2, help="render and refine every k-th frame")
    parser.add_argument("--size", type=parse_size, default=DEFAULT_SIZE, help="working size WxH")
    parser.add_argument("--epochs", type=int, default=None, help="adaptation epochs (default: 10)")
    parser.add_argument("--batch-size", type=int, default=None, help="adaptation batch (default 4)")
    parser.add_argument("--device", default="auto", help="torch device of DeepLab and training")


def _cpu_seconds() -> float:
    own = resource.getrusage(resource.RUSAGE_SELF)
    return own.ru_utime + own.ru_stime


def _timed(work) -> tuple[Any, float, float]:
    """``work()``, its wall seconds and the share of the usable cores it kept busy."""
    wall, cpu = time.perf_counter(), _cpu_seconds()
    result = work()
    wall, cpu = time.perf_counter() - wall, _cpu_seconds() - cpu
    cores = len(os.sched_getaffinity(0))
    return result, wall, round(100 * cpu / (wall * cores), 1) if wall > 0 else 0.0


def _label_phases(metrics: dict[str, Any]) -> dict[str, Any]:
    timings = metrics["timings"]
    phases = {k: round(v["seconds"], 1) for k, v in timings.items() if "seconds" in v}
    refine = timings.get("refine", {})
    return {
        "seconds": phases,
        "prompts_per_frame": round(refine.get("prompts_per_frame", 0.0), 1),
        "embedding_cache": refine.get("embedding_cache"),
    }


def run(args: argparse.Namespace) -> dict[str, Any]:
    from mapsam.adaptation.config import AdaptConfig
    from mapsam.adaptation.sequence import adapt_sequence
    from mapsam.pipeline.config import RunConfig
    from mapsam.pipeline.run import run_pipeline
    from mapsam.refinement.embedding_cache import EMBEDDING_DIR_ENV

    passes = []
    with tempfile.TemporaryDirectory(prefix="mapsam-bench-loop-") as tmp:
        previous = os.environ.get(EMBEDDING_DIR_ENV)
        os.environ[EMBEDDING_DIR_ENV] = str(Path(tmp) / "embeddings")
        try:
            for name in ("cold", "warm"):
                cfg = RunConfig()
                cfg.frames.every, cfg.frames.size = args.every, args.size
                cfg.network.checkpoint, cfg.network.device = args.checkpoint, args.device
                run_root = Path(tmp) / f"run-{name}"
                result, label_s, label_util = _timed(
                    lambda cfg=cfg, run_root=run_root: run_pipeline([args.scene], run_root, cfg)
                )
                adapt_cfg = AdaptConfig(labels_from=run_root)
                adapt_cfg.scene.size, adapt_cfg.train.device = args.size, args.device
                adapt_cfg.train.epochs = args.epochs or adapt_cfg.train.epochs
                adapt_cfg.train.batch_size = args.batch_size or adapt_cfg.train.batch_size
                record, adapt_s, adapt_util = _timed(
                    lambda c=adapt_cfg, n=name: adapt_sequence(
                        [args.scene], args.checkpoint, Path(tmp) / f"adapt-{n}", c
                    )
                )
                (metrics,) = result["scenes"].values()
                passes.append(
                    {
                        "pass": name,
                        "label_s": round(label_s, 1),
                        "label_cpu_utilisation_pct": label_util,
                        **_label_phases(metrics),
                        "adapt_s": round(adapt_s, 1),
                        "adapt_cpu_utilisation_pct": adapt_util,
                        "total_s": round(label_s + adapt_s, 1),
                        "gain": record["summary"].get("mean_gain"),
                    }
                )
        finally:
            if previous is None:
                os.environ.pop(EMBEDDING_DIR_ENV, None)
            else:
                os.environ[EMBEDDING_DIR_ENV] = previous
    cold, warm = passes
    return {
        "scene": str(args.scene),
        "every": args.every,
        "cores": len(os.sched_getaffinity(0)),
        "passes": passes,
        "warm_over_cold": round(warm["total_s"] / cold["total_s"], 3),
        "warm_label_over_cold_label": round(warm["label_s"] / cold["label_s"], 3),
    }

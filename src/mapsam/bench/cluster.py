"""Ray executor speed-up: ``mapsam run`` over the same scenes with 1 and 2 Ray workers.

Generates ``--scenes`` synthetic scenes (or takes ``--scene-dirs``) and runs the whole pipeline
on them three times, each into a new run folder so that nothing is cached: with the local
executor, then on one Ray instance (started here with ``--cpus`` CPUs, its start-up timed apart)
with one scene at a time and with two at once. The overhead is Ray with one worker against the
local executor; the speed-up is one worker against two. Figures hold only on an otherwise idle
machine: two workers need two free cores.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path
from typing import Any

from mapsam.camera import parse_size
from mapsam.pipeline.config import FramesConfig, RunConfig
from mapsam.pipeline.executor import ExecutorConfig
from mapsam.pipeline.run import run_pipeline


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", default="models/source_efficientnet_lite0.pt")
    parser.add_argument("--scenes", type=int, default=4, help="synthetic scenes generated")
    parser.add_argument("--frames", type=int, default=30, help="frames per synthetic scene")
    parser.add_argument("--scene-dirs", nargs="*", default=None, help="scenes to run instead")
    parser.add_argument(
        "--size", type=parse_size, default=FramesConfig().size, help="working size WxH"
    )
    parser.add_argument("--every", type=int, default=2, help="render and refine every k-th frame")
    parser.add_argument("--cpus", type=int, default=2, help="CPUs of the Ray instance")


def run(args: argparse.Namespace) -> dict[str, Any]:
    ExecutorConfig(executor="ray").validate()  # a missing Ray says how to install it
    import ray

    from mapsam.data.synthetic import generate_scene

    with tempfile.TemporaryDirectory(prefix="mapsam-bench-cluster-") as tmp:
        root = Path(tmp)
        scenes = [Path(d) for d in args.scene_dirs or []] or [
            generate_scene(root / f"target-A_{k:04d}", "target-A", frames=args.frames, seed=k,
                           color_size=args.size, show_progress=False)
            for k in range(args.scenes)
        ]  # fmt: skip
        cfg = RunConfig()
        cfg.frames.size, cfg.frames.every = args.size, args.every
        cfg.network.checkpoint = Path(args.checkpoint)

        def timed(name: str, executor: ExecutorConfig) -> float:
            start = time.perf_counter()
            run_pipeline(scenes, root / name, cfg, executor)
            return time.perf_counter() - start

        local = timed("local", ExecutorConfig())
        start = time.perf_counter()
        ray.init(num_cpus=args.cpus, include_dashboard=False)
        ray_start = time.perf_counter() - start
        try:
            one = timed("ray1", ExecutorConfig(executor="ray", max_parallel=1))
            two = timed("ray2", ExecutorConfig(executor="ray", max_parallel=2))
        finally:
            ray.shutdown()
    return {
        "scenes": len(scenes),
        "local_s": round(local, 1),
        "ray_start_s": round(ray_start, 1),
        "ray_1_worker_s": round(one, 1),
        "ray_2_workers_s": round(two, 1),
        "overhead_s": round(one - local, 1),
        "speed_up": round(one / two, 2),
    }

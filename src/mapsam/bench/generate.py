"""Synthetic scene generation speed: frames per second written, at a given size and workers.

Times the whole per-frame path (render, sensor model, encode and write) of one scene, after
its setup (layout, textures, shadow maps, camera path), which is reported separately, then
whole scenes with 1 and 2 worker processes. The machine's load average is printed too: other
jobs on the cores slow the wall-clock figures down; ``frame_cpu_ms`` (CPU time of all
threads per frame) gives the idle-machine estimate.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

from mapsam.camera import format_size, parse_size
from mapsam.data.synthetic.settings import GenerateConfig


def add_arguments(parser: argparse.ArgumentParser) -> None:
    defaults = GenerateConfig()  # the scene `mapsam generate` writes, but fewer frames
    parser.add_argument(
        "--domain", default=defaults.domain, help="domain style (default: %(default)s)"
    )
    parser.add_argument("--frames", type=int, default=60, help="frames to render (default: 60)")
    parser.add_argument(
        "--size", type=parse_size, default=defaults.color_size, help="colour and depth size"
    )
    parser.add_argument(
        "--seed", type=int, default=defaults.seed, help="scene seed (default: %(default)s)"
    )
    parser.add_argument(
        "--workers",
        type=int,
        nargs="+",
        default=[1, 2],
        help="worker counts to time (default: 1 2)",
    )


def run(args: argparse.Namespace) -> dict:
    from mapsam.data.synthetic.generate import SceneJob, SceneSpec, generate_scene
    from mapsam.data.synthetic.style import get_style

    spec = SceneSpec(
        get_style(args.domain), args.seed, args.frames, args.size, args.size, True, None, "jpg"
    )
    result: dict = {
        "domain": args.domain,
        "size": format_size(args.size),
        "frames": args.frames,
        "cpu_count": os.cpu_count(),
        "load_average_before": round(os.getloadavg()[0], 2),
    }
    with tempfile.TemporaryDirectory(prefix="mapsam-bench-") as tmp:
        t0 = time.perf_counter()
        job = SceneJob(spec, Path(tmp, "setup"))
        result["setup_s"] = round(time.perf_counter() - t0, 2)
        result["room_type"] = job.scene.room_type
        result["triangles"] = int(len(job.scene.renderer_inputs["vertices"]) // 3)
        t0, c0 = time.perf_counter(), time.process_time()
        for f in range(args.frames):
            job.render_frame(f)
        per_frame = (time.perf_counter() - t0) / args.frames
        cpu = (time.process_time() - c0) / args.frames  # all threads, llvmpipe's included
        job.close()
        result["frame_ms_one_process"] = round(1000 * per_frame, 1)
        result["frame_cpu_ms"] = round(1000 * cpu, 1)
        # what the cores could do without other jobs: each worker needs `cpu` per frame
        result["fps_idle_estimate_2_workers"] = round(min(2, os.cpu_count() or 1) / cpu, 1)
        for workers in args.workers:
            t0 = time.perf_counter()
            generate_scene(
                Path(tmp, f"w{workers}"),
                args.domain,
                args.frames,
                args.seed,
                args.size,
                workers=workers,
                show_progress=False,
            )
            elapsed = time.perf_counter() - t0
            result[f"fps_workers_{workers}"] = round(args.frames / elapsed, 2)
    result["fps_frames_only_one_process"] = round(1 / per_frame, 2)
    result["load_average_after"] = round(os.getloadavg()[0], 2)
    return result

"""DeepLabV3 speed per backbone: inference frames/s and training step time at a working size.

Random weights and random images: speed does not depend on what the network has learnt.
Every backbone is timed in the same process, one after the other, so their ratios hold even
when the machine is shared; absolute times on a busy machine are upper bounds.
"""

from __future__ import annotations

import argparse
import time

import torch

from mapsam.camera import format_size, parse_size
from mapsam.data.scene_config import SceneConfig
from mapsam.device import pick_device
from mapsam.segmentation.config import BACKBONES, NetworkConfig


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--backbones", nargs="+", default=list(BACKBONES), choices=BACKBONES)
    parser.add_argument("--size", type=parse_size, default=SceneConfig().size, help="WIDTHxHEIGHT")
    parser.add_argument("--batch-size", type=int, default=4, help="frames per forward / step")
    parser.add_argument(
        "--iters", type=int, default=3, help="timed repetitions (after 3 warm-up runs)"
    )
    parser.add_argument("--no-train", action="store_true", help="time inference only")
    parser.add_argument(
        "--device", default=NetworkConfig().device, help="auto, cpu, cuda or cuda:N"
    )


WARMUP = 3
"""Untimed first runs: on the CPU the first two or three calls at a new size are several times
slower (oneDNN picks and caches its kernels), which one warm-up call does not absorb."""


def _timed(fn, iters: int, device: torch.device) -> float:
    """Median seconds of ``fn`` over ``iters`` runs after the warm-up runs."""
    for _ in range(WARMUP):
        fn()
    times = []
    for _ in range(iters):
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        start = time.perf_counter()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        times.append(time.perf_counter() - start)
    return sorted(times)[len(times) // 2]


def bench_backbone(
    backbone: str, size: tuple[int, int], batch: int, iters: int, train: bool, device
) -> dict:
    from mapsam.segmentation.model import build_model  # torchvision: only when a bench runs

    torch.manual_seed(0)
    model = build_model(backbone, pretrained=False).to(device)
    w, h = size
    x = torch.randn(batch, 3, h, w, device=device)
    y = torch.randint(0, 40, (batch, h, w), device=device)
    model.eval()
    with torch.inference_mode():
        forward = _timed(lambda: model(x), iters, device)
    result = {
        "parameters_m": sum(p.numel() for p in model.parameters()) / 1e6,
        "inference_batch_seconds": forward,
        "inference_frames_per_second": batch / forward,
    }
    if train:
        model.train()
        opt = torch.optim.Adam(model.parameters(), 1e-4)

        def step() -> None:
            loss = torch.nn.functional.cross_entropy(model(x)["out"], y)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()

        result["train_step_seconds"] = _timed(step, iters, device)
        result["train_frames_per_second"] = batch / result["train_step_seconds"]
    return result


def run(args: argparse.Namespace) -> dict:
    device = pick_device(args.device)
    return {
        "device": str(device),
        "threads": torch.get_num_threads(),
        "size": format_size(args.size),
        "batch_size": args.batch_size,
        "backbones": {
            b: bench_backbone(b, args.size, args.batch_size, args.iters, not args.no_train, device)
            for b in args.backbones
        },
    }

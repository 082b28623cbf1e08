"""Semantic map speed: integration (geometry, 40 classes) and label ray casting, vs Open3D.

Frames come from the analytic furnished room (exact depth and labels; ``--scene`` takes a
ScanNet-layout folder instead, e.g. one written by ``mapsam.data.synthetic``). For each voxel
size and image size the same frames are integrated by mapsam (geometry only, then with GT
labels) and by Open3D's ``VoxelBlockGrid`` (same truncation, block resolution and depth
range), then ray cast at the same poses; on the CPU mapsam runs its compiled loops, and
``--torch-ops`` times the torch operations (the path CUDA runs) beside them. Everything runs
in one process one after the other, and each rate is the best of a few alternating rounds, so
the ratios hold on a shared machine; absolute rates on a busy machine are lower bounds.
mapsam integrates on one thread (its pipeline leaves the other cores to the network) and, as
``*_all_cores``, with its voxel loop on all cores, as Open3D runs.
"""

from __future__ import annotations

import argparse
import importlib.util
import resource
import time
from typing import Any

import numba
import numpy as np
import torch

from mapsam.camera import Size, format_size, parse_size
from mapsam.data.frame import Frame
from mapsam.device import pick_device
from mapsam.mapping.blocks import INITIAL_BLOCKS
from mapsam.mapping.config import MapConfig
from mapsam.mapping.semantic_map import SemanticMap
from mapsam.testing.analytic_scene import box_surface_points

ROOM_FOR_MEMORY = (10.0, 10.0, 3.0)
OPEN3D_BLOCKS = 20000
"""Blocks Open3D's grid allocates before its timer starts (its ``block_count``)."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--voxels", type=float, nargs="+", default=[0.05, 0.03], help="metres")
    parser.add_argument(
        "--sizes", type=parse_size, nargs="+", default=[(320, 240), (640, 480)], help="WxH"
    )
    parser.add_argument("--frames", type=int, default=40, help="frames integrated per run")
    parser.add_argument("--renders", type=int, default=20, help="poses ray cast per run")
    parser.add_argument(
        "--repeats", type=int, default=3, help="rounds per setting; rates are the best round"
    )
    hint = " (e.g. written by mapsam.data.synthetic)" if _synthetic_available() else ""
    parser.add_argument(
        "--scene", default=None, help=f"ScanNet-layout scene folder with NYU40 GT{hint}"
    )
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: default)")
    parser.add_argument("--device", default="cpu", help="cpu, cuda, auto")
    parser.add_argument("--no-open3d", action="store_true", help="skip the Open3D comparison")
    parser.add_argument(
        "--torch-ops",
        action="store_true",
        help="on the CPU, also time the torch operations (CUDA's path) in the same rounds",
    )
    parser.add_argument(
        "--room-voxel",
        type=float,
        default=0.03,
        help="voxel of the 10x10x3 m room memory figure (0: skip it)",
    )


def _synthetic_available() -> bool:
    return importlib.util.find_spec("mapsam.data.synthetic") is not None


def _frames(args: argparse.Namespace, size: Size) -> tuple[list[Frame], str]:
    if args.scene:
        from mapsam.data.scannet import Scene
        from mapsam.data.selection import select_frames

        scene = Scene(args.scene, size=size)
        ids = select_frames(scene, read_gt=False).frames
        step = max(1, len(ids) // args.frames)
        return [scene.frame(i) for i in ids[::step][: args.frames]], str(scene.root)
    from mapsam.testing.analytic_scene import furnished_room, orbit_poses, pinhole

    room = furnished_room()
    frames = room.frames(orbit_poses(room, args.frames), pinhole(size), size)
    return frames, f"analytic furnished room {room.size}"


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _time_integrate(
    cfg: MapConfig,
    frames: list[Frame],
    device,
    labels: bool,
    compiled: bool | None = None,
    blocks: int = INITIAL_BLOCKS,
    threads: int = 1,
) -> tuple:
    """The map and the seconds its integration took; ``blocks``: storage allocated before."""
    m = SemanticMap(cfg, device, compiled, blocks, threads)
    _sync(device)
    start = time.perf_counter()
    for f in frames:
        m.integrate(f.depth, f.K_depth, f.pose, labels=f.gt if labels else None)
    _sync(device)
    return m, time.perf_counter() - start


def _render_quality(m: SemanticMap, frames: list[Frame], size: Size) -> dict[str, Any]:
    """Seconds of the first render (builds the render cache) and of the rest, depth error in
    voxels and label accuracy against the exact frames."""
    times, errors, correct, hits, pixels = [], [], 0, 0, 0
    for f in frames:
        start = time.perf_counter()
        r = m.render(f.K_color, f.pose, size)
        times.append(time.perf_counter() - start)
        both = r.hit & (f.depth > 0)
        errors.append(np.abs(r.depth[both] - f.depth[both]))
        if f.gt is not None:
            labelled = both & (f.gt > 0)
            correct += int((r.label[labelled] == f.gt[labelled]).sum())
            hits += int(labelled.sum())
        pixels += r.depth.size
    err = np.concatenate(errors) / m.config.voxel_size if errors else np.zeros(1)
    steady = times[1:] or times
    return {
        "render_fps": len(steady) / sum(steady),
        "first_render_s": times[0],
        "depth_median_error_voxels": float(np.median(err)),
        "label_accuracy": correct / hits if hits else None,
        "hit_fraction": sum(len(e) for e in errors) / max(pixels, 1),
    }


def _open3d(cfg: MapConfig, frames: list[Frame], renders: list[Frame], size: Size) -> dict:
    import open3d as o3d
    import open3d.core as o3c

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)  # keep stdout JSON

    def vbg_new():
        return o3d.t.geometry.VoxelBlockGrid(
            attr_names=("tsdf", "weight"),
            attr_dtypes=(o3c.float32, o3c.float32),
            attr_channels=((1), (1)),
            voxel_size=cfg.voxel_size,
            block_resolution=cfg.block_resolution,
            block_count=OPEN3D_BLOCKS,
            device=o3c.Device("CPU:0"),
        )

    mult = cfg.truncation_voxels
    inputs = [
        (
            o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(f.depth, dtype=np.float32))),
            o3c.Tensor(f.K_depth, o3c.float64),
            o3c.Tensor(np.linalg.inv(f.pose), o3c.float64),
        )
        for f in frames
    ]
    vbg = vbg_new()
    start = time.perf_counter()
    for depth, K, ext in inputs:
        coords = vbg.compute_unique_block_coordinates(depth, K, ext, 1.0, cfg.max_depth, mult)
        vbg.integrate(coords, depth, K, ext, 1.0, cfg.max_depth, mult)
    integrate_s = time.perf_counter() - start
    hashmap = vbg.hashmap()
    blocks = int(hashmap.size())
    times, errors = [], []
    for f in renders:
        K = o3c.Tensor(f.K_color, o3c.float64)
        ext = o3c.Tensor(np.linalg.inv(f.pose), o3c.float64)
        # the blocks in the camera's frustum, as Open3D's examples pass them (all of the map's
        # blocks, those behind the camera included, made its ray cast crash now and then)
        depth = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(f.depth, np.float32)))
        keys = vbg.compute_unique_block_coordinates(depth, K, ext, 1.0, cfg.max_depth, mult)
        start = time.perf_counter()
        out = vbg.ray_cast(
            keys, K, ext, size[0], size[1], ["depth"], 1.0, cfg.min_depth, cfg.max_depth,
            1.0, mult, 8,
        )  # fmt: skip
        times.append(time.perf_counter() - start)
        d = out["depth"].numpy()[..., 0]
        both = (d > 0) & (f.depth > 0)
        errors.append(np.abs(d[both] - f.depth[both]))
    steady = times[1:] or times
    err = np.concatenate(errors) / cfg.voxel_size
    return {
        "integrate_fps": len(frames) / integrate_s,
        "render_fps": len(steady) / sum(steady),
        "depth_median_error_voxels": float(np.median(err)),
        "blocks": blocks,
    }


def room_memory(voxel_size: float = 0.03, room: tuple = ROOM_FOR_MEMORY) -> dict[str, Any]:
    """Memory of a map holding only the surface blocks of an empty box room (40 classes)."""
    m = SemanticMap(MapConfig(voxel_size=voxel_size))
    m.reserve(box_surface_points(room, voxel_size))
    stats = m.memory_stats()
    return {
        "room_m": list(room),
        "voxel_m": voxel_size,
        "blocks": stats["blocks"],
        "used_gib": stats["used_bytes"] / 2**30,
        "allocated_gib": stats["allocated_bytes"] / 2**30,
        "dense_gib": stats["dense_bytes"] / 2**30,
    }


def _bench_one(
    args: argparse.Namespace,
    voxel: float,
    size: Size,
    frames: list[Frame],
    renders: list[Frame],
    device: torch.device,
    have_open3d: bool,
) -> dict[str, Any]:
    """One voxel size and image size; every rate is the best of ``--repeats`` rounds that
    alternate mapsam and Open3D, so that a busy moment of a shared machine hits both alike."""
    cfg = MapConfig(voxel_size=voxel)
    torch_ops = args.torch_ops and device.type == "cpu"
    best: dict[str, float] = {}
    o3: dict[str, Any] = {}
    run_: dict[str, Any] = {"voxel_m": voxel, "size": format_size(size)}
    for _ in range(args.repeats):
        geo_cfg = MapConfig(voxel_size=voxel, semantics=False)
        _, geo_s = _time_integrate(geo_cfg, frames, device, False)
        m, sem_s = _time_integrate(cfg, frames, device, True)
        # storage allocated up front, as Open3D's is: its block count for geometry, and for
        # the 40-class map (about 40 kB a block) the blocks these frames need
        _, geo_reserved_s = _time_integrate(geo_cfg, frames, device, False, blocks=OPEN3D_BLOCKS)
        _, sem_reserved_s = _time_integrate(cfg, frames, device, True, blocks=m.grid.count)
        quality = _render_quality(m, renders, size)
        cores = numba.config.NUMBA_NUM_THREADS  # Open3D uses them all
        _, geo_cores_s = _time_integrate(geo_cfg, frames, device, False, threads=cores)
        m_cores, sem_cores_s = _time_integrate(cfg, frames, device, True, threads=cores)
        rates = {
            "geometry_integrate_all_cores_fps": len(frames) / geo_cores_s,
            "semantic_integrate_all_cores_fps": len(frames) / sem_cores_s,
            "render_all_cores_fps": _render_quality(m_cores, renders, size)["render_fps"],
            "geometry_integrate_fps": len(frames) / geo_s,
            "semantic_integrate_fps": len(frames) / sem_s,
            "geometry_integrate_reserved_fps": len(frames) / geo_reserved_s,
            "semantic_integrate_reserved_fps": len(frames) / sem_reserved_s,
            "render_fps": quality.pop("render_fps"),
        }
        run_.update(quality)
        if have_open3d:
            o3 = _open3d(cfg, frames, renders, size)
            rates["open3d_integrate_fps"] = o3.pop("integrate_fps")
            rates["open3d_render_fps"] = o3.pop("render_fps")
        if torch_ops:
            _, geo_s = _time_integrate(geo_cfg, frames, device, False, compiled=False)
            m_ops, sem_s = _time_integrate(cfg, frames, device, True, compiled=False)
            rates["torch_ops_geometry_integrate_fps"] = len(frames) / geo_s
            rates["torch_ops_semantic_integrate_fps"] = len(frames) / sem_s
            rates["torch_ops_render_fps"] = _render_quality(m_ops, renders, size)["render_fps"]
        best = {k: max(v, best.get(k, 0.0)) for k, v in rates.items()}
    run_.update(best)
    stats = m.memory_stats()
    run_["map_blocks"] = stats["blocks"]
    run_["map_mib"] = stats["allocated_bytes"] / 2**20
    run_["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    if have_open3d:
        run_["open3d"] = o3
        for key in (
            "geometry_integrate",
            "geometry_integrate_reserved",
            "geometry_integrate_all_cores",
        ):
            run_[f"{key}_vs_open3d"] = best[f"{key}_fps"] / best["open3d_integrate_fps"]
        for key in (
            "semantic_integrate",
            "semantic_integrate_reserved",
            "semantic_integrate_all_cores",
        ):
            run_[f"{key}_vs_open3d_geometry"] = best[f"{key}_fps"] / best["open3d_integrate_fps"]
        for key in ("render", "render_all_cores"):
            run_[f"{key}_vs_open3d_depth_only"] = best[f"{key}_fps"] / best["open3d_render_fps"]
    if torch_ops:
        for key in ("geometry_integrate_fps", "semantic_integrate_fps", "render_fps"):
            run_[f"compiled_vs_torch_ops_{key[:-4]}"] = best[key] / best[f"torch_ops_{key}"]
    return run_


def run(args: argparse.Namespace) -> dict[str, Any]:
    if args.threads:
        torch.set_num_threads(args.threads)
    device = pick_device(args.device)
    results: dict[str, Any] = {
        "device": str(device),
        "torch_threads": torch.get_num_threads(),
        "all_cores_map_threads": numba.config.NUMBA_NUM_THREADS,
        "frames": args.frames,
        "runs": [],
    }
    have_open3d = not args.no_open3d and importlib.util.find_spec("open3d") is not None
    if not have_open3d and not args.no_open3d:
        results["open3d"] = "not installed (pip install 'mapsam[bench]')"
    for size in args.sizes:
        frames, source = _frames(args, size)
        results["scene"] = source
        renders = frames[:: max(1, len(frames) // args.renders)][: args.renders]
        # warm-up, which also compiles the CPU loops (or loads them from numba's cache)
        warm, _ = _time_integrate(MapConfig(voxel_size=0.1), frames[:3], device, True)
        warm.render(renders[0].K_color, renders[0].pose, size)
        for voxel in args.voxels:
            results["runs"].append(
                _bench_one(args, voxel, size, frames, renders, device, have_open3d)
            )
    if args.room_voxel:
        results["memory_10x10x3_room"] = room_memory(args.room_voxel)
    return results

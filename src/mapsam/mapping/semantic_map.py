"""The public face of the mapping stage: a semantic TSDF map you integrate into and render."""

from __future__ import annotations

from collections import Counter
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mapsam.camera import Size, check_intrinsics, check_pose, is_finite_pose
from mapsam.device import one_thread
from mapsam.errors import InputError
from mapsam.mapping.blocks import INITIAL_BLOCKS, BlockGrid, Field
from mapsam.mapping.compiled import check_threads, compiled_threads, use_compiled
from mapsam.mapping.config import MapConfig, RenderConfig, check_sigma
from mapsam.mapping.frame_input import TOUCH_ROWS, ArrayLike, prepare_frame
from mapsam.mapping.integrate import integrate_frame, touched_slots
from mapsam.mapping.mesh import Mesh, extract_mesh
from mapsam.mapping.raycast import RenderCache, RenderResult, camera_rays, raycast
from mapsam.mapping.semantics import MeasurementModel
from mapsam.mapping.smoothing import smooth_render
from mapsam.mapping.storage import StoredMap, load_map, save_map

MAX_CACHED_RAYS = 16
_RAYS: dict[tuple, torch.Tensor] = {}
"""Camera rays by (K, size, stride, device), shared by all maps: a 640x480 camera's take
milliseconds to compute, as much as integrating a frame."""


class SemanticMap:
    """Block-sparse TSDF with per-voxel class log-probabilities (Kimera-Semantics on Voxblox).

    ``integrate`` fuses a depth frame (with hard labels or soft probabilities), ``render`` ray
    casts depth, labels and confidence for any camera, ``save`` / ``load`` keep it exactly,
    ``to_mesh`` exports the labelled surface. Works on any torch device.
    """

    def __init__(
        self,
        config: MapConfig | None = None,
        device: str | torch.device = "cpu",
        compiled: bool | None = None,
        initial_blocks: int = INITIAL_BLOCKS,
        threads: int = 1,
    ) -> None:
        """``initial_blocks``: storage allocated and zeroed now (it doubles when full). A caller
        that knows how many blocks a scene needs (Open3D asks it as ``block_count``) keeps the
        growth, and the first touch of fresh memory, out of integration. ``threads``: CPU
        threads of the compiled voxel and ray loops (the same map and renders for any count);
        1 leaves the other cores to the network, as in mapsam's pipeline."""
        if initial_blocks < 1:
            raise InputError(f"initial_blocks {initial_blocks}: must be at least 1")
        self.threads = check_threads(threads)
        self.config = (config or MapConfig()).validate()
        self.device = torch.device(device)
        self.compiled = use_compiled(compiled, self.device)
        """Integrate and ray cast with compiled loops (the CPU default) or torch operations."""
        cfg = self.config
        fields = {"tsdf": Field((), torch.float32), "weight": Field((), torch.float32)}
        self.model: MeasurementModel | None = None
        if cfg.semantics:
            self.model = MeasurementModel(cfg.measurement_probability, cfg.num_classes)
            dtype = getattr(torch, cfg.semantic_dtype)
            fields["scores"] = Field((cfg.num_classes,), dtype)
            fields["offset"] = Field((), torch.float32)
        self.grid = BlockGrid(cfg.block_resolution, fields, self.device, initial_blocks)
        self.counters: Counter[str] = Counter()
        """frames integrated / skipped (non-finite pose, no usable depth)."""
        self.scene_id: str | None = None
        """The id of the scene it is built from (:func:`mapsam.data.fingerprint.scene_id`), saved
        with it, so that rendering it into another scene can be refused."""
        self._render_cache: RenderCache | None = None

    # -- integration --------------------------------------------------------------------
    @one_thread
    def integrate(
        self,
        depth: ArrayLike,
        K: np.ndarray,
        pose: np.ndarray,
        labels: ArrayLike | None = None,
        probs: ArrayLike | None = None,
        confidence: ArrayLike | None = None,
    ) -> bool:
        """Fuse one frame; returns False (and counts why) when the frame had to be skipped.

        ``depth`` HxW metres (0 = none), ``K`` its 3x3 intrinsics, ``pose`` camera-to-world.
        Semantics come from ``labels`` (HxW NYU40 ids, 0 = unknown, optionally with a
        per-pixel ``confidence`` in [0, 1]) or ``probs`` (HxWx40, channel c = id c + 1, whose
        max is the confidence); pixels below ``config.min_confidence`` are ignored.
        """
        if not is_finite_pose(pose):
            self.counters["skipped_pose"] += 1
            return False
        pose = check_pose(pose)
        K = check_intrinsics(K)
        h, w = np.shape(depth)[:2] if np.ndim(depth) >= 2 else (0, 0)
        stride = max(1, h // TOUCH_ROWS)
        rays = self._touch_rays(K, (w, h), stride) if h and w else None
        frame = prepare_frame(
            self.config, self.model, depth, pose, rays, stride, labels, probs, confidence,
            self.device, self.compiled,
        )  # fmt: skip
        if frame is None:
            self.counters["skipped_empty"] += 1
            return False
        with compiled_threads(self.threads):
            integrate_frame(self.grid, self.config, self.model, frame, K, pose, self.compiled)
        self.counters["integrated"] += 1
        return True

    @one_thread
    def reserve(self, points: ArrayLike) -> int:
        """Allocate the blocks within the truncation distance of world points (N, 3), as a
        frame seeing them would; returns how many blocks the map holds."""
        pts = torch.as_tensor(points, device=self.device).reshape(-1, 3).float()
        if pts.shape[0]:
            touched_slots(self.grid, self.config, pts.T, self.compiled)
        return self.grid.count

    def _camera_rays(self, K: np.ndarray, size: Size) -> torch.Tensor:
        """(H*W, 3) rays with z = 1, cached per camera (for all maps: they are read only)."""
        key = (K.tobytes(), size, 0, str(self.device))
        rays = _RAYS.get(key)  # one lookup: another thread's map may clear the cache
        if rays is None:
            if len(_RAYS) >= MAX_CACHED_RAYS:
                _RAYS.clear()
            rays = _RAYS[key] = camera_rays(K, size, self.device)
        return rays

    def _touch_rays(self, K: np.ndarray, size: Size, stride: int) -> torch.Tensor:
        """(3, N) rays of every ``stride``-th pixel (rows and columns), cached per camera."""
        key = (K.tobytes(), size, stride, str(self.device))
        rays = _RAYS.get(key)
        if rays is None:
            every = self._camera_rays(K, size).view(size[1], size[0], 3)[::stride, ::stride]
            rays = _RAYS[key] = every.reshape(-1, 3).T.contiguous()
        return rays

    # -- rendering ----------------------------------------------------------------------
    @one_thread
    def render(
        self,
        K: np.ndarray,
        pose: np.ndarray,
        size: Size,
        with_probs: bool = False,
        max_depth: float | None = None,
        smoothing_sigma: float = 0.0,
    ) -> RenderResult:
        """Ray cast every pixel of a ``size`` = (width, height) camera with intrinsics ``K``.

        ``smoothing_sigma`` > 0 takes labels from the posterior blurred by that many pixels
        (see smoothing.py); ``probs`` are then the blurred ones.
        """
        K = check_intrinsics(K)
        pose = check_pose(pose)
        w, h = int(size[0]), int(size[1])
        if w <= 0 or h <= 0:
            raise InputError(f"render size {w}x{h}: width and height must be positive")
        smooth = check_sigma(smoothing_sigma) > 0 and self.model is not None
        want_probs = with_probs or smooth
        rays = self._camera_rays(K, (w, h))
        if self.grid.count == 0:
            zeros = np.zeros((h, w), np.float32)
            probs = (
                np.zeros((h, w, self.model.num_classes), np.float32)
                if want_probs and self.model
                else None
            )
            result = RenderResult(zeros, np.zeros((h, w), np.uint8), zeros.copy(), probs)
        else:
            if self._render_cache is None or self._render_cache.version != self.grid.version:
                self._render_cache = RenderCache(self.grid, self.config)
            with compiled_threads(self.threads):
                result = raycast(
                    self.grid,
                    self.config,
                    self.model,
                    self._render_cache,
                    K,
                    pose,
                    (w, h),
                    rays,
                    want_probs,
                    max_depth,
                    self.compiled,
                )
        if smooth:
            result = smooth_render(result, smoothing_sigma)
        return result if with_probs else replace(result, probs=None)

    def render_pseudo_labels(
        self, K: np.ndarray, pose: np.ndarray, size: Size, cfg: RenderConfig
    ) -> RenderResult:
        """A camera's pseudo-labels (with their depth and confidence) as ``cfg`` makes them:
        the one way the render stage and the online loop's keyframes label a frame, so that a
        render setting reaches both."""
        return self.render(K, pose, size, smoothing_sigma=cfg.smoothing_sigma)

    # -- inspection ---------------------------------------------------------------------
    def voxel_log_probs(self, points: ArrayLike) -> torch.Tensor:
        """Kimera's log-probabilities (N, 40) of the voxels holding world points (N, 3);
        NaN rows where no voxel is allocated."""
        if self.model is None:
            raise InputError("this map stores no semantics (config.semantics is off)")
        pts = torch.as_tensor(points, dtype=torch.float64, device=self.device).reshape(-1, 3)
        pos = self.grid.lookup_voxels(torch.floor(pts / self.config.voxel_size).long())
        safe = pos.clamp(min=0)
        out = self.model.log_probs(self.grid.flat("scores")[safe], self.grid.flat("offset")[safe])
        return torch.where((pos >= 0)[:, None], out, float("nan"))

    def memory_stats(self) -> dict[str, Any]:
        """Blocks, voxels and bytes, and what a dense grid over the same extent would need."""
        g = self.grid
        stats: dict[str, Any] = {"blocks": g.count, "voxels": g.count * g.voxels_per_block}
        stats.update(g.memory_bytes())
        if g.count:
            c = g.coords[: g.count]
            extent = (c.max(0).values - c.min(0).values + 1).prod().item()
            stats["dense_bytes"] = int(extent) * stats["bytes_per_block"]
        else:
            stats["dense_bytes"] = 0
        return stats

    # -- persistence and export ---------------------------------------------------------
    def save(self, path: str | Path) -> None:
        n = self.grid.count
        fields = {name: tensor[:n].cpu().numpy() for name, tensor in self.grid.data.items()}
        stored = StoredMap(
            self.config,
            dict(self.counters),
            self.scene_id,
            self.grid.box,
            self.grid.coords[:n].cpu().numpy(),
            fields,
        )
        save_map(stored, path)

    @classmethod
    def load(
        cls, path: str | Path, device: str | torch.device = "cpu", threads: int = 1
    ) -> SemanticMap:
        """The map ``save`` wrote; InputError when a field does not fit the saved config."""
        stored = load_map(path)
        smap = cls(stored.config, device, threads=threads)
        grid = smap.grid
        coords = torch.from_numpy(stored.coords).to(device)
        data = {}
        for name, field in grid.fields.items():
            expected = (coords.shape[0], grid.voxels_per_block, *field.shape)
            array = stored.fields.get(name)
            if array is None or array.shape != expected:
                got = None if array is None else array.shape
                raise InputError(
                    f"{Path(path)}: field {name!r} has shape {got}, expected {expected}"
                )
            data[name] = torch.from_numpy(array).to(device=device, dtype=field.dtype)
        grid.restore(coords, data, stored.box)
        smap.counters.update(stored.counters)
        smap.scene_id = stored.scene_id
        return smap

    def to_mesh(self) -> Mesh:
        """The labelled zero surface (marching cubes), NYU40 vertex colours."""
        return extract_mesh(self.grid, self.config.voxel_size, self.model)

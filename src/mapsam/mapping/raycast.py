"""Rendering the map into any camera: one ray per pixel, straight from the voxels.

A render cache, rebuilt when the map changes, holds what rays need:
- a skip index over the coarse block grid: per cell, the slot of a *surface* block (one with
  an observed voxel nearer than the truncation) or minus the Chebyshev distance, in blocks, to
  the nearest surface block, so that a ray in empty space leaves the whole empty cube around
  it in one step;
- the TSDF with NaN for unobserved voxels (and a leading block of NaN that every non-surface
  lookup lands in), so that one gather says value and observedness, with no masks;
- the voxels near the surface, splatted per frame into a tile range map: each pixel starts
  its march just in front of the nearest surface voxel its tile sees.
Rays then step by the TSDF (sphere tracing) and stop at the first + to - sign change; the
crossing, placed by linear interpolation between the last two samples, is polished by one
Newton step on the trilinear TSDF (exact for a plane); the label is read from the voxel
holding the surface point.

Everything runs on (3, N) rows (vectorised, unlike (N, 3) columns) in cache-sized chunks of
rays (see chunks.py); on the CPU the march and its refinement run instead as one compiled loop
per ray, with the same steps (raycast_kernels.py).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from mapsam.camera import pixel_rays
from mapsam.mapping.blocks import BlockGrid, distinct
from mapsam.mapping.chunks import chunk_length, chunks
from mapsam.mapping.compiled import use_compiled
from mapsam.mapping.config import MapConfig
from mapsam.mapping.raycast_kernels import march_rays
from mapsam.mapping.semantics import MeasurementModel

MAX_SKIP = 16
"""Largest empty-space distance (in blocks) the skip index records."""
SURFACE_BELOW = 0.999
"""A block is a surface block when an observed voxel's TSDF is below this (not free space)."""
SPLAT_BAND = 1.5
"""Voxels whose |sdf| is below this many voxels are splatted into the range map."""
SPLAT_RADIUS = 0.87
"""Footprint radius of a splatted voxel, in voxels (half its diagonal)."""
SPLAT_MARGIN = 1.0
"""Depth margin of a splat, in voxels: the crossing near a voxel lies within it."""
UNSEEN_STEP = 0.25
"""TSDF assumed at unobserved voxels when stepping (1 + 0.25 * truncation voxels): no crossing
can start there, and the free band in front of any surface is wider than the step."""
HEAD_STEPS = 4
"""Steps each chunk of rays takes before the unfinished rays of all chunks are merged."""
COMPACT_BELOW = 0.7
"""Marching rays are compacted when fewer than this share of those carried are still live."""
NO_LABEL = 255
"""Label cache entry not computed yet."""


@dataclass
class RenderResult:
    """What a camera sees of the map; arrays are HxW (probs HxWx40), on the CPU as numpy."""

    depth: np.ndarray
    """float32 metres along the optical axis, 0 where no surface was hit."""
    label: np.ndarray
    """uint8 NYU40 argmax of the fused distribution, 0 where nothing (labelled) was hit."""
    confidence: np.ndarray
    """float32 posterior of ``label`` (0 where label is 0)."""
    probs: np.ndarray | None = None
    """float32 full posterior (channel c = NYU40 id c + 1), only when asked for."""

    @property
    def hit(self) -> np.ndarray:
        return self.depth > 0


def camera_rays(K: np.ndarray, size: tuple[int, int], device: torch.device) -> torch.Tensor:
    """(H*W, 3) float32 ray directions in the camera frame with z = 1 (so t is depth)."""
    K64 = torch.as_tensor(K, dtype=torch.float64)
    return pixel_rays(K64, size, K64).reshape(-1, 3).float().to(device)


def _scalar(value: float, device: torch.device) -> torch.Tensor:
    return torch.tensor(float(value), device=device)


class RenderCache:
    """What ray casting needs from one map version, built in one pass over the blocks.

    Coordinates are floats in voxel units relative to the index corner; cell and in-block
    numbers come out of one small matmul (exact: the index has < 2^24 cells). Flat voxel
    positions are ``(slot + 1) * R^3 + voxel``: position block 0 is a NaN / 'no voxel' block.
    """

    def __init__(self, grid: BlockGrid, cfg: MapConfig) -> None:
        self.version = grid.version
        device = grid.device
        n, nv, res = grid.count, grid.voxels_per_block, grid.resolution
        self.voxels_per_block = nv
        self.resolution = float(res)
        tsdf = grid.data["tsdf"][:n]
        observed = grid.data["weight"][:n] > 0
        known = torch.where(observed, tsdf, float("nan")).view(-1)
        self.tsdf = torch.cat([torch.full((nv,), float("nan"), device=device), known])
        self.index = (grid.index + 1).int()
        """Cell -> slot + 1 of any allocated block (0: none)."""
        surface = (observed & (tsdf < SURFACE_BELOW)).any(1)
        cells = grid.cells_of(grid.coords[:n])
        slot1 = torch.zeros(grid.index.numel(), dtype=torch.int32, device=device)
        slot1[cells[surface]] = surface.nonzero().squeeze(1).int() + 1
        reach = (slot1 > 0).float().view(1, 1, *grid.box[1])
        dist = torch.where(reach.view(-1) > 0, 0, MAX_SKIP + 1)
        for k in range(1, MAX_SKIP + 1):
            reach = F.max_pool3d(reach, 3, stride=1, padding=1)
            dist = torch.where((reach.view(-1) > 0) & (dist > k), k, dist)
        self.skip = torch.where(slot1 > 0, slot1, -dist).int()
        """Cell -> slot + 1 of a surface block, or minus the blocks to the nearest one."""
        near = (known.abs() * cfg.truncation_voxels < SPLAT_BAND).nonzero().squeeze(1)
        block = (grid.coords[:n] - grid.origin) << grid.shift
        centres = block.index_select(0, near // nv) + grid.local.index_select(0, near % nv)
        self.surface_voxels = (centres.float() + 0.5).T.contiguous()
        """(3, S) centres of the voxels within SPLAT_BAND voxels of the surface, by block."""
        slots, counts = torch.unique_consecutive(near // nv, return_counts=True)
        self.splat_counts = counts
        self.splat_starts = torch.cumsum(counts, 0) - counts
        self.splat_centres = (block.index_select(0, slots).float() + res / 2).T.contiguous()
        """(3, B) centres of the blocks holding them, for culling whole blocks per frame."""
        strides = grid.strides.float()
        local = torch.tensor([res * res, res, 1.0], device=device)
        zero = torch.zeros(3, device=device)
        self.cell_lin = torch.stack([torch.cat([zero, strides]), torch.cat([local, -res * local])])
        """(2, 6): rows [voxel; block] (6, N) -> [index cell; position in block] (2, N)."""
        self.corners = torch.tensor(
            [[i >> 2 & 1, i >> 1 & 1, i & 1] for i in range(8)], dtype=torch.float32, device=device
        )
        self.strides, self.local_strides = strides, local
        self.labels = torch.full((nv + n * nv,), NO_LABEL, dtype=torch.uint8, device=device)
        self.labels[:nv] = 0
        self.confidence = torch.zeros(nv + n * nv, device=device)
        self._stamp = torch.zeros(nv + n * nv, dtype=torch.int32, device=device)
        """Scratch for finding the distinct voxels of a frame's rays (see blocks.distinct)."""

    def voxels_and_blocks(self, points: torch.Tensor) -> torch.Tensor:
        """(6, N): voxel coordinates of points (3, N) over their block coordinates."""
        out = torch.empty((6, points.shape[1]), device=points.device)
        torch.floor(points, out=out[:3])
        torch.mul(out[:3], 1.0 / self.resolution, out=out[3:])
        out[3:].floor_()
        return out

    def positions(self, points: torch.Tensor) -> torch.Tensor:
        """Flat positions (int32) of the voxels holding points (3, N); block 0 where none."""
        cell, lin = (self.cell_lin @ self.voxels_and_blocks(points)).int()
        return self.index.index_select(0, cell).mul_(self.voxels_per_block).add_(lin)

    def trilinear(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Trilinear TSDF (N,) and its gradient (3, N) per voxel at points (3, N); NaN where a
        corner is unobserved. A corner leaves the base voxel's block only along axes where the
        base voxel is the block's last, so all 8 corners come from two (8, 3) matmuls."""
        res = self.resolution
        n = points.shape[1]
        q = points - 0.5
        vb = self.voxels_and_blocks(q)
        frac = q.sub_(vb[:3])
        base = self.cell_lin @ vb
        wrap = torch.addcmul(vb[:3], vb[3:], _scalar(-res, q.device)).sub_(res - 2).clamp_(0, 1)
        cells = (self.corners @ (wrap * self.strides[:, None])).add_(base[0]).int()
        lins = self.corners @ wrap.mul_(-res).add_(1).mul_(self.local_strides[:, None])
        pos = self.index.index_select(0, cells.view(-1)).view(8, n).mul_(self.voxels_per_block)
        pos.add_(lins.add_(base[1]).int())
        v = self.tsdf.index_select(0, pos.view(-1)).view(2, 2, 2, n)
        fx, fy, fz = frac[0], frac[1], frac[2]
        dx = v[1] - v[0]
        ax = torch.addcmul(v[0], dx, fx)
        ty = ax[1] - ax[0]
        ay = torch.addcmul(ax[0], ty, fy)
        gz = ay[1] - ay[0]
        value = torch.addcmul(ay[0], gz, fz)
        gy = torch.addcmul(ty[0], ty[1] - ty[0], fz)
        dxy = torch.addcmul(dx[0], dx[1] - dx[0], fy)
        gx = torch.addcmul(dxy[0], dxy[1] - dxy[0], fz)
        return value, torch.stack([gx, gy, gz])

    def label_and_confidence(
        self, grid: BlockGrid, model: MeasurementModel, pos: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """uint8 label and confidence of voxels at flat positions, computed once per voxel and
        map version (a static map renders many frames that share voxels, and neighbouring rays
        of one frame share voxels too)."""
        label = self.labels.index_select(0, pos)
        todo = (label == NO_LABEL).nonzero().squeeze(1)
        if todo.numel():
            where = distinct(pos.index_select(0, todo).long(), self._stamp)
            scores = grid.flat("scores").index_select(0, where - self.voxels_per_block)
            new_label, new_conf = model.label_and_confidence(scores)
            self.labels[where] = new_label.to(torch.uint8)
            self.confidence[where] = new_conf
            label = self.labels.index_select(0, pos)
        return label, self.confidence.index_select(0, pos)


def raycast(
    grid: BlockGrid,
    cfg: MapConfig,
    model: MeasurementModel | None,
    cache: RenderCache,
    K: np.ndarray,
    pose: np.ndarray,
    size: tuple[int, int],
    rays_cam: torch.Tensor,
    with_probs: bool = False,
    max_depth: float | None = None,
    compiled: bool | None = None,
) -> RenderResult:
    """Render depth, labels and confidence of the map seen from ``pose`` (camera-to-world);
    ``compiled``: see :func:`~mapsam.mapping.compiled.use_compiled`."""
    w, h = size
    n = w * h
    device = grid.device
    depth_out = torch.zeros(n, device=device)
    label_out = torch.zeros(n, dtype=torch.uint8, device=device)
    conf_out = torch.zeros(n, device=device)
    probs_out = None
    if with_probs and model is not None:
        probs_out = torch.zeros((n, model.num_classes), device=device)
    if grid.count:
        rays = _Rays(grid, cfg, rays_cam, pose, max_depth or cfg.max_depth)
        lo, hi = range_map(cache, cfg, K, rays, size)
        t_start = torch.maximum(rays.t_start, lo)
        t_end = torch.minimum(rays.t_end, hi)
        if use_compiled(compiled, device):
            hits = [_march_compiled(grid, cfg, cache, rays, t_start, t_end)]
        else:
            hits = _march_torch(cfg, cache, rays, t_start, t_end)
        for ids, depth, pos in hits:
            depth_out[ids] = depth
            if model is None:
                continue
            label, conf = cache.label_and_confidence(grid, model, pos)
            label_out[ids] = label
            conf_out[ids] = conf
            if probs_out is not None:
                where = (pos.long() - cache.voxels_per_block).clamp_(min=0)
                scores = grid.flat("scores").index_select(0, where)
                measured = (label > 0)[:, None]
                probs_out[ids] = torch.where(measured, model.posterior(scores), 0)
    return RenderResult(
        depth=depth_out.view(h, w).cpu().numpy(),
        label=label_out.view(h, w).cpu().numpy(),
        confidence=conf_out.view(h, w).cpu().numpy(),
        probs=None if probs_out is None else probs_out.view(h, w, -1).cpu().numpy(),
    )


Hits = tuple[torch.Tensor, torch.Tensor, torch.Tensor]
"""Rays that met the surface: their ids, depths and the flat positions of the voxels hit."""


def _march_torch(
    cfg: MapConfig, cache: RenderCache, rays: _Rays, t_start: torch.Tensor, t_end: torch.Tensor
) -> Iterator[Hits]:
    """The surfaces the rays meet, by vectorised torch operations, in chunks of rays."""
    rid, t_prev, t_hit, f_prev, f_hit = _march_all(cfg, cache, rays, t_start, t_end)
    for part in chunks(rid.numel(), chunk_length(rays.origin.device)):
        ids = rid[part]
        dirs = rays.dirs.index_select(1, ids)
        depth, points = _refine(
            cache, rays.origin, dirs, t_prev[part], t_hit[part], f_prev[part], f_hit[part]
        )
        yield ids, depth, cache.positions(points)


def _march_compiled(
    grid: BlockGrid,
    cfg: MapConfig,
    cache: RenderCache,
    rays: _Rays,
    t_start: torch.Tensor,
    t_end: torch.Tensor,
) -> Hits:
    """The surfaces the rays meet, by the compiled loop (CPU): the same steps as the torch
    march and refinement."""
    layout = np.array([grid.shift, int(cache.strides[0]), int(cache.strides[1])], np.int64)
    constants = np.array([cfg.truncation_voxels, UNSEEN_STEP, 1e-3, 1e-6], np.float32)
    depth, pos, ids = march_rays(
        rays.origin[:, 0].numpy(),
        rays.dirs.numpy(),
        t_start.numpy(),
        t_end.numpy(),
        cache.skip.numpy(),
        cache.index.numpy(),
        cache.tsdf.numpy(),
        layout,
        constants,
        _max_steps(cfg, rays),
    )
    ids = torch.from_numpy(ids)
    return ids, torch.from_numpy(depth)[ids], torch.from_numpy(pos)[ids]


def _max_steps(cfg: MapConfig, rays: _Rays) -> int:
    """A bound on a ray's steps (4 per voxel of its length): a guard against endless loops."""
    return int(4 * float(rays.t_end.max()) / cfg.voxel_size) + 16


class _Rays:
    """Rays in voxel units relative to the index corner, as (3, N) rows, clipped to the index
    box and the depth range; ``t`` is depth along the optical axis in metres."""

    def __init__(
        self,
        grid: BlockGrid,
        cfg: MapConfig,
        rays_cam: torch.Tensor,
        pose: np.ndarray,
        max_depth: float,
    ) -> None:
        device = grid.device
        corner = (grid.origin << grid.shift).to(torch.float64)
        centre = torch.from_numpy(pose[:3, 3]).to(device)
        self.origin = (centre / cfg.voxel_size - corner).float()[:, None]
        self.rot = torch.from_numpy(pose[:3, :3]).float().to(device)
        d = (self.rot * (1.0 / cfg.voxel_size)) @ rays_cam.T
        self.dirs = torch.where(d.abs() < 1e-9, torch.full_like(d, 1e-9), d)
        inv = self.dirs.reciprocal()
        # stay one block inside the index: its outer layer is never allocated
        res = grid.resolution
        lo = (0.0 + res) - self.origin
        hi = (grid.dims << grid.shift).float()[:, None] - res - self.origin
        t0, t1 = lo * inv, hi * inv
        self.t_start = torch.minimum(t0, t1).amax(0).clamp_(min=cfg.min_depth)
        self.t_end = torch.maximum(t0, t1).amin(0).clamp_(max=max_depth)


def range_map(
    cache: RenderCache, cfg: MapConfig, K: np.ndarray, rays: _Rays, size: tuple[int, int]
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per pixel, the depth interval [lo, hi] in which its ray can meet the surface.

    Every surface voxel is splatted over the tiles its footprint touches, carrying its depth
    -+ a margin; each tile keeps the min and max (Open3D builds such a range map from blocks;
    voxels make it tight, so most rays hit within two steps). Tiles that no voxel reaches get
    an empty interval: their rays are not marched at all.
    """
    device = rays.origin.device
    w, h = size
    tile = max(4, w // 40)
    tw, th = -(-w // tile), -(-h // tile)
    vs, zn = cfg.voxel_size, cfg.min_depth
    fx, fy = float(K[0, 0]), float(K[1, 1])
    cx, cy = _scalar(K[0, 2], device), _scalar(K[1, 2], device)
    to_cam = rays.rot.T * vs
    voxels = _visible_voxels(cache, to_cam, rays.origin, K, size, vs, zn)

    def splat(part: slice) -> tuple[torch.Tensor, torch.Tensor]:
        lo = torch.full((th * tw,), float("inf"), device=device)
        hi = torch.zeros(th * tw, device=device)
        x, y, z = to_cam @ (voxels[:, part] - rays.origin)
        iz = z.clamp(min=zn).reciprocal_()
        u = torch.addcmul(cx, x, iz, value=fx)
        v = torch.addcmul(cy, y, iz, value=fy)
        r = iz.mul_(SPLAT_RADIUS * vs * max(fx, fy)).add_(0.5)
        seen = (z > zn) & (u + r >= -0.5) & (u - r <= w - 0.5)
        seen &= (v + r >= -0.5) & (v - r <= h - 0.5)
        k = seen.nonzero().squeeze(1)
        if k.numel() == 0:
            return lo, hi
        u, v, r, z = u[k], v[k], r[k], z[k]
        tx0 = (u - r).div_(tile).floor_().clamp_(0, tw - 1)
        ty0 = (v - r).div_(tile).floor_().clamp_(0, th - 1)
        cols = (u.add_(r).div_(tile).floor_().clamp_(0, tw - 1) - tx0 + 1).long()
        count = cols * (v.add_(r).div_(tile).floor_().clamp_(0, th - 1) - ty0 + 1).long()
        voxel = torch.repeat_interleave(torch.arange(count.numel(), device=device), count)
        first = torch.cumsum(count, 0).sub_(count)
        j = torch.arange(voxel.numel(), device=device).sub_(first.index_select(0, voxel))
        c = cols.index_select(0, voxel)
        row = ty0.long().index_select(0, voxel).add_(j // c)
        tiles = row.mul_(tw).add_(tx0.long().index_select(0, voxel)).add_(j % c)
        zv = z.index_select(0, voxel)
        lo.scatter_reduce_(0, tiles, zv - SPLAT_MARGIN * vs, "amin")
        hi.scatter_reduce_(0, tiles, zv.add_(SPLAT_MARGIN * vs), "amax")
        return lo, hi

    parts = [splat(part) for part in chunks(voxels.shape[1], chunk_length(device))]
    lo = (
        torch.stack([p[0] for p in parts]).amin(0)
        if parts
        else torch.full((th * tw,), float("inf"), device=device)
    )
    hi = (
        torch.stack([p[1] for p in parts]).amax(0) if parts else torch.zeros(th * tw, device=device)
    )
    pv, pu = torch.meshgrid(
        torch.arange(h, device=device) // tile,
        torch.arange(w, device=device) // tile,
        indexing="ij",
    )
    pixel_tile = (pv * tw + pu).view(-1)
    return lo.index_select(0, pixel_tile), hi.index_select(0, pixel_tile)


def _visible_voxels(
    cache: RenderCache,
    to_cam: torch.Tensor,
    origin: torch.Tensor,
    K: np.ndarray,
    size: tuple[int, int],
    vs: float,
    zn: float,
) -> torch.Tensor:
    """The surface voxels (3, S') of the blocks whose bounding sphere meets the frustum."""
    device = origin.device
    w, h = size
    fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
    planes = torch.tensor(
        [
            [fx, 0, cx + 0.5],
            [-fx, 0, w - 0.5 - cx],
            [0, fy, cy + 0.5],
            [0, -fy, h - 0.5 - cy],
            [0, 0, 1.0],
        ],
        device=device,
    )  # fmt: skip  (inward normals of the frustum's sides, then the near plane)
    planes = planes / planes.norm(dim=1, keepdim=True)
    radius = cache.resolution * 0.87 * vs
    dist = planes @ (to_cam @ (cache.splat_centres - origin))
    dist[4] -= zn
    visible = (dist >= -radius).all(0).nonzero().squeeze(1)
    counts = cache.splat_counts.index_select(0, visible)
    first = cache.splat_starts.index_select(0, visible) - (torch.cumsum(counts, 0) - counts)
    k = torch.repeat_interleave(first, counts) + torch.arange(int(counts.sum()), device=device)
    return cache.surface_voxels.index_select(1, k)


@dataclass
class _Marching:
    """Rays in flight: per-ray constants as rows of one tensor (compaction is one gather)."""

    static: torch.Tensor
    """(12, N): direction (3), its inverse (3), its sign (3), 1/|direction|, t_end, ray id."""
    t: torch.Tensor
    t_prev: torch.Tensor
    f_prev: torch.Tensor

    def select(self, k: torch.Tensor) -> _Marching:
        return _Marching(
            self.static.index_select(1, k),
            self.t.index_select(0, k),
            self.t_prev.index_select(0, k),
            self.f_prev.index_select(0, k),
        )

    @staticmethod
    def cat(parts: list[_Marching]) -> _Marching:
        return _Marching(
            torch.cat([p.static for p in parts], 1),
            torch.cat([p.t for p in parts]),
            torch.cat([p.t_prev for p in parts]),
            torch.cat([p.f_prev for p in parts]),
        )


def _march_all(
    cfg: MapConfig, cache: RenderCache, rays: _Rays, t_start: torch.Tensor, t_end: torch.Tensor
) -> tuple[torch.Tensor, ...]:
    """First + to - crossing of every ray: (ray ids, t and TSDF before and at the crossing).

    Chunks take HEAD_STEPS steps each (most rays end there); the unfinished rays of all
    chunks then march on together, so the long tail costs few passes."""
    device = rays.origin.device
    ids = (t_start < t_end).nonzero().squeeze(1)
    found: list[tuple[torch.Tensor, ...]] = []
    length = chunk_length(device)
    max_steps = _max_steps(cfg, rays)

    def head(part: slice) -> _Marching | None:
        k = ids[part]
        dirs = rays.dirs.index_select(1, k)
        static = torch.cat(
            [
                dirs,
                dirs.reciprocal(),
                dirs.sign(),
                (dirs * dirs).sum(0, keepdim=True).rsqrt_(),
                t_end.index_select(0, k)[None],
                k[None].float(),
            ]
        )
        t = t_start.index_select(0, k)
        state = _Marching(static, t, t.clone(), torch.full_like(t, float("nan")))
        return _march(cfg, cache, rays.origin, state, HEAD_STEPS, found, fresh=True)

    rest = [r for r in map(head, chunks(ids.numel(), length)) if r is not None]
    if rest:
        merged = _Marching.cat(rest)
        tails = [merged.select(torch.arange(p.start, p.stop, device=device))
                 for p in chunks(merged.t.numel(), length)]  # fmt: skip
        for state in tails:
            _march(cfg, cache, rays.origin, state, max_steps, found, fresh=False)
    if not found:
        empty = torch.zeros(0, device=device)
        return empty.long(), empty, empty, empty, empty
    return tuple(torch.cat(parts) for parts in zip(*found, strict=True))


def _march(
    cfg: MapConfig,
    cache: RenderCache,
    origin: torch.Tensor,
    state: _Marching,
    steps: int,
    found: list[tuple[torch.Tensor, ...]],
    fresh: bool,
) -> _Marching | None:
    """Advance rays up to ``steps`` times, appending crossings to ``found``; returns the rays
    still live (or None). ``fresh`` rays have no sample yet, so their first cannot hit."""
    res = cache.resolution
    nv = cache.voxels_per_block
    trunc = cfg.truncation_voxels
    live = torch.ones_like(state.t, dtype=torch.bool)
    for step_number in range(steps):
        static, t, f_prev = state.static, state.t, state.f_prev
        dirs, inv_dirs, sign = static[0:3], static[3:6], static[6:9]
        inv_len, t_end = static[9], static[10]
        p = torch.addcmul(origin, dirs, t[None])
        vb = cache.voxels_and_blocks(p)
        cell, lin = (cache.cell_lin @ vb).int()
        entry = cache.skip.index_select(0, cell)
        f = cache.tsdf.index_select(0, entry.clamp(min=0).mul_(nv).add_(lin))
        # in a surface block: sphere tracing, |sdf| + 1 voxel (so that the next sample is
        # likely just behind the surface); elsewhere: leave the empty cube around the cell
        step = torch.nan_to_num(f, nan=UNSEEN_STEP).abs_().mul_(trunc).add_(1.0).mul_(inv_len)
        empty = (entry <= 0).nonzero().squeeze(1)  # few: rays start near the surface
        if empty.numel():
            reach = entry.index_select(0, empty).float().mul_(-res).sub_(res / 2)
            corner = vb[3:].index_select(1, empty).mul_(res).add_(res / 2)
            bound = torch.addcmul(corner, sign.index_select(1, empty), reach[None])
            bound.sub_(p.index_select(1, empty)).mul_(inv_dirs.index_select(1, empty))
            step.index_copy_(0, empty, bound.amin(0).add_(1e-3))
        t_next = torch.minimum(t + step, t_end)
        if fresh and step_number == 0:
            live = t_next < t_end
        else:
            hit = torch.minimum(f_prev, f.neg()) > 0  # f_prev > 0 > f; NaN never hits
            new = hit & live
            if bool(new.any()):
                k = new.nonzero().squeeze(1)
                found.append((static[11, k].long(), state.t_prev[k], t[k], f_prev[k], f[k]))
            live &= ~hit & (t_next < t_end)
        state = _Marching(static, t_next, t, f)
        count = int(live.sum())
        if count == 0:
            return None
        if count < COMPACT_BELOW * t.numel():
            k = live.nonzero().squeeze(1)
            state = state.select(k)
            live = torch.ones_like(state.t, dtype=torch.bool)
    return state.select(live.nonzero().squeeze(1))


def _refine(
    cache: RenderCache,
    origin: torch.Tensor,
    dirs: torch.Tensor,
    t_prev: torch.Tensor,
    t_hit: torch.Tensor,
    f_prev: torch.Tensor,
    f_hit: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Depth of the zero crossing inside [t_prev, t_hit] and the surface points (3, N) in
    voxel units relative to the index corner: linear interpolation of the two samples, then a
    Newton step on the trilinear TSDF."""
    t = torch.addcmul(t_prev, t_hit - t_prev, f_prev / (f_prev - f_hit))
    value, grad = cache.trilinear(torch.addcmul(origin, dirs, t[None]))
    slope = (grad * dirs).sum(0)
    ok = ~torch.isnan(value) & (slope < -1e-6)
    t = torch.where(ok, t - value / slope, t).clamp_(min=t_prev).minimum(t_hit)
    return t, torch.addcmul(origin, dirs, t[None])

"""Projective TSDF integration of one depth frame, with Kimera's label fusion in the band.

Work per frame is vectorised over blocks, never over voxels or pixels in Python (on the CPU
the same steps run as compiled loops, integrate_kernels.py):
1. the blocks a frame touches: a point's box of +-truncation per axis (truncation <= half a
   block) covers exactly 2 blocks per axis, the same 2 for every point in one half-block
   cell; so points are first deduplicated by half-block cell, then each distinct cell adds
   its 8 blocks, deduplicated again, and missing blocks are allocated;
2. every voxel of those blocks is projected into the image (as Open3D's VoxelBlockGrid does);
   voxels in front of the measured depth or at most one truncation behind it take the
   weighted running average of the truncated SDF (Voxblox: weight 1/z^2, fading behind the
   surface, capped); voxels inside the band |sdf| < truncation also take the pixel's label.
   That is mapsam's choice, not Kimera's rule: with voxel carving on, Kimera's fast
   integrator updates the labels of every voxel along the ray, free space included, so a
   ray that passes close by a surface voxel seen from elsewhere votes on it too.
"""

from __future__ import annotations

import numpy as np
import torch

from mapsam.mapping import integrate_kernels as kernels
from mapsam.mapping.blocks import BlockGrid
from mapsam.mapping.chunks import chunk_length, chunks
from mapsam.mapping.compiled import use_compiled
from mapsam.mapping.config import MapConfig
from mapsam.mapping.frame_input import FrameTensors
from mapsam.mapping.semantics import RENORM_AT, RENORM_SHIFT, SCORE_FLOOR, MeasurementModel

_CORNERS = torch.tensor([[i >> 2 & 1, i >> 1 & 1, i & 1] for i in range(8)])


def touched_slots(
    grid: BlockGrid, cfg: MapConfig, points: torch.Tensor, compiled: bool | None = None
) -> torch.Tensor:
    """Slots of every block within the truncation distance (per axis) of a point (3, N),
    allocating the missing ones. Arithmetic in float32 is exact here (< 2^24 index cells).
    ``compiled``: see :func:`~mapsam.mapping.compiled.use_compiled`."""
    device = points.device
    if use_compiled(compiled, device):
        scale = np.float32(2.0 / cfg.block_size)
        half, lo, hi = kernels.half_block_cells(points.contiguous().numpy(), scale)
        grid.ensure_box((lo - 1).tolist(), (hi + 1).tolist())
        cells = kernels.touched_cells(
            half, grid.origin.numpy(), grid.strides.numpy(), *grid.stamps_for_kernels()
        )
        return torch.from_numpy(grid.allocate_cells(cells))
    half = (points * (2.0 / cfg.block_size)).floor_()  # half-block cells
    blocks = (half * 0.5).floor_()
    octant = half.sub_(blocks * 2)  # 0 / 1 per axis: lower / upper half of the block
    grid.ensure_box((blocks.amin(1) - 1).int().tolist(), (blocks.amax(1) + 1).int().tolist())
    rel = blocks.sub_(grid.origin.float()[:, None])
    key = (grid.strides.float() * 8) @ rel + torch.tensor([4.0, 2.0, 1.0], device=device) @ octant
    fine = grid.unique_cells(key.int(), half_blocks=True).long()
    cell, octant_id = fine >> 3, fine & 7
    # per axis: a lower half cell needs its block and the one below, an upper one the one above
    upper = (octant_id[:, None] >> torch.tensor([2, 1, 0], device=device)) & 1
    step = (upper * 2 - 1) * grid.strides
    keys = cell[:, None] + step @ _CORNERS.to(device).T
    return grid.slots_of_cells(grid.unique_cells(keys.reshape(-1)), allocate=True)


def integrate_frame(
    grid: BlockGrid,
    cfg: MapConfig,
    model: MeasurementModel | None,
    frame: FrameTensors,
    K: np.ndarray,
    pose: np.ndarray,
    compiled: bool | None = None,
) -> int:
    """Fuse one prepared frame into ``grid``; returns the number of blocks it touched.
    ``compiled``: see :func:`~mapsam.mapping.compiled.use_compiled`."""
    compiled = use_compiled(compiled, grid.device)
    slots = touched_slots(grid, cfg, frame.points, compiled)
    if slots.numel() == 0:
        return 0
    grid.version += 1
    semantic = model is not None and (frame.labels is not None or frame.scores is not None)
    if compiled:
        found = _integrate_compiled(grid, cfg, semantic, frame, K, pose, slots)
        if semantic:
            _fuse_compiled(grid, model, frame, *found)
        return int(slots.numel())
    device = grid.device
    rot = torch.from_numpy(pose[:3, :3]).to(device)
    # camera coordinates of voxel centres = block part + in-block part, both rotated
    origins = grid.voxel_origins(slots).to(torch.float64) * cfg.voxel_size
    block_cam = ((origins - torch.from_numpy(pose[:3, 3]).to(device)) @ rot).float().T
    local_cam = (((grid.local.to(torch.float64) + 0.5) * cfg.voxel_size) @ rot).float().T
    per_chunk = max(1, chunk_length(device) // grid.voxels_per_block)
    measured = []
    for part in chunks(slots.numel(), per_chunk):
        found = _integrate_blocks(
            grid, cfg, semantic, frame, K, block_cam[:, part], local_cam, slots[part]
        )
        if found is not None:
            measured.append(found)
    if semantic and measured:
        voxel, value = (torch.cat(parts) for parts in zip(*measured, strict=True))
        _fuse_labels(grid, model, frame, voxel, value)
    return int(slots.numel())


def _integrate_blocks(
    grid: BlockGrid,
    cfg: MapConfig,
    semantic: bool,
    frame: FrameTensors,
    K: np.ndarray,
    block_cam: torch.Tensor,
    local_cam: torch.Tensor,
    slots: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor] | None:
    """TSDF update of some blocks; with ``semantic``, also returns the band voxels that have
    a measurement: flat voxel positions and their label ids (hard) or pixels (soft)."""
    device = grid.device
    vs, trunc = cfg.voxel_size, cfg.truncation
    x, y, z = block_cam[:, :, None] + local_cam[:, None, :]  # each (blocks, R^3)
    # nearest pixel, +1 for the padding; a voxel behind the camera lands far off the image
    # (only one within 1 mm of the optical axis could not, and it would just be free space)
    w, h = frame.size
    iz = z.clamp(min=1e-6).reciprocal_()
    u = torch.addcmul(_scalar(K[0, 2] + 1.5, device), x, iz, value=float(K[0, 0]))
    v = torch.addcmul(_scalar(K[1, 2] + 1.5, device), y, iz, value=float(K[1, 1]))
    u = u.clamp_(0, w + 1.5).trunc_()
    v = v.clamp_(0, h + 1.5).trunc_()
    pix = torch.addcmul(u, v, _scalar(w + 2, device)).view(-1).int()
    depth = frame.depth.index_select(0, pix).view(z.shape)
    weight = frame.weight.index_select(0, pix).view(z.shape)
    sdf = depth.sub_(z)
    if cfg.weight_dropoff:  # also 0 behind -truncation, which ends the update there
        weight.mul_((sdf + trunc).mul_(1.0 / (trunc - vs)).clamp_(0, 1))
    else:
        weight.mul_(sdf >= -trunc)
    tsdf_obs = (sdf * (1.0 / trunc)).clamp_(max=1.0)

    tsdf_all, weight_all = grid.data["tsdf"], grid.data["weight"]
    tsdf_old = tsdf_all.index_select(0, slots)
    weight_old = weight_all.index_select(0, slots)
    weight_new = weight_old.add_(weight)
    ratio = weight.div(weight_new.clamp(min=1e-20))
    tsdf_old.addcmul_(tsdf_obs.sub_(tsdf_old), ratio)
    tsdf_all.index_copy_(0, slots, tsdf_old)
    weight_all.index_copy_(0, slots, weight_new.clamp_(max=cfg.max_weight))
    if not semantic:
        return None
    # band: |sdf| < truncation with a usable depth (weight > 0 holds sdf > -truncation);
    # float arithmetic, as torch's comparisons into bool tensors are slow on the CPU
    band = (sdf.neg_().add_(trunc)).clamp_(min=0).mul_(weight).sign_().view(-1)
    nv = grid.voxels_per_block
    if frame.labels is not None:
        value = frame.labels.index_select(0, pix).mul_(band)
        inside = value.nonzero().squeeze(1)
        value = value.index_select(0, inside)
    else:
        inside = band.nonzero().squeeze(1)
        value = pix.index_select(0, inside)
    positions = (slots * nv)[:, None] + torch.arange(nv, device=device)
    voxel = positions.view(-1).index_select(0, inside)
    return voxel, value


def _integrate_compiled(
    grid: BlockGrid,
    cfg: MapConfig,
    semantic: bool,
    frame: FrameTensors,
    K: np.ndarray,
    pose: np.ndarray,
    slots: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`_integrate_blocks` of all blocks in one compiled loop (CPU tensors), which also
    places the voxels in the camera; the band voxels come with their pixels."""
    w, h = frame.size
    trunc = cfg.truncation
    camera = np.array([K[0, 0], K[1, 1], K[0, 2] + 1.5, K[1, 2] + 1.5, w + 1.5, h + 1.5])
    limits = np.array([trunc, 1 / trunc, 1 / (trunc - cfg.voxel_size), cfg.max_weight, 1e-6, 1e-20])
    hard = frame.labels is not None
    voxel, pix = kernels.update_voxels(
        grid.coords.numpy(),
        slots.numpy(),
        grid.shift,
        cfg.voxel_size,
        pose,
        frame.depth.numpy(),
        frame.weight.numpy(),
        frame.labels.numpy() if hard else frame.depth.numpy()[:0],
        (1 if hard else 2) if semantic else 0,
        camera.astype(np.float32),
        w + 2,
        limits.astype(np.float32),
        cfg.weight_dropoff,
        grid.data["tsdf"].numpy(),
        grid.data["weight"].numpy(),
    )
    return torch.from_numpy(voxel), torch.from_numpy(pix)


def _scalar(value: float, device: torch.device) -> torch.Tensor:
    return torch.tensor(float(value), device=device)


def _fuse_labels(
    grid: BlockGrid,
    model: MeasurementModel,
    frame: FrameTensors,
    voxel: torch.Tensor,
    value: torch.Tensor,
) -> None:
    """Kimera's update of band voxels (flat positions, each once) from their pixels' labels
    (``value``: float label ids) or soft scores (``value``: pixel numbers); see semantics.py."""
    scores = grid.flat("scores")
    if frame.labels is not None:
        flat = scores.view(-1)
        pos = voxel * scores.shape[1] + value.long().sub_(1)
        top = flat.index_select(0, pos).add_(1)
        flat.index_copy_(0, pos, top)
    else:
        rows = frame.scores.index_select(0, value)
        keep = (rows != 0).any(1).nonzero().squeeze(1)
        voxel = voxel.index_select(0, keep)
        new = scores.index_select(0, voxel).add_(rows.index_select(0, keep).to(scores.dtype))
        scores.index_copy_(0, voxel, new)
        top = new.amax(1) if new.numel() else new.new_zeros(0)
    offset = grid.flat("offset")
    offset.index_add_(0, voxel, torch.full_like(voxel, 1, dtype=offset.dtype), alpha=model.log_miss)
    if top.numel() and bool(top.max() >= RENORM_AT):
        _renormalise(scores, offset, voxel[top >= RENORM_AT], model)


def _fuse_compiled(
    grid: BlockGrid,
    model: MeasurementModel,
    frame: FrameTensors,
    voxel: torch.Tensor,
    pix: torch.Tensor,
) -> None:
    """:func:`_fuse_labels` as one compiled loop over the band voxels and their pixels
    ``pix``, with the same float16 scores bit for bit (float32 scores take the torch update)."""
    scores, offset = grid.flat("scores"), grid.flat("offset")
    hard = frame.labels is not None
    if scores.dtype != torch.float16:
        _fuse_labels(grid, model, frame, voxel, frame.labels.index_select(0, pix) if hard else pix)
        return
    none = np.empty((0, scores.shape[1]), np.float32)  # the unused input
    fused, top = kernels.fuse_labels(
        voxel.numpy(),
        pix.numpy(),
        frame.labels.numpy() if hard else none.reshape(0),
        none if hard else frame.scores.numpy(),
        scores.numpy().view(np.uint16),
        offset.numpy(),
        np.float32(model.log_miss),
    )
    if top.size and top.max() >= RENORM_AT:
        _renormalise(scores, offset, torch.from_numpy(fused[top >= RENORM_AT]), model)


def _renormalise(
    scores: torch.Tensor, offset: torch.Tensor, voxel: torch.Tensor, model: MeasurementModel
) -> None:
    """Shift high scores down (rare: ~1000 measurements of one voxel), keeping L unchanged."""
    rows = (scores.index_select(0, voxel).float() - RENORM_SHIFT).clamp_(min=SCORE_FLOOR)
    scores.index_copy_(0, voxel, rows.to(scores.dtype))
    offset.index_add_(
        0, voxel, torch.full_like(voxel, 1, dtype=offset.dtype), alpha=RENORM_SHIFT * model.log_odds
    )

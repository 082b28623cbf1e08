"""Ray marching compiled for the CPU (numba): each ray marched and refined in one loop.

The vectorised torch march in raycast.py spends most of a frame on thousands of eager
operations over shrinking sets of live rays; here each ray runs its own loop, with the same
steps: sphere tracing in surface blocks, leaving the empty cube around other cells, the first
+ to - crossing, linear interpolation and one Newton step on the trilinear TSDF. The
arithmetic is the torch path's in float32, with a fused multiply-add where torch's
``addcmul`` fuses, so on the CPU both render the same (bit for bit in the tests). CUDA keeps
the torch path.
"""

from __future__ import annotations

import numba
import numpy as np

from mapsam.mapping.compiled import fma, jit, parallel_jit


@jit
def _voxel(ix: np.int64, iy: np.int64, iz: np.int64, grid: np.ndarray, index: np.ndarray) -> int:
    """Flat position (slot + 1) * R^3 + voxel of a voxel given by its integer coordinates
    relative to the index corner; ``grid`` = (shift, stride x, stride y) of the index, and
    ``index`` maps cells to slot + 1 (0: no block, whose position is the NaN block)."""
    shift = grid[0]
    res = np.int64(1) << shift
    bx, by, bz = ix >> shift, iy >> shift, iz >> shift
    cell = bx * grid[1] + by * grid[2] + bz
    lin = ((ix - (bx << shift)) * res + (iy - (by << shift))) * res + (iz - (bz << shift))
    return np.int64(index[cell]) * (res * res * res) + lin


@parallel_jit
def march_rays(
    origin: np.ndarray,
    dirs: np.ndarray,
    t_start: np.ndarray,
    t_end: np.ndarray,
    skip: np.ndarray,
    index: np.ndarray,
    tsdf: np.ndarray,
    grid: np.ndarray,
    constants: np.ndarray,
    max_steps: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Depth of every ray's first surface (0: none), the surface points' flat voxel
    positions, and the ids of the rays that hit.

    ``origin`` (3,) and ``dirs`` (3, N) are in voxels relative to the index corner, per metre
    of depth; ``skip`` maps cells to slot + 1 of a surface block or minus the blocks to the
    nearest one; ``tsdf`` is flat with NaN for unobserved voxels and block 0;
    ``constants`` = (truncation in voxels, TSDF assumed where unobserved, the nudge past an
    empty cube, the least slope a Newton step trusts). Rays are independent, so they may run
    on several threads.
    """
    shift = grid[0]
    res = np.float32(np.int64(1) << shift)
    half = res / np.float32(2.0)
    nv = np.int64(1) << (3 * shift)
    trunc, unseen, nudge, min_slope = constants[0], constants[1], constants[2], constants[3]
    one, zero = np.float32(1.0), np.float32(0.0)
    n = dirs.shape[1]
    depth = np.zeros(n, dtype=np.float32)
    where = np.zeros(n, dtype=np.int64)
    hit = np.zeros(n, dtype=np.bool_)
    ox, oy, oz = origin[0], origin[1], origin[2]
    for r in numba.prange(n):
        t, end = t_start[r], t_end[r]
        if not t < end:
            continue
        dx, dy, dz = dirs[0, r], dirs[1, r], dirs[2, r]
        inv_len = one / np.sqrt(dx * dx + dy * dy + dz * dz)
        t_prev, f_prev = t, np.float32(np.nan)
        found = False
        for _ in range(max_steps):
            px, py, pz = fma(dx, t, ox), fma(dy, t, oy), fma(dz, t, oz)
            vx, vy, vz = np.floor(px), np.floor(py), np.floor(pz)
            bx = np.floor(vx * (one / res))
            by = np.floor(vy * (one / res))
            bz = np.floor(vz * (one / res))
            cell = np.int64(bx) * grid[1] + np.int64(by) * grid[2] + np.int64(bz)
            entry = np.int64(skip[cell])
            lin = np.int64((vx - bx * res) * res * res + (vy - by * res) * res + (vz - bz * res))
            f = tsdf[max(entry, 0) * nv + lin]
            if entry > 0:
                step = ((abs(unseen if np.isnan(f) else f)) * trunc + one) * inv_len
            else:  # leave the empty cube (of -entry blocks less a half) around the cell
                reach = np.float32(-entry) * res - half
                sx = (bx * res + half + (reach if dx > 0 else -reach) - px) * (one / dx)
                sy = (by * res + half + (reach if dy > 0 else -reach) - py) * (one / dy)
                sz = (bz * res + half + (reach if dz > 0 else -reach) - pz) * (one / dz)
                step = min(sx, sy, sz) + nudge
            if f_prev > zero and f < zero:  # NaN never crosses
                found = True
                break
            t_next = min(t + step, end)
            if not t_next < end:
                break
            t_prev, f_prev, t = t, f, t_next
        if not found:
            continue
        # linear interpolation of the two samples, then a Newton step on the trilinear TSDF
        t_hit = t
        t = fma(t_hit - t_prev, f_prev / (f_prev - f), t_prev)
        qx = fma(dx, t, ox) - np.float32(0.5)
        qy = fma(dy, t, oy) - np.float32(0.5)
        qz = fma(dz, t, oz) - np.float32(0.5)
        fx, fy, fz = np.floor(qx), np.floor(qy), np.floor(qz)
        ix, iy, iz = np.int64(fx), np.int64(fy), np.int64(fz)
        fx, fy, fz = qx - fx, qy - fy, qz - fz
        # the trilinear corners vXYZ; differences along x, then y, then z
        v000 = tsdf[_voxel(ix, iy, iz, grid, index)]
        v001 = tsdf[_voxel(ix, iy, iz + 1, grid, index)]
        v010 = tsdf[_voxel(ix, iy + 1, iz, grid, index)]
        v011 = tsdf[_voxel(ix, iy + 1, iz + 1, grid, index)]
        v100 = tsdf[_voxel(ix + 1, iy, iz, grid, index)]
        v101 = tsdf[_voxel(ix + 1, iy, iz + 1, grid, index)]
        v110 = tsdf[_voxel(ix + 1, iy + 1, iz, grid, index)]
        v111 = tsdf[_voxel(ix + 1, iy + 1, iz + 1, grid, index)]
        d00, d01, d10, d11 = v100 - v000, v101 - v001, v110 - v010, v111 - v011
        a00, a01 = fma(d00, fx, v000), fma(d01, fx, v001)
        a10, a11 = fma(d10, fx, v010), fma(d11, fx, v011)
        ty0, ty1 = a10 - a00, a11 - a01
        ay0, ay1 = fma(ty0, fy, a00), fma(ty1, fy, a01)
        gz = ay1 - ay0
        value = fma(gz, fz, ay0)
        gy = fma(ty1 - ty0, fz, ty0)
        dxy0, dxy1 = fma(d10 - d00, fy, d00), fma(d11 - d01, fy, d01)
        gx = fma(dxy1 - dxy0, fz, dxy0)
        slope = gx * dx + gy * dy + gz * dz
        if not np.isnan(value) and slope < -min_slope:
            t = t - value / slope
        t = min(max(t, t_prev), t_hit)
        depth[r] = t
        sx, sy, sz = np.floor(fma(dx, t, ox)), np.floor(fma(dy, t, oy)), np.floor(fma(dz, t, oz))
        where[r] = _voxel(np.int64(sx), np.int64(sy), np.int64(sz), grid, index)
        hit[r] = True
    return depth, where, np.nonzero(hit)[0]

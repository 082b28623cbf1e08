"""Integration compiled for the CPU (numba): one loop over points and voxels per frame.

The vectorised torch path in integrate.py issues some 600 eager operations per frame, and on
the CPU each costs microseconds plus a pass over memory; these loops do the same work in one
pass, twice as fast. They follow the torch path step for step in float32 (same constants,
same order of operations, a fused multiply-add where torch's ``addcmul`` fuses), so on the CPU
both give the same blocks and voxels (bit for bit in the tests). CUDA keeps the torch path,
which suits a GPU's few large launches.
"""

from __future__ import annotations

import numpy as np

from mapsam.mapping.compiled import float_to_half, fma, half_to_float, jit


@jit
def half_block_cells(points: np.ndarray, scale: np.float32) -> np.ndarray:
    """Half-block cell coordinates (3, N) int64 of world points (3, N) float32:
    floor(point * scale), scale = 2 / block size."""
    n = points.shape[1]
    out = np.empty((3, n), dtype=np.int64)
    for a in range(3):
        for i in range(n):
            out[a, i] = np.int64(np.floor(points[a, i] * scale))
    return out


@jit
def touched_cells(
    half: np.ndarray,
    origin: np.ndarray,
    strides: np.ndarray,
    fine_stamp: np.ndarray,
    stamp: np.ndarray,
    mark: np.int32,
) -> np.ndarray:
    """Distinct index cells of the blocks within the truncation of each point, from the points'
    half-block cells (3, N); the grid's index must cover them with a margin of one block.

    A point's box of +-truncation (<= half a block) spans its block and, per axis, the one
    below (lower half) or above (upper half). Each distinct half-block cell is expanded once;
    ``fine_stamp`` / ``stamp`` remember what was seen, by writing ``mark``.
    """
    n = half.shape[1]
    out = np.empty(8 * n, dtype=np.int64)
    count = 0
    for i in range(n):
        cell = np.int64(0)
        fine = np.int64(0)
        for a in range(3):
            h = half[a, i]
            b = h >> 1
            cell += (b - origin[a]) * strides[a]
            fine = fine * 2 + (h - 2 * b)
        key = cell * 8 + fine
        if fine_stamp[key] == mark:
            continue
        fine_stamp[key] = mark
        for corner in range(8):
            c = cell
            for a in range(3):
                if corner >> (2 - a) & 1:
                    c += strides[a] if fine >> (2 - a) & 1 else -strides[a]
            if stamp[c] != mark:
                stamp[c] = mark
                out[count] = c
                count += 1
    return out[:count]


@jit
def update_voxels(
    block_cam: np.ndarray,
    local_cam: np.ndarray,
    slots: np.ndarray,
    depth: np.ndarray,
    weight: np.ndarray,
    labels: np.ndarray,
    band_mode: int,
    camera: np.ndarray,
    width: int,
    limits: np.ndarray,
    dropoff: bool,
    tsdf: np.ndarray,
    weights: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """TSDF update of the blocks at ``slots`` (their voxel centres in camera coordinates are
    ``block_cam`` (3, B) + ``local_cam`` (3, R^3)); returns the band voxels' flat positions and
    pixels: none (``band_mode`` 0), those whose pixel has a label (1), or all (2).

    ``camera`` = (fx, fy, cx + 1.5, cy + 1.5, W + 1.5, H + 1.5) and ``limits`` = (truncation,
    1 / truncation, 1 / (truncation - voxel), max weight, 1e-6, 1e-20), all float32; images
    are padded to ``width`` = W + 2 columns.
    """
    fx, fy, cx, cy, u_max, v_max = camera[0], camera[1], camera[2], camera[3], camera[4], camera[5]
    trunc, inv_trunc, inv_span, max_weight = limits[0], limits[1], limits[2], limits[3]
    z_min, w_min = limits[4], limits[5]
    zero, one = np.float32(0.0), np.float32(1.0)
    nv = local_cam.shape[1]
    voxels = np.empty(slots.shape[0] * nv if band_mode else 0, dtype=np.int64)
    pixels = np.empty(voxels.shape[0], dtype=np.int32)
    count = 0
    for b in range(slots.shape[0]):
        slot = slots[b]
        bx, by, bz = block_cam[0, b], block_cam[1, b], block_cam[2, b]
        for k in range(nv):
            x = bx + local_cam[0, k]
            y = by + local_cam[1, k]
            z = bz + local_cam[2, k]
            iz = one / max(z, z_min)
            u = np.trunc(min(max(fma(fx * x, iz, cx), zero), u_max))
            v = np.trunc(min(max(fma(fy * y, iz, cy), zero), v_max))
            pix = np.int64(u) + np.int64(v) * width
            wgt = weight[pix]
            if wgt == zero:
                continue
            sdf = depth[pix] - z
            if dropoff:
                wgt = wgt * min(max((sdf + trunc) * inv_span, zero), one)
            elif sdf < -trunc:
                wgt = zero
            if wgt == zero:
                continue
            obs = min(sdf * inv_trunc, one)
            old = tsdf[slot, k]
            total = weights[slot, k] + wgt
            tsdf[slot, k] = fma(obs - old, wgt / max(total, w_min), old)
            weights[slot, k] = min(total, max_weight)
            if band_mode and sdf < trunc and (band_mode == 2 or labels[pix] != zero):
                voxels[count] = slot * nv + k
                pixels[count] = pix
                count += 1
    return voxels[:count], pixels[:count]


@jit
def usable_depth(
    depth: np.ndarray,
    depth_range: np.ndarray,
    inverse_square: bool,
    planes: np.ndarray,
    stride: int,
    rays: np.ndarray,
    rotation: np.ndarray,
    centre: np.ndarray,
) -> np.ndarray:
    """Fill ``planes[0]`` / ``planes[1]`` (H+2, W+2) inside their zero border with the usable
    depth (``depth_range[0]`` < d < ``depth_range[1]``, float32; NaN and inf are not) and its
    weight (1 / d^2, or 1); returns the world points (3, M) of the usable samples of
    ``depth[::stride, ::stride]``, whose camera rays (z = 1) are ``rays`` (3, samples)."""
    h, w = depth.shape
    low, high = depth_range[0], depth_range[1]
    zero, one = np.float32(0.0), np.float32(1.0)
    for i in range(h):
        for j in range(w):
            d = np.float32(depth[i, j])
            if not ((d - low) * (high - d) > zero):  # as the torch path: NaN, inf fail here
                d = zero
            planes[0, i + 1, j + 1] = d
            weight = (one / (d * d) if inverse_square else one) if d != zero else zero
            planes[1, i + 1, j + 1] = weight if weight != np.inf else zero
    cols = (w + stride - 1) // stride
    rows = (h + stride - 1) // stride
    points = np.empty((3, rows * cols), dtype=np.float32)
    count = 0
    for r in range(rows):
        for c in range(cols):
            d = planes[0, r * stride + 1, c * stride + 1]
            if d == zero:
                continue
            k = r * cols + c
            x, y, z = rays[0, k] * d, rays[1, k] * d, rays[2, k] * d
            for a in range(3):
                points[a, count] = (
                    rotation[a, 0] * x + rotation[a, 1] * y + rotation[a, 2] * z + centre[a]
                )
            count += 1
    return points[:, :count]


@jit
def fuse_labels(
    voxel: np.ndarray,
    pixel: np.ndarray,
    labels: np.ndarray,
    increments: np.ndarray,
    scores: np.ndarray,
    offset: np.ndarray,
    log_miss: np.float32,
) -> tuple[np.ndarray, np.ndarray]:
    """Kimera's update of band voxels (flat positions, each once) from their pixels: a hard
    label (``labels``, float NYU40 ids, when not empty) adds 1 to its class score, else the
    soft ``increments`` (pixels, C) float32 add to all (pixels whose row is all 0 are
    skipped); every updated voxel's ``offset`` gains ``log_miss``. ``scores`` (voxels, C) are
    float16 bits (uint16), rounded to half after each add as torch's half tensors are.
    Returns the updated voxels and each one's highest score (for renormalising)."""
    hard = labels.shape[0] > 0
    n = voxel.shape[0]
    classes = scores.shape[1]
    kept = np.empty(n, dtype=np.int64)
    top = np.empty(n, dtype=np.float32)
    count = 0
    for i in range(n):
        v = voxel[i]
        p = pixel[i]
        if hard:
            c = np.int64(labels[p]) - 1
            new = float_to_half(half_to_float(scores[v, c]) + np.float32(1.0))
            scores[v, c] = new
            best = half_to_float(new)
        else:
            measured = False
            for c in range(classes):
                if increments[p, c] != 0:
                    measured = True
                    break
            if not measured:
                continue
            best = -np.inf
            for c in range(classes):
                add = half_to_float(float_to_half(increments[p, c]))
                new = float_to_half(half_to_float(scores[v, c]) + add)
                scores[v, c] = new
                best = max(best, half_to_float(new))
        offset[v] += log_miss
        kept[count] = v
        top[count] = best
        count += 1
    return kept[:count], top[:count]

"""Integration compiled for the CPU (numba): one loop over points and voxels per frame.

The vectorised torch path in integrate.py issues some 600 eager operations per frame, and on
the CPU each costs microseconds plus a pass over memory; these loops do the same work in one
pass, twice as fast. They follow the torch path step for step in float32 (same constants,
same order of operations, a fused multiply-add where torch's ``addcmul`` fuses), so on the CPU
both give the same blocks and voxels (bit for bit in the tests). CUDA keeps the torch path,
which suits a GPU's few large launches.
"""

from __future__ import annotations

import numba
import numpy as np

from mapsam.mapping.compiled import float_to_half, fma, half_to_float, jit, parallel_jit


@jit
def half_block_cells(
    points: np.ndarray, scale: np.float32
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Half-block cell coordinates (3, N) int64 of world points (3, N >= 1) float32:
    floor(point * scale), scale = 2 / block size; and the lowest and highest block coordinate
    per axis (3,) among them."""
    n = points.shape[1]
    out = np.empty((3, n), dtype=np.int64)
    lo = np.empty(3, dtype=np.int64)
    hi = np.empty(3, dtype=np.int64)
    for a in range(3):
        low = high = np.int64(np.floor(points[a, 0] * scale))
        for i in range(n):
            h = np.int64(np.floor(points[a, i] * scale))
            out[a, i] = h
            low = min(low, h)
            high = max(high, h)
        lo[a] = low >> 1
        hi[a] = high >> 1
    return out, lo, hi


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
def allocate_slots(
    cells: np.ndarray,
    index: np.ndarray,
    coords: np.ndarray,
    count: int,
    origin: np.ndarray,
    dims: np.ndarray,
) -> tuple[np.ndarray, int]:
    """Storage slots of distinct index cells, allocating missing blocks from slot ``count`` on
    in ascending cell order (as ``BlockGrid.slots_of_cells``): writes ``index`` and the new
    blocks' ``coords`` and returns the slots and how many were allocated. When ``coords``
    (capacity, 3) has no room for them it writes nothing and returns minus that number."""
    n = cells.shape[0]
    slots = np.empty(n, dtype=np.int64)
    fresh = np.empty(n, dtype=np.int64)
    added = 0
    for i in range(n):
        slots[i] = index[cells[i]]
        if slots[i] < 0:
            fresh[added] = cells[i]
            added += 1
    if added == 0:
        return slots, 0
    if count + added > coords.shape[0]:
        return slots, -added
    fresh = np.sort(fresh[:added])
    for j in range(added):
        index[fresh[j]] = count + j
        rest = fresh[j]
        for a in range(2, -1, -1):  # cell = (x * dims[1] + y) * dims[2] + z
            coords[count + j, a] = rest % dims[a] + origin[a]
            rest //= dims[a]
    for i in range(n):
        slots[i] = index[cells[i]]
    return slots, added


@parallel_jit
def update_voxels(
    coords: np.ndarray,
    slots: np.ndarray,
    shift: int,
    voxel: float,
    pose: np.ndarray,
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
    """TSDF update of the blocks at ``slots`` (block coordinates ``coords[slot]``, blocks of
    2^shift voxels per side, camera-to-world ``pose`` float64); returns the band voxels' flat
    positions and pixels: none (``band_mode`` 0), those whose pixel has a label (1), or all (2).

    Voxel centres in camera coordinates are a block part plus an in-block part, each rotated
    in float64 and rounded to float32, as in the torch path. ``camera`` = (fx, fy, cx + 1.5,
    cy + 1.5, W + 1.5, H + 1.5) and ``limits`` = (truncation, 1 / truncation,
    1 / (truncation - voxel), max weight, 1e-6, 1e-20), all float32; images are padded to
    ``width`` = W + 2 columns. Blocks are independent, so they may run on several threads;
    each writes its band voxels into its own stretch, gathered in block order at the end.
    """
    fx, fy, cx, cy, u_max, v_max = camera[0], camera[1], camera[2], camera[3], camera[4], camera[5]
    trunc, inv_trunc, inv_span, max_weight = limits[0], limits[1], limits[2], limits[3]
    z_min, w_min = limits[4], limits[5]
    zero, one = np.float32(0.0), np.float32(1.0)
    side = 1 << shift
    nv = side**3
    local_cam = np.empty((3, nv), dtype=np.float32)
    for k in range(nv):
        p0 = ((k >> 2 * shift) + 0.5) * voxel
        p1 = (((k >> shift) & (side - 1)) + 0.5) * voxel
        p2 = ((k & (side - 1)) + 0.5) * voxel
        for a in range(3):
            local_cam[a, k] = np.float32(p0 * pose[0, a] + p1 * pose[1, a] + p2 * pose[2, a])
    voxels = np.empty(slots.shape[0] * nv if band_mode else 0, dtype=np.int64)
    pixels = np.empty(voxels.shape[0], dtype=np.int32)
    found = np.zeros(slots.shape[0], dtype=np.int64)
    for b in numba.prange(slots.shape[0]):
        slot = slots[b]
        start = b * nv if band_mode else 0
        count = start
        d0 = np.float64(coords[slot, 0] << shift) * voxel - pose[0, 3]
        d1 = np.float64(coords[slot, 1] << shift) * voxel - pose[1, 3]
        d2 = np.float64(coords[slot, 2] << shift) * voxel - pose[2, 3]
        bx = np.float32(d0 * pose[0, 0] + d1 * pose[1, 0] + d2 * pose[2, 0])
        by = np.float32(d0 * pose[0, 1] + d1 * pose[1, 1] + d2 * pose[2, 1])
        bz = np.float32(d0 * pose[0, 2] + d1 * pose[1, 2] + d2 * pose[2, 2])
        for k in range(nv):
            x = bx + local_cam[0, k]
            y = by + local_cam[1, k]
            z = bz + local_cam[2, k]
            iz = one / max(z, z_min)
            u = min(max(fma(fx * x, iz, cx), zero), u_max)  # >= 0: int() truncates as trunc
            v = min(max(fma(fy * y, iz, cy), zero), v_max)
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
        found[b] = count - start
    total = 0
    for b in range(found.shape[0]):  # in place: block b's stretch starts at or after total
        for i in range(found[b]):
            voxels[total + i] = voxels[b * nv + i]
            pixels[total + i] = pixels[b * nv + i]
        total += found[b]
    return voxels[:total], pixels[:total]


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
    """Zero the one-pixel border of every plane (P, H+2, W+2) and fill ``planes[0]`` /
    ``planes[1]`` inside it with the usable depth (``depth_range[0]`` < d < ``depth_range[1]``,
    float32; NaN and inf are not) and its weight (1 / d^2, or 1); returns the world points
    (3, M) of the usable samples of ``depth[::stride, ::stride]``, whose camera rays (z = 1)
    are ``rays`` (3, samples)."""
    h, w = depth.shape
    low, high = depth_range[0], depth_range[1]
    zero, one = np.float32(0.0), np.float32(1.0)
    for p in range(planes.shape[0]):
        planes[p, 0, :] = zero
        planes[p, h + 1, :] = zero
        planes[p, :, 0] = zero
        planes[p, :, w + 1] = zero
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

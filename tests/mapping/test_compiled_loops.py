"""The compiled CPU loops (numba) against the torch operations that CUDA runs: the same map,
the same renders."""

from __future__ import annotations

import numba
import numpy as np
import pytest
import torch

from mapsam.mapping import MapConfig, SemanticMap
from mapsam.mapping.compiled import use_compiled
from mapsam.mapping.frame_input import prepare_frame
from mapsam.testing.analytic_scene import furnished_room, look_at, orbit_poses, pinhole

SIZE = (96, 72)
K = pinhole(SIZE)


# -- compiled CPU loops against the torch operations (CUDA's path) -------------------------
def _maps_both_ways(cfg, frames, **kind):
    maps = []
    for compiled in (False, True):
        smap = SemanticMap(cfg, compiled=compiled)
        for f in frames:
            if kind.get("soft"):
                probs = np.eye(40, dtype=np.float32)[np.maximum(f.gt, 1) - 1] * 0.7 + 0.3 / 40
                assert smap.integrate(f.depth, f.K_depth, f.pose, probs=probs)
            else:
                assert smap.integrate(f.depth, f.K_depth, f.pose, labels=f.gt if kind else None)
        maps.append(smap)
    return maps


@pytest.mark.parametrize(
    "cfg, kind",
    [
        (MapConfig(voxel_size=0.05, semantics=False), {}),
        (MapConfig(voxel_size=0.05), {"hard": True}),
        (MapConfig(voxel_size=0.04, weighting="constant", weight_dropoff=False), {"soft": True}),
    ],
    ids=["geometry", "hard-labels", "soft-constant-weight"],
)
def test_compiled_loops_map_and_render_as_the_torch_path(cfg, kind):
    """The same blocks in the same slots, the same voxels and the same renders (to rounding:
    the loops follow torch's float32 operations, fused multiply-adds included)."""
    room = furnished_room()
    frames = room.frames(orbit_poses(room, 8), K, SIZE)
    torch_map, compiled_map = _maps_both_ways(cfg, frames, **kind)
    assert compiled_map.compiled and not torch_map.compiled
    a, b = torch_map.grid, compiled_map.grid
    assert a.count == b.count > 0 and torch.equal(a.coords[: a.count], b.coords[: b.count])
    for name in a.data:
        x, y = a.data[name][: a.count].float(), b.data[name][: b.count].float()
        assert ((x - y).abs() > 1e-5).float().mean() < 1e-4, name
    for pose in orbit_poses(room, 5)[1:3]:
        ra, rb = torch_map.render(K, pose, SIZE), compiled_map.render(K, pose, SIZE)
        assert ra.hit.mean() > 0.5
        assert (ra.hit != rb.hit).mean() < 1e-3
        both = ra.hit & rb.hit
        assert np.abs(ra.depth[both] - rb.depth[both]).max() < 1e-3
        assert (ra.label != rb.label).mean() < 1e-3


def test_compiled_depth_checks_agree_with_the_torch_path():
    """NaN, +-inf, zero and out-of-range depth are 'no measurement' both ways, exactly."""
    cfg = MapConfig()
    h, w = 6, 8
    depth = np.linspace(0.0, 6.0, h * w, dtype=np.float32).reshape(h, w)
    depth[0, :4] = [np.nan, np.inf, -np.inf, -1.0]
    rays = torch.rand((3, h * w), generator=torch.Generator().manual_seed(0))
    pose = look_at(np.array([0.5, -0.2, 1.0]), np.array([2.0, 1.0, 0.5]))
    frames = [
        prepare_frame(cfg, None, depth, pose, rays, 1, None, None, None, torch.device("cpu"), c)
        for c in (False, True)
    ]
    assert torch.equal(frames[0].depth, frames[1].depth)
    assert torch.equal(frames[0].weight, frames[1].weight)
    assert torch.equal(frames[0].points, frames[1].points)
    usable = (depth > cfg.min_depth) & (depth < cfg.max_depth)
    assert frames[1].points.shape[1] == usable.sum()


def test_compiled_half_floats_convert_as_numpy():
    """Scores are float16 bits in the loops: every half converts exactly, and float32 values
    (ties, subnormals, overflow) round to the half numpy (and torch) gives."""

    from mapsam.mapping.compiled import float_to_half, half_to_float

    @numba.njit
    def both(bits, values):
        wide = np.empty(bits.size, np.float32)
        narrow = np.empty(values.size, np.uint16)
        for i in range(bits.size):
            wide[i] = half_to_float(bits[i])
        for i in range(values.size):
            narrow[i] = float_to_half(values[i])
        return wide, narrow

    bits = np.arange(1 << 16, dtype=np.uint32).astype(np.uint16)
    rng = np.random.default_rng(0)
    values = np.concatenate([
        rng.normal(0, 300, 10000), rng.normal(0, 1e-5, 1000), [65504, 65520, 1e6, -1e6, 0.0],
        np.arange(2049, 2100, 2, dtype=np.float64),  # halfway between halves: ties to even
    ]).astype(np.float32)  # fmt: skip
    wide, narrow = both(bits, values)
    assert np.array_equal(wide, bits.view(np.float16).astype(np.float32), equal_nan=True)
    with np.errstate(over="ignore"):  # 65520 and up round to inf, as intended
        assert np.array_equal(narrow, values.astype(np.float16).view(np.uint16))


def test_compiled_loops_are_for_the_cpu_only():
    assert use_compiled(None, torch.device("cpu")) and not use_compiled(None, torch.device("cuda"))
    assert not use_compiled(False, torch.device("cpu"))
    with pytest.raises(ValueError, match="CPU"):
        use_compiled(True, torch.device("cuda"))

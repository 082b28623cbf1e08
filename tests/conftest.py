"""Shared test helpers: tiny ScanNet-layout scenes written with mapsam's own writer."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mapsam.data import Frame, SceneWriter


def plane_depth(K: np.ndarray, size: tuple[int, int], z0: float = 2.0, slope: float = 0.5):
    """Depth of the plane z = z0 + slope * x seen by camera K: a known analytic surface."""
    w, h = size
    a = (np.arange(w) - K[0, 2]) / K[0, 0]
    return np.tile((z0 / (1 - slope * a)).astype(np.float32), (h, 1))


def write_tiny_scene(
    root: Path,
    n: int = 6,
    size: tuple[int, int] = (64, 48),
    color_ext: str = "png",
    bad_pose: tuple[int, ...] = (),
    empty_gt: tuple[int, ...] = (),
    seed: int = 0,
) -> list[Frame]:
    """n frames of random colour, a plane's depth, random NYU40 GT; returns what was written."""
    rng = np.random.default_rng(seed)
    w, h = size
    K = np.array([[0.9 * w, 0, (w - 1) / 2], [0, 0.9 * w, (h - 1) / 2], [0, 0, 1]])
    writer = SceneWriter(root, color_ext=color_ext)
    frames = []
    for i in range(n):
        pose = np.eye(4)
        pose[:3, 3] = (0.05 * i, 0, 0)
        if i in bad_pose:
            pose[0, 0] = -np.inf
        gt = rng.integers(1, 41, size=(h, w)).astype(np.uint8)
        gt[: h // 4] = 0
        if i in empty_gt:
            gt[:] = 0
        rgb = rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8)
        f = Frame(i, rgb, plane_depth(K, size), pose, K, K, gt)
        writer.write(f)
        frames.append(f)
    return frames


@pytest.fixture
def tiny_scene(tmp_path):
    root = tmp_path / "scene0000_00"
    frames = write_tiny_scene(root)
    return root, frames

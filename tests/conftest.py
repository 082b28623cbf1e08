"""Shared test helpers: tiny ScanNet-layout scenes written with mapsam's own writer."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import numpy as np
import pytest

from mapsam import labels as nyu40
from mapsam.data import Frame, SceneWriter
from mapsam.data.label_folder import write_depth, write_labels
from mapsam.mapping.mesh import Mesh
from mapsam.pipeline.layout import MESH_FILE, SceneRun
from mapsam.refinement.embedding_cache import EMBEDDING_DIR_ENV

# SAM's embeddings go to a folder of this test session, not the user's cache (and start empty).
os.environ[EMBEDDING_DIR_ENV] = tempfile.mkdtemp(prefix="mapsam-test-embeddings-")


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


COLOURS = {1: (200, 190, 170), 2: (90, 60, 40), 7: (30, 120, 200), 5: (220, 40, 40)}


def write_coloured_scene(
    root: Path, frames: int = 8, seed: int = 0, size: tuple[int, int] = (64, 48)
) -> Path:
    """Wall above a floor band, a table and a chair rectangle at random places; exact GT."""
    rng = np.random.default_rng(seed)
    writer = SceneWriter(root, color_ext="png")
    w, h = size
    K = np.array([[50.0, 0, w / 2 - 0.5], [0, 50.0, h / 2 - 0.5], [0, 0, 1]])
    for i in range(frames):
        gt = np.full((h, w), nyu40.ID["wall"], np.uint8)
        gt[int(h * rng.uniform(0.55, 0.75)) :] = nyu40.ID["floor"]
        for cls in (nyu40.ID["table"], nyu40.ID["chair"]):
            x0, y0 = rng.integers(0, w - 20), rng.integers(5, h - 15)
            gt[y0 : y0 + rng.integers(8, 15), x0 : x0 + rng.integers(10, 20)] = cls
        gt[:2, :3] = nyu40.UNKNOWN
        rgb = np.zeros((h, w, 3), np.float64)
        for cls, colour in COLOURS.items():
            rgb[gt == cls] = colour
        rgb = np.clip(rgb + rng.normal(0, 8, rgb.shape), 0, 255).astype(np.uint8)
        pose = np.eye(4)
        pose[0, 3] = 0.1 * i
        depth = np.full((h, w), 2.0, np.float32)
        writer.write(Frame(i, rgb, depth, pose, K, K, gt))
    return root


@pytest.fixture
def tiny_scene(tmp_path):
    root = tmp_path / "scene0000_00"
    frames = write_tiny_scene(root)
    return root, frames


ROOM = (np.array([-2.0, -1.2, -1.0]), np.array([2.0, 1.3, 4.0]))
"""An empty room (an axis-aligned box, metres) for scenes whose depth follows from the poses."""


def room_frames(
    n: int = 6, size: tuple[int, int] = (48, 36), translate: bool = True
) -> list[Frame]:
    """n views from inside ``ROOM``, walking sideways and forward while turning (or only
    turning), with the exact depth of its walls: views whose depth agrees at one scale only."""
    from scipy.spatial.transform import Rotation

    from mapsam.camera import pixel_rays

    w, h = size
    K = np.array([[0.8 * w, 0, (w - 1) / 2], [0, 0.8 * w, (h - 1) / 2], [0, 0, 1]])
    rays = pixel_rays(K, size, np.zeros(1)).reshape(-1, 3)
    lo, hi = ROOM
    frames = []
    for i in range(n):
        pose = np.eye(4)
        pose[:3, :3] = Rotation.from_euler("y", 4 * i, degrees=True).as_matrix()
        if translate:
            pose[:3, 3] = (0.15 * i - 0.4, 0.05 * i, 0.1 * i)
        d = rays @ pose[:3, :3].T  # world direction of each pixel's ray, per metre of depth
        with np.errstate(divide="ignore"):
            t = np.where(d > 0, (hi - pose[:3, 3]) / d, (lo - pose[:3, 3]) / d)
        depth = np.nanmin(np.where(t > 0, t, np.inf), axis=1).reshape(h, w).astype(np.float32)
        rgb = np.full((h, w, 3), 128, np.uint8)
        frames.append(Frame(i, rgb, depth, pose, K, K))
    return frames


def write_room_scene(root: Path, factor: float = 1.0, **kw) -> list[Frame]:
    """``room_frames`` written with depth ``factor`` times too deep (read at a wrong scale)."""
    writer = SceneWriter(root, color_ext="png")
    frames = room_frames(**kw)
    for f in frames:
        writer.write(
            Frame(f.index, f.rgb, f.depth * np.float32(factor), f.pose, f.K_color, f.K_depth)
        )
    return frames


PLANE_SIZE = (64, 48)
PLANE_K = np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])


def plane_mesh(n: int = 40) -> Mesh:
    """A grid on the plane z = 2 m in front of the cameras: wall above y = 0, floor below."""
    x, y = np.meshgrid(np.linspace(-1.6, 1.6, n), np.linspace(-0.9, 0.9, n))
    verts = np.stack([x.ravel(), y.ravel(), np.full(n * n, 2.0)], 1).astype(np.float32)
    i = np.arange(n * n).reshape(n, n)[:-1, :-1].ravel()
    faces = np.concatenate([np.stack([i, i + 1, i + n], 1), np.stack([i + 1, i + n + 1, i + n], 1)])
    labels = np.where(verts[:, 1] < 0, nyu40.ID["wall"], nyu40.ID["floor"]).astype(np.uint8)
    return Mesh(verts, faces.astype(np.int32), labels, np.linspace(0.4, 1, n * n, dtype=np.float32))


@pytest.fixture
def plane_run(tmp_path):
    """A run folder by hand: one scene looking at a plane 2 m away, its mesh, pseudo-labels (all
    wall) and refined labels (floor on the left half of every frame)."""
    scene_dir, run = tmp_path / "scene0000_00", tmp_path / "run"
    writer = SceneWriter(scene_dir, color_ext="png")
    out = SceneRun(run, scene_dir.name)
    pseudo, refined = out.pseudo(0.05), out.root / "refined_5cm_calc"
    for i in range(3):
        pose = np.eye(4)
        pose[0, 3] = 0.05 * i
        depth = np.full(PLANE_SIZE[::-1], 2.0, np.float32)
        gt = np.full(PLANE_SIZE[::-1], nyu40.ID["wall"], np.uint8)
        writer.write(
            Frame(i, np.zeros((*PLANE_SIZE[::-1], 3), np.uint8), depth, pose, PLANE_K, PLANE_K, gt)
        )
        write_labels(pseudo, i, np.full(PLANE_SIZE[::-1], nyu40.ID["wall"], np.uint8))
        write_depth(pseudo, i, depth)
        labels = np.full(PLANE_SIZE[::-1], nyu40.ID["wall"], np.uint8)
        labels[:, : PLANE_SIZE[0] // 2] = nyu40.ID["floor"]
        write_labels(refined, i, labels)
    out.map(0.05).mkdir(parents=True)
    plane_mesh().write_ply(out.map(0.05) / MESH_FILE)
    metrics = {"scene": scene_dir.name, "voxel_size": 0.05, "strategy": "calc", "options": "x",
               "evaluation": {}, "timings": {},
               "dirs": {"pseudo": str(pseudo.relative_to(run)),
                        "refined": str(refined.relative_to(run))}}  # fmt: skip
    (run / "metrics.json").write_text(json.dumps({"scenes": {scene_dir.name: metrics}}))
    config = {"scenes": [str(scene_dir)], "frames": {"size": list(PLANE_SIZE)}}
    (run / "config.json").write_text(json.dumps(config))
    return run, scene_dir, metrics

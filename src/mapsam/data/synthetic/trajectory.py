"""Handheld-like camera paths: walk through the free space of a room and look at its furniture.

The walk follows shortest paths on a clearance map between spread-out waypoints, smoothed and
timed at a walking-while-scanning speed (mean ~0.2 m/s, capped at ``max_speed``). The gaze
turns from one point of interest (furniture, walls) to the next at a few degrees per frame at
most, looks slightly down at heights 1.2-1.8 m, and carries small hand shake and roll. Camera
positions keep ``clearance`` metres from every object and wall.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from mapsam.data.synthetic.render import look_rotation
from mapsam.data.synthetic.room import RoomLayout
from mapsam.errors import InputError

CELL = 0.05


@dataclass(frozen=True)
class TrajectoryConfig:
    fps: float = 15.0
    mean_speed: float = 0.2
    max_speed: float = 0.3
    max_turn_deg: float = 3.0
    height: tuple[float, float] = (1.2, 1.8)
    clearance: float = 0.5
    min_clearance: float = 0.35


def _smooth_noise(rng: np.random.Generator, n: int, sigma: float) -> np.ndarray:
    """Zero-mean, unit-std noise smoothed over ``sigma`` samples."""
    x = ndimage.gaussian_filter1d(rng.standard_normal(n + int(6 * sigma)), sigma, mode="wrap")
    x = x[int(3 * sigma) : int(3 * sigma) + n]
    return (x - x.mean()) / (x.std() + 1e-9)


def clearance_map(layout: RoomLayout, boxes: list[tuple[np.ndarray, np.ndarray]]):
    """Distance (m) from each floor cell to the nearest wall or object below 2 m; grid origin."""
    lo, hi = layout.bounds
    nx, ny = int(np.ceil((hi[0] - lo[0]) / CELL)), int(np.ceil((hi[1] - lo[1]) / CELL))
    xs = lo[0] + (np.arange(nx) + 0.5) * CELL
    ys = lo[1] + (np.arange(ny) + 0.5) * CELL
    X, Y = np.meshgrid(xs, ys)
    blocked = ~layout.inside(X, Y)
    for blo, bhi in boxes:
        if blo[2] > 2.0 or bhi[2] < 0.05:
            continue  # above head height, or flat on the floor (rugs)
        blocked |= (blo[0] <= X) & (bhi[0] >= X) & (blo[1] <= Y) & (bhi[1] >= Y)
    dist = ndimage.distance_transform_edt(~blocked) * CELL
    return dist, lo[:2]


def _route(cost: np.ndarray, a: tuple[int, int], b: tuple[int, int]) -> np.ndarray:
    from skimage.graph import route_through_array

    path, _ = route_through_array(cost, a, b, fully_connected=True, geometric=True)
    return np.array(path, dtype=np.float64)


def make_trajectory(
    layout: RoomLayout,
    boxes: list[tuple[np.ndarray, np.ndarray]],
    interest: np.ndarray,
    n_frames: int,
    rng: np.random.Generator,
    cfg: TrajectoryConfig = TrajectoryConfig(),
    view_score: Callable[[np.ndarray], float] | None = None,
) -> np.ndarray:
    """(n_frames, 4, 4) camera-to-world poses (OpenCV axes) of a handheld scan of the room.

    ``interest`` (K, 3) are points worth looking at (object centres, wall points);
    ``view_score(pose)`` (higher = better, e.g. from a tiny render) picks among them.
    """
    dist, origin = clearance_map(layout, boxes)
    free = np.zeros_like(dist, bool)
    for c in np.linspace(cfg.clearance, cfg.min_clearance, 4):
        free = dist >= c
        labels, n = ndimage.label(free)
        if n:
            sizes = ndimage.sum(free, labels, range(1, n + 1))
            free = labels == 1 + int(np.argmax(sizes))
            if free.sum() * CELL**2 > 1.0:
                break
    if not free.any():
        raise InputError(f"room {layout.kind}: no free floor for the camera (layout too cramped)")
    cells = np.argwhere(free)
    # waypoints: farthest-point sampling over the free space, visited in nearest-neighbour order
    n_way = 6
    way = [cells[int(rng.integers(len(cells)))]]
    while len(way) < min(n_way, len(cells)):
        d = np.min([np.linalg.norm(cells - w, axis=1) for w in way], axis=0)
        way.append(cells[int(np.argmax(d + rng.uniform(0, 10, len(d))))])
    order = [0]
    rest = list(range(1, len(way)))
    while rest:
        last = way[order[-1]]
        j = min(rest, key=lambda i: np.linalg.norm(way[i] - last))
        order.append(j)
        rest.remove(j)
    cost = np.where(free, 1.0 + 0.3 / np.maximum(dist, 0.05), -1.0)
    pts = [way[order[0]].astype(np.float64)[None]]
    for i, j in itertools.pairwise(order):
        pts.append(_route(cost, tuple(way[i]), tuple(way[j]))[1:])
    path = np.concatenate(pts)
    path = path[:, ::-1] * CELL + origin + CELL / 2  # (row, col) -> (x, y) metres
    duration = n_frames / cfg.fps
    # resample at 1 cm, smooth the corners away while staying clear of obstacles
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    s = np.concatenate([[0], np.cumsum(seg)])
    total = float(s[-1])
    if total < 0.05:
        path = np.repeat(path[:1], 2, axis=0) + np.array([[0, 0], [0.01, 0]])
        s, total = np.array([0.0, 0.01]), 0.01
    fine = np.arange(0, total, 0.01)
    xy = np.stack([np.interp(fine, s, path[:, k]) for k in range(2)], 1)
    for sigma in (40, 20, 10, 0):
        sm = ndimage.gaussian_filter1d(xy, sigma, axis=0, mode="nearest") if sigma else xy
        ij = np.clip(((sm - origin) / CELL).astype(int)[:, ::-1], 0, np.array(dist.shape) - 1)
        if free[ij[:, 0], ij[:, 1]].mean() > 0.98 or sigma == 0:
            xy = sm
            break
    # timing: a speed that varies like a person's, capped; shorter walks move slower
    speed = cfg.mean_speed * np.clip(
        1 + 0.35 * _smooth_noise(rng, n_frames, cfg.fps * 2), 0.1, None
    )
    speed = np.minimum(speed, cfg.max_speed)
    dist_needed = float(speed.sum() / cfg.fps)
    length = len(xy) * 0.01
    if dist_needed > length:
        speed *= length / dist_needed
    travelled = np.concatenate([[0], np.cumsum(speed[:-1] / cfg.fps)])
    idx = np.clip(travelled / 0.01, 0, len(xy) - 1)
    pos = np.stack([np.interp(idx, np.arange(len(xy)), xy[:, k]) for k in range(2)], 1)
    # height: a per-scene level, slow drift and a small walking bob
    h0 = rng.uniform(cfg.height[0] + 0.15, cfg.height[1] - 0.15)
    t = np.arange(n_frames) / cfg.fps
    z = h0 + 0.08 * _smooth_noise(rng, n_frames, cfg.fps * 3) + 0.006 * np.sin(2 * np.pi * 1.8 * t)
    z = np.clip(z, cfg.height[0], cfg.height[1])
    yaw, pitch = _gaze(pos, z, interest, rng, cfg, duration, view_score)
    roll = np.radians(1.5) * _smooth_noise(rng, n_frames, cfg.fps)
    shake = np.radians(0.15) * np.stack([_smooth_noise(rng, n_frames, 2) for _ in range(2)])
    yaw, pitch = yaw + shake[0], pitch + shake[1]
    return np.stack(
        [camera_pose(np.array([*pos[f], z[f]]), yaw[f], pitch[f], roll[f]) for f in range(n_frames)]
    )


def camera_pose(position: np.ndarray, yaw: float, pitch: float, roll: float = 0.0) -> np.ndarray:
    """Camera-to-world pose looking along (yaw, pitch) in the z-up world, rolled about the view."""
    fwd = np.array([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)])
    R = look_rotation(fwd, np.array([0.0, 0.0, 1.0]))
    c, s = np.cos(roll), np.sin(roll)
    pose = np.eye(4)
    pose[:3, :3] = R @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    pose[:3, 3] = position
    return pose


def _aim(v: np.ndarray) -> tuple[float, float]:
    """Yaw and pitch of a view direction, pitch kept between looking 34 deg down and 6 deg up."""
    yaw = float(np.arctan2(v[1], v[0]))
    return yaw, float(np.clip(np.arctan2(v[2], np.linalg.norm(v[:2])), -0.6, 0.1))


def _gaze(
    pos: np.ndarray,
    z: np.ndarray,
    interest: np.ndarray,
    rng: np.random.Generator,
    cfg: TrajectoryConfig,
    duration: float,
    view_score: Callable[[np.ndarray], float] | None,
) -> tuple[np.ndarray, np.ndarray]:
    """Yaw and pitch per frame: dwell on a point of interest, then turn to the next one.

    At each key time a few unseen candidates are drawn; ``view_score`` keeps the best view.
    """
    n = len(pos)
    keys, yaws, pitches = [], [], []
    seen = np.zeros(len(interest))
    t = 0.0
    while t < duration + 1e-6:
        f = min(int(t * cfg.fps), n - 1)
        d = np.linalg.norm(interest[:, :2] - pos[f], axis=1)
        ok = (d > 1.2) & (d < 5.5)
        if not ok.any():
            ok = d > 0.5
        score = rng.uniform(0, 1, len(interest)) - 0.5 * seen + np.where(ok, 0, -10)
        dwell = float(rng.uniform(1.5, 3.0))
        later = min(int((t + dwell) * cfg.fps), n - 1)
        best = None
        for j in np.argsort(-score)[: 6 if view_score else 1]:
            # judge the view where the turn starts and where the dwell ends
            quality = 0.0
            for g in (f, later) if view_score else (f,):
                here = np.array([*pos[g], z[g]])
                yaw, pitch = _aim(interest[j] - here)
                if view_score:
                    quality += view_score(camera_pose(here, yaw, pitch))
            yaw, pitch = _aim(interest[j] - np.array([*pos[f], z[f]]))
            if best is None or quality > best[0]:
                best = (quality, int(j), yaw, pitch)
        _, j, yaw, pitch = best
        seen[j] += 1
        keys.append(f)
        yaws.append(yaw)
        pitches.append(pitch)
        t += dwell
    yaw_k = np.unwrap(np.array(yaws))
    frames = np.arange(n)
    yaw = np.interp(frames, keys, yaw_k)
    pitch = np.interp(frames, keys, pitches)
    sigma = cfg.fps * 0.4
    yaw = ndimage.gaussian_filter1d(yaw, sigma, mode="nearest")
    pitch = ndimage.gaussian_filter1d(pitch, sigma, mode="nearest")
    limit = np.radians(cfg.max_turn_deg) * 0.9
    out = []
    for wanted in (yaw, pitch):  # follow the wanted angle, turning at most `limit` per frame
        arr = wanted.copy()
        for i in range(1, n):
            arr[i] = arr[i - 1] + np.clip(wanted[i] - arr[i - 1], -limit, limit)
        out.append(arr)
    return out[0], out[1]

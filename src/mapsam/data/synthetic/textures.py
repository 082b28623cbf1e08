"""Procedural surface textures: seamless 256x256 sRGB tiles made from a seeded generator.

Patterns are built from band-limited periodic noise (white noise filtered in the Fourier domain,
so every tile wraps without seams) and from integer-frequency geometry (tiles, stripes, bricks),
so the renderer can repeat them across a wall. Each pattern has a physical repeat length
(:data:`REPEAT_M`), so a floor tile or a wood plank keeps a plausible size on every surface.
Patterns stay calm enough that object borders remain the strongest edges in a frame (which SAM
masks must follow).
"""

from __future__ import annotations

import cv2
import numpy as np

SIZE = 256

REPEAT_M: dict[str, float] = {
    "paint": 2.0, "noise": 1.0, "wood": 0.8, "planks": 1.2, "tiles": 1.2, "checker": 1.2,
    "stripes": 0.6, "dots": 0.5, "damask": 0.6, "brick": 1.0, "concrete": 2.0, "fabric": 0.25,
    "carpet": 0.5, "marble": 1.0, "plaid": 0.5, "metal": 0.6,
    "sky": 1.0, "painting": 1.0, "cardboard": 0.6, "leaves": 0.4, "screen": 1.0, "plain": 1.0,
}  # fmt: skip
"""Metres covered by one texture tile, before the style's pattern_scale."""

_y, _x = (np.mgrid[0:SIZE, 0:SIZE].astype(np.float32) + 0.5) / SIZE  # 0..1 across the tile


def periodic_noise(
    rng: np.random.Generator, cycles: float, stretch: tuple[float, float] = (1.0, 1.0)
) -> np.ndarray:
    """Seamless noise with features about ``1 / cycles`` of the tile (zero mean, unit std).

    ``stretch`` (x, y) > 1 elongates features along that axis (wood grain, brushed metal).
    """
    white = rng.standard_normal((SIZE, SIZE)).astype(np.float32)
    fy = np.fft.fftfreq(SIZE)[:, None] * SIZE * stretch[1]
    fx = np.fft.rfftfreq(SIZE)[None, :] * SIZE * stretch[0]
    filt = np.exp(-(fx**2 + fy**2) / (2 * cycles**2))
    out = np.fft.irfft2(np.fft.rfft2(white) * filt, s=(SIZE, SIZE)).astype(np.float32)
    return (out - out.mean()) / (out.std() + 1e-8)


def fractal_noise(rng: np.random.Generator, cycles: float, octaves: int = 4) -> np.ndarray:
    total = sum(0.5**o * periodic_noise(rng, cycles * 2**o) for o in range(octaves))
    return total / np.std(total)


def _mix(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    return a * (1 - t[..., None]) + b * t[..., None]


def _smoothstep(e0: float, e1: float, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - e0) / (e1 - e0), 0, 1)
    return t * t * (3 - 2 * t)


def _grout(coord: np.ndarray, cells: int, width: float) -> np.ndarray:
    """1 on thin lines between ``cells`` cells along a 0..1 coordinate, 0 inside cells."""
    f = (coord * cells) % 1.0
    d = np.minimum(f, 1 - f) / cells * SIZE  # distance to a line in texels
    return 1 - _smoothstep(width * 0.5, width * 0.5 + 1.0, d)


def _cell_values(rng: np.random.Generator, ix: np.ndarray, iy: np.ndarray, n: int) -> np.ndarray:
    table = rng.uniform(-1, 1, (n + 1, n + 1)).astype(np.float32)
    return table[iy % n, ix % n]


def make_texture(
    pattern: str,
    base: np.ndarray,
    second: np.ndarray,
    rng: np.random.Generator,
    contrast: float = 0.5,
) -> np.ndarray:
    """A seamless SIZE x SIZE x 3 uint8 sRGB tile of ``pattern`` in colours ``base``/``second``."""
    base = np.asarray(base, np.float32)
    second = np.asarray(second, np.float32)
    c = float(np.clip(contrast, 0, 1))
    ones = np.ones((SIZE, SIZE), np.float32)
    img = base * ones[..., None]
    if pattern in ("paint", "plain", "screen"):
        img = img * (1 + 0.04 * c * periodic_noise(rng, 3)[..., None])
    elif pattern == "noise":
        img = img * (1 + 0.12 * c * fractal_noise(rng, 10)[..., None])
    elif pattern == "concrete":
        blot = fractal_noise(rng, 3)
        speck = (periodic_noise(rng, 60) > 2.2).astype(np.float32)
        img = img * (1 + 0.12 * c * blot[..., None] - 0.15 * c * speck[..., None])
    elif pattern in ("wood", "planks"):
        n_planks = 4 if pattern == "planks" else 1
        plank = np.floor(_y * n_planks).astype(int)
        offset = rng.uniform(0, 1, n_planks + 1)[plank]
        warp = periodic_noise(rng, 2, stretch=(0.3, 1.0))
        rings = 0.5 + 0.5 * np.sin(2 * np.pi * (_y * 12 + 0.6 * warp + offset * 7))
        fibre = periodic_noise(rng, 24, stretch=(0.08, 1.0))
        t = np.clip(0.55 * c * rings + 0.15 * c * fibre, 0, 1)
        img = _mix(base[None, None] * ones[..., None], base * 0.72, t)
        if pattern == "planks":
            tone = 1 + 0.12 * c * _cell_values(rng, np.zeros_like(plank), plank, n_planks)
            img = img * tone[..., None]
            seam = np.maximum(_grout(_y, n_planks, 1.5), _end_joints(_x, plank, offset))
            img = _mix(img, base * 0.45, seam)
    elif pattern in ("tiles", "checker"):
        cells = 4
        ix, iy = np.floor(_x * cells).astype(int), np.floor(_y * cells).astype(int)
        if pattern == "checker":
            img = _mix(base * ones[..., None], second, ((ix + iy) % 2).astype(np.float32))
        tone = 1 + 0.08 * c * _cell_values(rng, ix, iy, cells)
        img = img * tone[..., None] * (1 + 0.03 * periodic_noise(rng, 20)[..., None])
        grout = np.maximum(_grout(_x, cells, 2.5), _grout(_y, cells, 2.5))
        img = _mix(img, np.full(3, 0.82 if base.mean() < 0.6 else 0.55, np.float32), grout)
    elif pattern == "stripes":
        f = (_x * 4) % 1.0
        band = _smoothstep(0.62, 0.64, f) * (1 - _smoothstep(0.92, 0.94, f))
        fine = _smoothstep(0.30, 0.31, f) * (1 - _smoothstep(0.34, 0.35, f))
        img = _mix(
            base * ones[..., None], second, np.clip(band + 0.6 * fine, 0, 1) * (0.4 + 0.6 * c)
        )
    elif pattern == "dots":
        gx, gy = _x * 4, _y * 4
        row = np.floor(gy)
        gx = gx + 0.5 * (row % 2)
        d = np.hypot((gx % 1.0) - 0.5, (gy % 1.0) - 0.5)
        img = _mix(
            base * ones[..., None], second, (1 - _smoothstep(0.17, 0.19, d)) * (0.5 + 0.5 * c)
        )
    elif pattern == "damask":
        u, v = 2 * np.pi * _x * 2, 2 * np.pi * _y * 2
        motif = np.cos(u) * np.cos(v) + 0.6 * np.cos(2 * u + v) * np.cos(u - 2 * v)
        lace = _smoothstep(0.55, 0.62, motif) + 0.5 * _smoothstep(0.9, 1.0, np.abs(np.sin(u + v)))
        img = _mix(base * ones[..., None], second, np.clip(lace, 0, 1) * (0.35 + 0.5 * c))
    elif pattern == "brick":
        rows = 8
        iy = np.floor(_y * rows).astype(int)
        bx = _x * 4 + 0.5 * (iy % 2)
        ix = np.floor(bx).astype(int)
        tone = 1 + 0.15 * c * _cell_values(rng, ix, iy, 8)
        img = img * tone[..., None] * (1 + 0.06 * c * fractal_noise(rng, 16)[..., None])
        mortar = np.maximum(_grout(_y, rows, 3.0), _grout(bx / 4, 4, 3.0))
        img = _mix(img, np.full(3, 0.78, np.float32), mortar)
    elif pattern == "fabric":
        weave = np.sin(_x * SIZE * np.pi / 2) * np.sin(_y * SIZE * np.pi / 2)
        slub = periodic_noise(rng, 30, stretch=(0.2, 1.0))
        img = img * (1 + (0.06 * weave + 0.06 * slub)[..., None] * (0.5 + c))
    elif pattern == "carpet":
        pile = periodic_noise(rng, 90) * 0.6 + fractal_noise(rng, 6) * 0.4
        img = img * (1 + 0.14 * (0.4 + c) * pile[..., None])
    elif pattern == "marble":
        turb = fractal_noise(rng, 2, octaves=5)
        vein = np.abs(np.sin(2 * np.pi * (_x + _y) + 1.6 * turb))
        img = _mix(
            base * ones[..., None], second, (1 - _smoothstep(0.0, 0.12, vein)) * (0.3 + 0.5 * c)
        )
    elif pattern == "plaid":
        sx = _smoothstep(0.45, 0.47, (_x * 2) % 1) * (1 - _smoothstep(0.7, 0.72, (_x * 2) % 1))
        sy = _smoothstep(0.45, 0.47, (_y * 2) % 1) * (1 - _smoothstep(0.7, 0.72, (_y * 2) % 1))
        thin = np.maximum(_grout(_x, 2, 2), _grout(_y, 2, 2))
        t = np.clip(0.45 * sx + 0.45 * sy + 0.5 * thin, 0, 1) * (0.5 + 0.5 * c)
        img = _mix(base * ones[..., None], second, t)
    elif pattern == "metal":
        brush = periodic_noise(rng, 40, stretch=(0.05, 1.0))
        img = img * (1 + 0.05 * (0.5 + c) * brush[..., None] + 0.04 * (_y[..., None] - 0.5))
    elif pattern == "sky":
        t = _y[..., None]  # row 0 = top of the window
        horizon = base * 0.75 + second * 0.25
        img = _mix(base * ones[..., None], horizon, t[..., 0] ** 1.5)
        clouds = _smoothstep(0.6, 1.8, fractal_noise(rng, 3))
        img = _mix(img, np.full(3, 1.0, np.float32), clouds * (1 - _y) * 0.6)
        skyline = 0.72 + 0.1 * np.sin(2 * np.pi * _x * 3) + 0.05 * np.sin(2 * np.pi * _x * 11)
        img = np.where((_y > skyline)[..., None], second * 0.55, img)[::-1]  # row 0 = bottom
    elif pattern == "painting":
        img = _painting(base, second, rng)
    elif pattern == "cardboard":
        img = img * (1 + 0.1 * fractal_noise(rng, 8)[..., None])
        tape = np.abs(_x - 0.5) < 0.06
        img = np.where(tape[..., None], np.clip(base * 1.25, 0, 1), img)
    elif pattern == "leaves":
        leaf = fractal_noise(rng, 10)
        img = _mix(base * ones[..., None], second, _smoothstep(-0.3, 0.6, leaf))
    else:
        raise ValueError(f"unknown pattern {pattern!r}")
    return (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)


def _end_joints(x: np.ndarray, plank: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """Plank ends: one joint per plank row, staggered by the row's random offset."""
    return _grout((x + offset) % 1.0, 1, 1.5)


def _painting(base: np.ndarray, second: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """An abstract picture: a few soft blobs and bars of random colours on a plain ground."""
    img = np.ones((SIZE, SIZE, 3), np.float32) * base
    for _ in range(int(rng.integers(3, 7))):
        colour = np.clip(second * rng.uniform(0.5, 1.4) + rng.uniform(-0.25, 0.25, 3), 0, 1)
        centre = tuple(int(v) for v in rng.integers(20, SIZE - 20, 2))
        axes = tuple(int(v) for v in rng.integers(12, 70, 2))
        if rng.random() < 0.5:
            cv2.ellipse(img, centre, axes, float(rng.uniform(0, 180)), 0, 360, colour.tolist(), -1)
        else:
            p1 = (centre[0] - axes[0], centre[1] - axes[1])
            cv2.rectangle(img, p1, (centre[0] + axes[0], centre[1] + axes[1]), colour.tolist(), -1)
    return cv2.GaussianBlur(img, (0, 0), 1.5)

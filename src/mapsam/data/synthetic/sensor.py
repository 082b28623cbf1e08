"""An RGB-D sensor model: what a structured-light / ToF camera does to perfect images.

Depth: Gaussian noise growing with distance squared (Kinect-like, sigma = a + b (z - 0.4)^2,
Nguyen et al. 2012), millimetre quantisation (the ScanNet format), holes behind depth edges
(the projector's shadow), at grazing angles, on surfaces the infrared passes through (window
glass) and beyond the maximum range, plus a few random drop-outs. Colour: exposure changes (a
smooth random gain applied before the renderer's tone curve), lens blur, vignetting and
signal-dependent noise.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage

from mapsam.camera import pixel_rays
from mapsam.data.scannet import DEPTH_SHIFT


@dataclass(frozen=True)
class SensorConfig:
    noise: bool = True
    """Master switch: False gives exact depth (mm-quantised, as the format is) and clean colour."""
    depth_sigma_a: float = 0.0012
    depth_sigma_b: float = 0.0019
    min_depth: float = 0.3
    max_depth: float = 5.0
    edge_hole_prob: float = 0.7
    grazing_deg: float = 78.0
    dropout: float = 0.002
    exposure_jitter: float = 0.12
    blur_sigma: float = 0.5
    vignetting: float = 0.25
    read_noise: float = 1.5
    shot_noise: float = 0.25


def depth_sigma(z: np.ndarray, cfg: SensorConfig) -> np.ndarray:
    """Standard deviation (m) of a depth measurement at distance ``z`` (m)."""
    return cfg.depth_sigma_a + cfg.depth_sigma_b * (z - 0.4) ** 2


class NoiseBank:
    """Pre-drawn noise twice the image size; each frame reads a randomly placed crop.

    Drawing fresh Gaussian noise for every pixel of every frame costs more than rendering
    it; shifted crops of one bank are as good to the eye and to a network, and stay seeded.
    """

    def __init__(self, shape: tuple[int, ...], rng: np.random.Generator) -> None:
        h, w = shape[:2]
        self.shape = shape
        big = (2 * h, 2 * w, *shape[2:])
        self.normal = rng.standard_normal(big, dtype=np.float32)
        self.uniform = rng.random(big, dtype=np.float32)

    def crop(self, which: str, rng: np.random.Generator) -> np.ndarray:
        h, w = self.shape[:2]
        y, x = int(rng.integers(h)), int(rng.integers(w))
        return getattr(self, which)[y : y + h, x : x + w]


class DepthSensor:
    """Turns exact camera z into a sensor's depth for one camera (intrinsics, size)."""

    def __init__(
        self, K: np.ndarray, size: tuple[int, int], cfg: SensorConfig, rng: np.random.Generator
    ) -> None:
        w, h = size
        self.cfg = cfg
        rays = pixel_rays(np.asarray(K), size, np.zeros(1, np.float32))
        self.rays = (rays / np.linalg.norm(rays, axis=-1, keepdims=True)).astype(np.float32)
        self.bank = NoiseBank((h, w), rng) if cfg.noise else None

    def __call__(
        self,
        z: np.ndarray,
        normal: np.ndarray,
        pose: np.ndarray,
        no_return: np.ndarray,
        rng: np.random.Generator,
    ) -> np.ndarray:
        """Sensor depth (float32 m, 0 = none) from exact z, world normals and the pose."""
        cfg = self.cfg
        depth = np.where(no_return, 0, z).astype(np.float32)
        if self.bank is None:
            return np.round(depth * DEPTH_SHIFT) / DEPTH_SHIFT
        rays_world = self.rays @ pose[:3, :3].T.astype(np.float32)
        cos = np.abs(np.einsum("hwc,hwc->hw", rays_world, normal))
        graze = np.cos(np.radians(cfg.grazing_deg))
        p_drop = np.clip((graze - cos) * (3.0 / max(graze, 1e-6)), cfg.dropout, 1)
        # background pixels next to a nearer surface sit in the projector's shadow
        near = ndimage.minimum_filter(np.where(depth > 0, depth, np.float32(1e3)), size=3)
        edge = (depth - near) > 0.02 + 0.02 * depth
        p_drop[edge] = np.maximum(p_drop[edge], cfg.edge_hole_prob)
        far = depth > 0.9 * cfg.max_depth
        p_drop[far] = np.maximum(
            p_drop[far], (depth[far] - 0.9 * cfg.max_depth) / (0.1 * cfg.max_depth)
        )
        drop = self.bank.crop("uniform", rng) < p_drop
        noisy = depth + self.bank.crop("normal", rng) * depth_sigma(depth, cfg)
        noisy[drop | (depth < cfg.min_depth) | (depth > cfg.max_depth)] = 0
        return np.round(noisy * DEPTH_SHIFT) / DEPTH_SHIFT


def exposure_gains(
    n_frames: int, rng: np.random.Generator, cfg: SensorConfig, fps: float
) -> np.ndarray:
    """(n_frames,) relative exposure per frame: slow auto-exposure drift around 1, its log a
    stationary process with standard deviation ``exposure_jitter`` whatever the scene's length.

    The smoothed noise is scaled by the filter's own gain, not by the frames' spread: over a
    few frames (well under the drift's time scale) that spread is nearly zero, and dividing by
    it once turned a 16-frame scene's gain into 1e-14 (black) or 1e14 (white)."""
    if not cfg.noise or cfg.exposure_jitter <= 0:
        return np.ones(n_frames)
    sigma = fps * 1.5
    pad = int(3 * sigma)
    x = ndimage.gaussian_filter1d(rng.standard_normal(n_frames + 2 * pad), sigma)
    impulse = np.zeros(2 * pad + 1)
    impulse[pad] = 1.0
    gain = np.linalg.norm(ndimage.gaussian_filter1d(impulse, sigma))  # std of filtered unit noise
    return np.exp(cfg.exposure_jitter * x[pad : pad + n_frames] / gain)


class ColorEffects:
    """Lens blur, vignetting and sensor noise for one image size (falloff and noise cached)."""

    def __init__(self, size: tuple[int, int], cfg: SensorConfig, rng: np.random.Generator) -> None:
        w, h = size
        self.cfg = cfg
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        r2 = ((xx - (w - 1) / 2) ** 2 + (yy - (h - 1) / 2) ** 2) / ((w / 2) ** 2 + (h / 2) ** 2)
        self.falloff = (1 - cfg.vignetting * r2)[..., None].astype(np.float32)
        self.scale = max(w, h) / 640  # blur in 640-pixel units, so sizes look alike
        self.bank = NoiseBank((h, w, 3), rng) if cfg.noise else None

    def __call__(self, rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        cfg = self.cfg
        if self.bank is None:
            return rgb
        if cfg.blur_sigma > 0:
            rgb = cv2.GaussianBlur(rgb, (0, 0), cfg.blur_sigma * self.scale)
        img = rgb.astype(np.float32) * self.falloff
        sigma = np.sqrt(cfg.read_noise**2 + cfg.shot_noise * img)
        img += self.bank.crop("normal", rng) * sigma
        return np.clip(img + 0.5, 0, 255).astype(np.uint8)

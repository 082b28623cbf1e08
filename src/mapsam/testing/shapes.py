"""Small drawn indoor-like frames with exact labels, for refinement tests and the benchmark.

Independent of the synthetic scene generator on purpose: a refinement check needs only an RGB
image whose object boundaries are known exactly, and a pseudo-label that gets them wrong.
Wall and floor, a door, a picture, a table, a chair and a box, each a flat colour with a little
seeded texture, drawn at any size (the layout scales with it).
"""

from __future__ import annotations

import cv2
import numpy as np

from mapsam import labels as nyu40
from mapsam.camera import Size


def render_shapes(size: Size = (320, 240), seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(rgb HxWx3 uint8, gt HxW uint8 NYU40 ids) of a room-like frame; the seed moves things."""
    rng = np.random.default_rng(seed)
    w, h = size
    gt = np.zeros((h, w), np.uint8)
    rgb = np.zeros((h, w, 3), np.float32)

    def put(shape_mask: np.ndarray, name: str, colour: tuple[int, int, int]) -> None:
        gt[shape_mask] = nyu40.ID[name]
        rgb[shape_mask] = colour

    def box_mask(x0: float, y0: float, x1: float, y1: float) -> np.ndarray:
        mask = np.zeros((h, w), np.uint8)
        cv2.rectangle(mask, (round(x0 * w), round(y0 * h)), (round(x1 * w), round(y1 * h)), 1, -1)
        return mask > 0

    def jitter(scale: float = 0.04) -> float:
        return float(rng.uniform(-scale, scale))

    horizon = 0.6 + jitter()
    put(np.ones((h, w), bool), "wall", (200, 190, 160))
    put(box_mask(0, horizon, 1, 1), "floor", (110, 80, 50))
    dx = 0.08 + jitter()
    put(box_mask(dx, 0.12, dx + 0.16, horizon), "door", (90, 60, 120))
    px = 0.45 + jitter()
    put(box_mask(px, 0.15 + jitter(0.02), px + 0.22, 0.38), "picture", (40, 120, 180))
    tx = 0.52 + jitter()
    put(box_mask(tx, horizon - 0.05, tx + 0.36, horizon + 0.12), "table", (60, 40, 30))
    put(box_mask(tx + 0.03, horizon + 0.12, tx + 0.06, horizon + 0.3), "table", (60, 40, 30))
    put(box_mask(tx + 0.30, horizon + 0.12, tx + 0.33, horizon + 0.3), "table", (60, 40, 30))
    chair = np.zeros((h, w), np.uint8)
    centre = (round((0.33 + jitter()) * w), round((horizon + 0.2) * h))
    cv2.ellipse(chair, centre, (round(0.09 * w), round(0.14 * h)), 0, 0, 360, 1, -1)
    put(chair > 0, "chair", (200, 40, 40))
    bx = 0.82 + jitter(0.02)
    put(box_mask(bx, 0.84, bx + 0.12, 0.97), "box", (230, 200, 40))

    shade = np.linspace(0.9, 1.1, w, dtype=np.float32)[None, :, None]
    noise = rng.normal(0, 6, (h, w, 1)).astype(np.float32)
    image = cv2.GaussianBlur(rgb * shade + noise, (0, 0), 0.7)
    return np.clip(image, 0, 255).astype(np.uint8), gt

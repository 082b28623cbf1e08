"""Pseudo-label components: the regions calculated prompting aims a prompt at.

A component is one class's pixels grouped by a dilated mask (thesis 4.3.4 "Normal": per class,
dilate by 7x7, take connected components), so fragments a few pixels apart count as one object.
Its area and box can be measured on the class's own pixels (the thesis' text: "each connected
area of pixels sharing the same label") or on the dilated blob (the thesis' code); the centroid
always comes from the pixels. Everything works on the component's bounding window, so a frame
with many small fragments stays cheap.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage

from mapsam import labels as nyu40


@dataclass
class Component:
    """One class's pixels inside one connected blob of its dilated mask."""

    label: int
    window: tuple[slice, slice]
    """(rows, cols) of the dilated blob's bounding box in the image."""
    pixels: np.ndarray
    """Bool mask of the class's pixels in ``window``."""
    blob: np.ndarray
    """Bool mask of the dilated blob in ``window``."""

    @functools.cached_property
    def area(self) -> int:
        return int(self.pixels.sum())

    @property
    def offset(self) -> tuple[int, int]:
        """(x, y) of the window's top-left pixel."""
        return self.window[1].start, self.window[0].start

    def coordinates(self) -> tuple[np.ndarray, np.ndarray]:
        """Image (x, y) of every class pixel of the component."""
        ys, xs = np.nonzero(self.pixels)
        ox, oy = self.offset
        return xs + ox, ys + oy

    @functools.cached_property
    def bbox(self) -> tuple[int, int, int, int]:
        """Inclusive (x0, y0, x1, y1) of the class pixels."""
        xs, ys = self.coordinates()
        return int(xs.min()), int(ys.min()), int(xs.max()), int(ys.max())

    @functools.cached_property
    def blob_area(self) -> int:
        return int(self.blob.sum())

    @property
    def blob_bbox(self) -> tuple[int, int, int, int]:
        """Inclusive (x0, y0, x1, y1) of the dilated blob (its window)."""
        rows, cols = self.window
        return cols.start, rows.start, cols.stop - 1, rows.stop - 1

    def measured_area(self, of: str) -> int:
        """The area Ns compares: of the class ``pixels`` or of the dilated ``blob``."""
        return self.blob_area if of == "blob" else self.area

    def measured_bbox(self, of: str) -> tuple[int, int, int, int]:
        """The prompt box: around the class ``pixels`` or around the dilated ``blob``."""
        return self.blob_bbox if of == "blob" else self.bbox


def _kernel(size: int) -> np.ndarray:
    return np.ones((size, size), np.uint8)


def find_components(pseudo: np.ndarray, dilation: int = 7) -> list[Component]:
    """Components of every known class (ids 1..40), ordered by class then by position.

    ``dilation`` is the side of the square structuring element (1 = no grouping).
    """
    pseudo = nyu40.check_label_image(pseudo, "pseudo-label")
    found: list[Component] = []
    for label in np.unique(pseudo):
        if label == nyu40.UNKNOWN:
            continue
        mask = (pseudo == label).astype(np.uint8)
        grouped = cv2.dilate(mask, _kernel(dilation)) if dilation > 1 else mask
        count, blobs, stats, _ = cv2.connectedComponentsWithStats(grouped, connectivity=8)
        for k in range(1, count):
            x, y, w, h = stats[k, :4]
            window = (slice(y, y + h), slice(x, x + w))
            blob = blobs[window] == k
            pixels = blob & (mask[window] > 0)
            if pixels.any():
                found.append(Component(int(label), window, pixels, blob))
    return found


def covers_multiple_labels(
    component: Component, pseudo: np.ndarray, dilation: int = 7, tolerance: float = 0.01
) -> bool:
    """True when the component's region holds more than ``tolerance`` of other known labels.

    The region is the component's outline with holes filled: the dilated blob, holes filled,
    eroded back by the same kernel (a closing). A wall with a picture on it covers two labels;
    the thesis' ``Nm`` rejects such components (thesis 4.3.4).
    """
    filled = ndimage.binary_fill_holes(component.blob).astype(np.uint8)
    if dilation > 1:
        filled = cv2.erode(filled, _kernel(dilation), borderType=cv2.BORDER_CONSTANT, borderValue=0)
    region = (filled > 0) | component.pixels
    under = pseudo[component.window][region]
    others = np.count_nonzero((under != component.label) & (under != nyu40.UNKNOWN))
    return others > tolerance * region.sum()


def snapped_centroid(component: Component) -> tuple[int, int]:
    """The centroid of the class pixels, moved onto the nearest of them (thesis 4.3.3 Normal)."""
    xs, ys = component.coordinates()
    cx, cy = xs.mean(), ys.mean()
    nearest = int(np.argmin((xs - cx) ** 2 + (ys - cy) ** 2))
    return int(xs[nearest]), int(ys[nearest])


def largest_inscribed_rectangle(mask: np.ndarray) -> tuple[int, int, int, int]:
    """Inclusive (x0, y0, x1, y1) of the largest axis-aligned rectangle inside ``mask``.

    The maximal-rectangle dynamic programme, vectorised over columns: per row, the run height
    above each pixel and the widest left/right extent that run allows. The first maximum in
    row-major order wins, so the result is deterministic.
    """
    rows, cols = mask.shape
    index = np.arange(cols)
    height = np.zeros(cols, np.int64)
    left = np.zeros(cols, np.int64)
    right = np.full(cols, cols, np.int64)
    best, best_rect = 0, (0, 0, 0, 0)
    for y in range(rows):
        row = mask[y]
        height = np.where(row, height + 1, 0)
        run_left = np.maximum.accumulate(np.where(row, 0, index + 1))
        left = np.where(row, np.maximum(left, run_left), 0)
        run_right = np.minimum.accumulate(np.where(row, cols, index)[::-1])[::-1]
        right = np.where(row, np.minimum(right, run_right), cols)
        area = (right - left) * height
        x = int(np.argmax(area))
        if area[x] > best:
            best = int(area[x])
            best_rect = (int(left[x]), y - int(height[x]) + 1, int(right[x]) - 1, y)
    return best_rect


def inner_box_centre(component: Component) -> tuple[int, int]:
    """Centre of the largest rectangle inside the class pixels (thesis 4.3.3 ``Ib``)."""
    x0, y0, x1, y1 = largest_inscribed_rectangle(component.pixels)
    ox, oy = component.offset
    return ox + (x0 + x1) // 2, oy + (y0 + y1) // 2

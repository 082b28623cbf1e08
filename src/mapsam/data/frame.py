"""One RGB-D frame as every stage sees it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mapsam.camera import Size, is_finite_pose


@dataclass
class Frame:
    """An RGB-D frame with its camera.

    ``rgb`` is HxWx3 uint8, ``depth`` float32 metres (0 = no measurement), ``pose`` 4x4
    camera-to-world (inf/NaN when tracking was lost), ``K_color`` / ``K_depth`` the 3x3
    intrinsics of the colour and depth images as they are stored here (equal when depth was
    registered to the colour camera), ``gt`` optional HxW uint8 NYU40 labels aligned with colour.
    """

    index: int
    rgb: np.ndarray
    depth: np.ndarray
    pose: np.ndarray
    K_color: np.ndarray
    K_depth: np.ndarray
    gt: np.ndarray | None = None

    @property
    def color_size(self) -> Size:
        return (self.rgb.shape[1], self.rgb.shape[0])

    @property
    def depth_size(self) -> Size:
        return (self.depth.shape[1], self.depth.shape[0])

    @property
    def has_valid_pose(self) -> bool:
        return is_finite_pose(self.pose)

    @property
    def has_gt(self) -> bool:
        """True when GT exists and labels at least one pixel (the evaluation's 'valid frame')."""
        return self.gt is not None and bool((self.gt > 0).any())

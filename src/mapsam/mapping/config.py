"""Settings of the semantic TSDF map (defaults: Voxblox / Kimera-Semantics) and its rendering."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Literal

from mapsam import labels as nyu40
from mapsam.config import DEVICE_HELP, option
from mapsam.data.selection import SelectionConfig
from mapsam.data.voxel_choice import AUTO, TARGET_PX, VOXEL_SIZES
from mapsam.errors import InputError


@dataclass
class MapConfig:
    """What a map stores and how a frame updates it; saved inside every map file."""

    voxel_size: float | Literal["auto"] = option(
        0.05,
        "voxel edge length in metres (thesis: 0.03 or 0.05), or 'auto' (run and map's "
        f"default): chosen per scene as the coarsest of {', '.join(f'{s:g}' for s in VOXEL_SIZES)}"
        f" spanning at most {TARGET_PX:g} px at its median depth",
        aliases=("--voxel",),
    )
    block_resolution: int = option(8, "voxels per block edge (a power of two)")
    truncation_voxels: float = option(4.0, "TSDF truncation distance in voxels (Voxblox: 4)")
    weighting: Literal["inverse_square", "constant"] = option(
        "inverse_square", "weight of a measurement: 1/z^2 (Voxblox) or 1"
    )
    weight_dropoff: bool = option(
        True, "fade the weight behind the surface, from -1 voxel to -truncation (Voxblox)"
    )
    max_weight: float = option(10000.0, "cap of the accumulated TSDF weight (Voxblox)")
    min_depth: float = option(0.1, "shortest depth (metres) that is integrated or ray cast")
    max_depth: float = option(5.0, "longest depth (metres) that is integrated or ray cast")
    semantics: bool = option(True, "store per-voxel class log-probabilities (off: geometry only)")
    measurement_probability: float = option(
        0.8, "Kimera's semantic_measurement_probability p (thesis launch files: 0.8)"
    )
    min_confidence: float = option(
        0.0, "input label pixels whose confidence is below this are ignored (Kimera)"
    )
    semantic_dtype: Literal["float16", "float32"] = option(
        "float16", "storage of the class log-probabilities (float16 halves memory)"
    )

    @property
    def truncation(self) -> float:
        """Truncation distance in metres."""
        return self.truncation_voxels * self.voxel_size

    @property
    def block_size(self) -> float:
        """Edge length of a block in metres."""
        return self.block_resolution * self.voxel_size

    @property
    def num_classes(self) -> int:
        return nyu40.NUM_CLASSES if self.semantics else 0

    def validate(self, auto: bool = False) -> MapConfig:
        """Raise InputError for settings the map cannot work with; return self. ``auto``: a
        voxel_size of 'auto' passes (a command that chooses it per scene), checked at the
        coarsest size it can choose."""
        if self.voxel_size == AUTO:
            if not auto:
                raise InputError(
                    "map config: voxel_size 'auto' is chosen per scene by mapsam run and "
                    "mapsam map; give this command a size in metres"
                )
            dataclasses.replace(self, voxel_size=max(VOXEL_SIZES)).validate()
            return self
        if isinstance(self.voxel_size, bool) or not isinstance(self.voxel_size, int | float):
            raise InputError(
                f"map config: voxel_size must be metres or 'auto', got {self.voxel_size!r}"
            )
        r = self.block_resolution
        depth_range = self.max_depth - self.min_depth
        checks = [
            (
                math.isfinite(self.voxel_size) and self.voxel_size > 0,
                f"voxel_size must be a positive number of metres, got {self.voxel_size}",
            ),
            (r >= 2 and r & (r - 1) == 0 and r <= 32, f"block_resolution {r}: power of 2, 2..32"),
            (
                0 < self.truncation_voxels <= r / 2,
                f"truncation_voxels must lie in (0, block_resolution / 2 = {r / 2}], "
                f"got {self.truncation_voxels}",
            ),
            (self.max_weight > 0, f"max_weight must be positive, got {self.max_weight}"),
            (
                0 < self.min_depth < self.max_depth < math.inf,
                f"need 0 < min_depth < max_depth < inf, got {self.min_depth}, {self.max_depth}",
            ),
            (
                # a band wider than every depth measured has no free space in front of a surface
                not math.isfinite(depth_range) or self.truncation <= depth_range,
                f"voxel_size {self.voxel_size} m is too large: its truncation band "
                f"(truncation_voxels x voxel_size = {self.truncation:g} m) is wider than the depth "
                f"range min_depth..max_depth ({depth_range:g} m)",
            ),
            (
                0.5 < self.measurement_probability < 1,
                f"measurement_probability must lie in (0.5, 1), got {self.measurement_probability}",
            ),
            (
                0 <= self.min_confidence <= 1,
                f"min_confidence must lie in [0, 1], got {self.min_confidence}",
            ),
            (
                self.weighting in ("inverse_square", "constant"),
                f"weighting must be 'inverse_square' or 'constant', got {self.weighting!r}",
            ),
            (
                self.semantic_dtype in ("float16", "float32"),
                f"semantic_dtype must be 'float16' or 'float32', got {self.semantic_dtype!r}",
            ),
        ]
        for ok, message in checks:
            if not ok:
                raise InputError(f"map config: {message}")
        return self


@dataclass
class RenderConfig:
    """How a ray-cast frame becomes a pseudo-label; not part of the map (one map, any render)."""

    smoothing_sigma: float = option(
        0.0,
        "Gaussian blur (pixels) of the rendered 40-class posterior before the argmax "
        "(the thesis' code: 1; 0 = off)",
    )

    def __post_init__(self) -> None:
        check_sigma(self.smoothing_sigma)


def scene_map_config() -> MapConfig:
    """The map settings of the commands that map whole scenes (``run``, ``map``): the voxel
    fitted to each scene's view, since one size does not suit a room at 3 m and a shelf at
    0.5 m. A map built directly (``online``, the library) is given its size (5 cm unless told)."""
    return MapConfig(voxel_size=AUTO)


@dataclass
class MapStageConfig(SelectionConfig):
    """Which frames ``mapsam map`` and ``render`` take and where their map loops run: not saved
    in the map file (:class:`MapConfig` is), so the command's record says them."""

    device: str = option("auto", DEVICE_HELP)
    map_threads: int = option(
        1, "CPU threads of the compiled map loops (the same map for any count)"
    )


def check_sigma(sigma: float) -> float:
    """``sigma`` as a float, or InputError unless it is finite and >= 0."""
    sigma = float(sigma)
    if not math.isfinite(sigma) or sigma < 0:
        raise InputError(f"smoothing_sigma must be a finite number >= 0 (pixels), got {sigma}")
    return sigma

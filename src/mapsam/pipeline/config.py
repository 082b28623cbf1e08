"""Settings of a pipeline run: one dataclass tree, saved as ``RUN/config.json``."""

from __future__ import annotations

from dataclasses import dataclass, field

from mapsam.config import check_seed, option
from mapsam.data.scene_config import SceneConfig
from mapsam.errors import InputError
from mapsam.evaluation.config import EvalConfig
from mapsam.mapping.config import MapConfig, RenderConfig, scene_map_config
from mapsam.refinement.config import RefineConfig, SamConfig
from mapsam.segmentation.config import NetworkConfig


@dataclass
class FramesConfig(SceneConfig):
    """Which frames each stage sees (evaluation: the first 80% of valid frames, as the thesis)."""

    every: int = option(1, "render, refine and evaluate every k-th frame (quick sweeps)")
    integrate_every: int = option(1, "integrate every k-th frame into the map (Kimera: 10)")

    def validate(self) -> FramesConfig:
        """Raise InputError unless both strides are positive (0 has no frames, a negative
        stride would walk the scene backwards)."""
        for name in ("every", "integrate_every"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise InputError(f"{name} must be an integer >= 1, got {value!r}")
        return self


@dataclass
class RunConfig:
    frames: FramesConfig = field(default_factory=FramesConfig)
    network: NetworkConfig = field(default_factory=NetworkConfig)
    map: MapConfig = field(default_factory=scene_map_config)
    render: RenderConfig = field(default_factory=RenderConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)
    sam: SamConfig = field(default_factory=SamConfig)
    evaluation: EvalConfig = field(default_factory=EvalConfig)
    seed: int = option(0, "seed of every random choice")

    def validate(self) -> RunConfig:
        """Raise InputError for any setting the run cannot work with; called before the run
        touches its folder, so that a refused run changes nothing."""
        self.frames.validate()
        self.network.validate()
        self.map.validate(auto=True)  # chosen per scene (run_pipeline, run_scene)
        self.sam.validate()
        check_seed(self.seed)
        return self

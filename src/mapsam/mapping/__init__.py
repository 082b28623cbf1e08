"""Semantic TSDF mapping: block-sparse voxels, Kimera label fusion, ray-cast pseudo-labels."""

from mapsam.mapping.config import MapConfig, RenderConfig
from mapsam.mapping.raycast import RenderResult
from mapsam.mapping.semantic_map import SemanticMap

__all__ = ["MapConfig", "RenderConfig", "RenderResult", "SemanticMap"]

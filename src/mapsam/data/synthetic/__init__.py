"""Synthetic indoor RGB-D scenes with exact NYU40 ground truth and controllable domain shift.

``generate_scene(out_dir, domain, frames, seed, color_size, depth_size)`` writes one scene in
the ScanNet layout (readable by :class:`mapsam.data.Scene`); ``DOMAINS`` holds the styles
(``source`` and the targets) whose parameters make the shift; ``regenerate(recipe, out)``
rebuilds a scene from its ``recipe.json``. Names load on first use, so that importing a light
submodule (the CLI's settings) does not pull in the renderer.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "GENERATOR_VERSION": "generate",
    "generate_scene": "generate",
    "generate_scenes": "generate",
    "regenerate": "generate",
    "scene_seed": "generate",
    "GenerateConfig": "settings",
    "DOMAINS": "style",
    "DomainStyle": "style",
    "get_style": "style",
    "write_preview": "preview",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)

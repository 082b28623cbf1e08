"""What a prompting strategy hands to the decoder: a prompt and what it was aimed at."""

from __future__ import annotations

from dataclasses import dataclass

from mapsam.refinement.components import Component
from mapsam.refinement.segmenter import Prompt


@dataclass
class PlannedPrompt:
    """A prompt with its origin, so that fusion and rejection can judge the mask it returns."""

    prompt: Prompt
    label: int
    """The pseudo-label class the prompt was aimed at (0 for grid points)."""
    component: Component | None = None
    """The component it came from (calculated prompting only)."""
    direct: bool = False
    """The mask takes ``label`` directly (nWm / nWFm) instead of the majority under it."""

"""Grid prompting (thesis 3.4): single-point prompts on a regular grid, blind to the pseudo-label.

Points sit at the centres of ``spacing``-pixel cells (default width // 10, the thesis' value),
so a 320x240 image gets 10 x 7 = 70 prompts and a 1296x968 image 10 x 8 = 80.
"""

from __future__ import annotations

from mapsam.camera import Size
from mapsam.refinement.prompts import PlannedPrompt
from mapsam.refinement.segmenter import Prompt


def grid_points(size: Size, spacing: int | None = None) -> list[tuple[int, int]]:
    """(x, y) grid points, row by row; ``spacing`` defaults to width // 10 (at least 1)."""
    width, height = size
    step = spacing or max(1, width // 10)
    return [(x, y) for y in range(step // 2, height, step) for x in range(step // 2, width, step)]


def grid_prompts(size: Size, spacing: int | None = None) -> list[PlannedPrompt]:
    return [
        PlannedPrompt(Prompt(point=(float(x), float(y))), label=0)
        for x, y in grid_points(size, spacing)
    ]

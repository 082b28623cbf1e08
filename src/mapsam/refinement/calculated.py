"""Calculated prompting (thesis 3.4.1, 4.3): one prompt per selected pseudo-label component.

Region selection (``Ns``, ``Nm``), exclusion (``nW``/``nWF``), centroid (``Normal``/``Ib``),
prompt type (``Normal``/``Obb``/``Op``) and direct assignment (``nWm``/``nWFm``) are decided
here; how masks become labels is fusion's job.
"""

from __future__ import annotations

import numpy as np

from mapsam.refinement.components import (
    covers_multiple_labels,
    find_components,
    inner_box_centre,
    snapped_centroid,
)
from mapsam.refinement.config import RefineConfig, StrategyOptions
from mapsam.refinement.prompts import PlannedPrompt
from mapsam.refinement.segmenter import Prompt


def calculated_prompts(
    pseudo: np.ndarray, cfg: RefineConfig, opts: StrategyOptions | None = None
) -> list[PlannedPrompt]:
    """Prompts for ``pseudo`` (at the SAM input size), in component order; ``opts`` are
    ``cfg.options()`` (default: resolved here).

    With ``max_prompts`` only the largest components are kept (ties: component order).
    """
    opts = opts or cfg.options()
    min_area = cfg.min_area_fraction * pseudo.size if opts.drop_small else 0
    selected = []
    for comp in find_components(pseudo, cfg.dilation):
        if comp.label in opts.exclude_classes or comp.measured_area(cfg.area_of) < min_area:
            continue
        if opts.drop_multi_label and covers_multiple_labels(
            comp, pseudo, cfg.dilation, cfg.multi_label_tolerance
        ):
            continue
        selected.append(comp)
    if cfg.max_prompts is not None and len(selected) > cfg.max_prompts:
        order = sorted(range(len(selected)), key=lambda i: -selected[i].area)
        keep = sorted(order[: cfg.max_prompts])
        selected = [selected[i] for i in keep]
    plans = []
    for comp in selected:
        centre = inner_box_centre(comp) if opts.centroid == "ib" else snapped_centroid(comp)
        point = None if opts.prompt == "obb" else (float(centre[0]), float(centre[1]))
        box = None if opts.prompt == "op" else tuple(map(float, comp.measured_bbox(cfg.box_of)))
        plans.append(
            PlannedPrompt(
                Prompt(point=point, box=box),
                comp.label,
                component=comp,
                direct=comp.label in opts.direct_classes,
            )
        )
    return plans

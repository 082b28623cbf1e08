"""Plots: the per-scene delta bar chart of the thesis' Figure 4.1."""

from __future__ import annotations

import io

import numpy as np

from mapsam.evaluation import THESIS_RULE, UnknownRule
from mapsam.report.results import CellResult, Results


def figure_png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    return buf.getvalue()


def delta_bars(
    res: Results, cells: list[CellResult], title: str, unknown: UnknownRule = THESIS_RULE
) -> bytes:
    """Grouped bars: refined - pseudo mIoU per scene (under ``unknown``), one per configuration."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenes = res.scenes
    fig, ax = plt.subplots(figsize=(max(6, 1.2 * len(scenes) + 2), 3.6))
    width = 0.8 / max(len(cells), 1)
    x = np.arange(len(scenes))
    for k, c in enumerate(cells):
        vals = []
        for s in scenes:
            r, p = c.miou(s, "refined", unknown), c.miou(s, "pseudo", unknown)
            vals.append(r - p if r is not None and p is not None else np.nan)
        ax.bar(x + (k - (len(cells) - 1) / 2) * width, vals, width, label=c.name)
    ax.axhline(0, color="black", linewidth=0.8)
    ax.set_xticks(x, scenes, rotation=30, ha="right", fontsize=8)
    ax.set_ylabel("refined − pseudo mIoU (points)")
    ax.set_title(title)
    ax.legend(fontsize=7, ncol=2)
    ax.grid(axis="y", alpha=0.3)
    data = figure_png(fig)
    plt.close(fig)
    return data

"""Adaptation results for people: a table and a figure over one or several ``mapsam adapt`` runs.

Each run's ``adapt.json`` carries the unadapted source model's scores too, so the figure shows
"no adaptation" beside every run: per scene after adapting on it, and after the whole sequence
on every scene and on the source validation set (forgetting).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from mapsam.adaptation.sequence import trained_end
from mapsam.report.figures import figure_png

SOURCE_VAL = "source val"


def _fmt(v: float | None, signed: bool = False) -> str:
    if v is None:
        return "–"
    return f"{v:+.1f}" if signed else f"{v:.1f}"


def end_scores(rec: dict[str, Any]) -> dict[str, Any]:
    """Scores at the end of a run: after the whole sequence, or for an independent run each
    scene's own model and the mean source-validation score over those models."""
    if rec.get("final"):
        return rec["final"]
    source = [
        st["source_val_after"] for st in rec["steps"] if st.get("source_val_after") is not None
    ]
    return {
        "scenes": {st["scene"]: st["after"] for st in rec["steps"]},
        "source_val": float(np.mean(source)) if source else None,
    }


def adaptation_table(runs: Mapping[str, dict[str, Any]]) -> str:
    """Markdown: per run, mean mIoU of the training labels (and their margin over the model
    before adapting), of the source model / after each scene, final, forgetting,
    source-validation change and training seconds per scene; a merged run (``--merge``) also
    as its trained weights scored."""
    columns = [
        "run", "labels (margin)", "source model", "after each scene", "gain", "after sequence",
        "forgetting", "source val (change)", "train s / scene",
    ]  # fmt: skip
    rows = ["| " + " | ".join(columns) + " |", "|" + " --- |" * len(columns)]
    shown: dict[str, dict[str, Any]] = {}
    for name, rec in runs.items():
        shown[name] = rec
        whole = trained_end(rec)
        if whole is not None:  # a merged run: its trained weights' scores on the next row
            shown[f"{name}: trained weights, not merged"] = whole
    for name, rec in shown.items():
        s = rec.get("summary", {})
        steps = rec["steps"]
        secs = np.mean([st["train_seconds"] for st in steps]) if steps else None
        final = end_scores(rec)
        rows.append(
            f"| {name} | {_fmt(s.get('mean_label_miou'))} "
            f"({_fmt(s.get('mean_teacher_margin'), True)}) "
            f"| {_fmt(s.get('mean_source_model'))} | {_fmt(s.get('mean_after'))} "
            f"| {_fmt(s.get('mean_gain'), True)} | {_fmt(s.get('mean_final'))} "
            f"| {_fmt(s.get('forgetting'), True)} | {_fmt(final.get('source_val'))} "
            f"({_fmt(s.get('source_val_change'), True)}) | {_fmt(secs)} |"
        )
    return "\n".join(rows) + "\n"


def adaptation_figure(runs: Mapping[str, dict[str, Any]]) -> bytes:
    """PNG: left, each scene's validation mIoU right after adapting on it; right, every scene
    and the source validation set after the whole sequence. 'no adaptation' = source model."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    first = next(iter(runs.values()))
    scenes = [st["scene"] for st in first["steps"]]
    baseline = first["baseline"]
    fig, axes = plt.subplots(1, 2, figsize=(max(9, 1.5 * len(scenes) + 5), 3.8), sharey=True)
    series_now = {"no adaptation": [baseline["scenes"].get(s) for s in scenes]}
    series_end = {"no adaptation": [baseline["scenes"].get(s) for s in scenes]}
    series_end["no adaptation"].append(baseline.get("source_val"))
    for name, rec in runs.items():
        after = {st["scene"]: st["after"] for st in rec["steps"]}
        series_now[name] = [after.get(s) for s in scenes]
        final = end_scores(rec)
        series_end[name] = [final["scenes"].get(s) for s in scenes] + [final.get("source_val")]
    panels = (
        (axes[0], scenes, series_now, "right after adapting on each scene"),
        (axes[1], [*scenes, SOURCE_VAL], series_end, "at the end (sequence / own model)"),
    )
    for ax, groups, series, title in panels:
        width = 0.8 / len(series)
        x = np.arange(len(groups))
        for k, (label, vals) in enumerate(series.items()):
            v = [np.nan if a is None else a for a in vals]
            ax.bar(x + (k - (len(series) - 1) / 2) * width, v, width, label=label)
        ax.set_xticks(x, groups, rotation=30, ha="right", fontsize=8)
        ax.set_title(title, fontsize=10)
        ax.grid(axis="y", alpha=0.3)
    axes[0].set_ylabel("validation mIoU (%)")
    axes[1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1))
    data = figure_png(fig)
    plt.close(fig)
    return data

"""Adaptation results for people: a table and a figure over one or several ``mapsam adapt`` runs.

Each run's ``adapt.json`` carries the unadapted source model's scores too, so the figure shows
"no adaptation" beside every run: per scene after adapting on it, and after the whole sequence
on every scene and on the source validation set (forgetting).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from mapsam.adaptation.scores import trained_end
from mapsam.report import panels
from mapsam.report.figures import figure_png
from mapsam.report.tables import Table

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


def scene_table(rec: dict[str, Any]) -> Table:
    """Per scene: the training labels' mIoU, the source model and the adapted network on the
    validation frames, the gain, per relabelling round its labels and gain, and (where the run
    recorded it) the last labels against the network on the pixels they cover."""
    rounds = max((len(st.get("rounds") or [1]) for st in rec["steps"]), default=1)
    extra = [f"round {r + 1}: labels / gain" for r in range(rounds)] if rounds > 1 else []
    covered = any((st.get("rounds") or [{}])[-1].get("label_coverage") for st in rec["steps"])
    if covered:
        extra.append("labels / network on the labels' pixels (coverage)")
    rows = []
    for st in rec["steps"]:
        gain = None if st["after"] is None or st["before"] is None else st["after"] - st["before"]
        cells = [st["scene"], _fmt(st["label_miou"]), _fmt(st["before"]), _fmt(st["after"]),
                 _fmt(gain, True)]  # fmt: skip
        if rounds > 1:
            cells += [f"{_fmt(r['label_miou'])} / {_fmt(r['gain'], True)}" for r in st["rounds"]]
        if covered:
            last = (st.get("rounds") or [{}])[-1]
            cells.append(
                f"{_fmt(last.get('label_miou_covered'))} / "
                f"{_fmt(last.get('network_miou_covered'))} ({_fmt(last.get('label_coverage'))}%)"
            )
        rows.append(cells)
    return Table(
        "Adaptation per scene (validation frames, mIoU %)",
        ["scene", "training labels", "source model", "adapted", "gain", *extra],
        rows,
        signed={4},
    )


def adapted_scenes(rec: dict[str, Any]) -> tuple[str, ...]:
    """The scenes an adaptation record adapted on, by id (a record from before ids were kept:
    by resolved path), so that two runs on copies of a scene match and two rooms alike named
    do not."""
    steps = rec.get("steps", [])
    if steps and all(s.get("scene_id") for s in steps):
        return tuple(s["scene_id"] for s in steps)
    return tuple(str(Path(p).resolve()) for p in rec.get("scenes", []))


def network_of(root: Path, rec: dict[str, Any], step: dict[str, Any]) -> Path:
    """The adapted network that scored ``step``: the scene's own (independent) or the one after
    the sequence."""
    from mapsam.adaptation.layout import MODEL_FILE

    return root / (step.get("model") or MODEL_FILE)


def examples_png(root: Path, rec: dict[str, Any], per_scene: int = 2) -> bytes | None:
    """RGB | GT | source model | adapted network on ``per_scene`` validation frames of every
    scored scene (spread over its validation part), each with its own mIoU; None when no scene
    has GT validation frames."""
    from mapsam.adaptation.config import AdaptConfig
    from mapsam.config import from_args
    from mapsam.data.selection import select_frames, spread
    from mapsam.device import pick_device
    from mapsam.evaluation import ConfusionMatrix
    from mapsam.segmentation.checkpoint import load_checkpoint
    from mapsam.segmentation.inference import Labeler

    cfg = from_args(AdaptConfig, rec["config"])
    device = pick_device()  # this machine's, not the run's: a report may be made elsewhere
    source = load_checkpoint(rec["checkpoint"], device=device).model
    rows, shown = [], set()
    for step, scene_dir in zip(rec["steps"], rec["scenes"], strict=True):
        scene = cfg.scene.open(scene_dir)
        frames = spread(select_frames(scene).validation, per_scene)
        if step["after"] is None or not frames:
            continue
        adapted = load_checkpoint(network_of(root, rec, step), device=device)
        nets = {
            "source model": Labeler(source, device, batch_size=1),
            "adapted": Labeler(adapted.model, device, batch_size=1, bn_domains=adapted.bn_domains),
        }
        for i in frames:
            rgb, gt = scene.read_rgb(i), scene.read_gt(i)
            tiles = [panels.tile(rgb, f"{scene.name} #{i}"), panels.label_tile(gt, "GT", shown)]
            for name, net in nets.items():
                labels = net.predict(rgb[None], scene).labels[0]
                cm = ConfusionMatrix()
                cm.update(labels, gt)
                tiles.append(panels.label_tile(labels, f"{name} {100 * cm.miou:.1f}", shown))
            rows.append(np.concatenate(tiles, axis=1))
    return panels.panel_png(rows, shown) if rows else None

"""The training curve of a ``mapsam train-source`` run: train and validation mIoU per epoch.

Written beside the checkpoint (``CKPT.png``) so a reader sees at a glance whether a run
underfits (both curves low and rising), overfits (train far above validation) or has converged.
"""

from __future__ import annotations

from typing import Any

from mapsam.report.figures import figure_png
from mapsam.segmentation.source_training import next_run


def training_curve(record: dict[str, Any]) -> bytes:
    """PNG of mIoU per epoch (head stage on cached features, then the whole network, then any
    warm restarts) and the training loss, from the record ``train-source`` writes
    (``CKPT.json``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    earlier = record.get("earlier_history", [])
    last = next_run(earlier)
    epochs = [{"stage": "whole network", **h} for h in earlier]
    epochs += [{**h, "stage": "head", "run": last} for h in record.get("head_history", [])]
    epochs += [{"stage": "whole network", **h, "run": last} for h in record["history"]]
    x = list(range(1, len(epochs) + 1))
    fig, (ax, ax_loss) = plt.subplots(1, 2, figsize=(10, 3.6))
    for key, label in (("train_miou", "train frames"), ("val_miou", "validation rooms")):
        ax.plot(x, [e.get(key) for e in epochs], marker="o", label=label)
    ax_loss.plot(x, [e.get("loss") for e in epochs], marker="o", color="grey")
    heads = any(e["stage"] == "head" for e in epochs)
    marks = []  # (position, label): where fine-tuning starts after a head stage, and restarts
    for i in range(1, len(epochs)):
        before, now = epochs[i - 1], epochs[i]
        if now["run"] != before["run"]:
            marks.append((i + 0.5, "restart"))
        elif before["stage"] == "head" and now["stage"] != "head":
            marks.append((i + 0.5, "fine-tune"))
    for a in (ax, ax_loss):
        for pos, text in marks:
            a.axvline(pos, color="k", linestyle=":", linewidth=1)
            a.text(pos + 0.1, 0.02, text, transform=a.get_xaxis_transform(), fontsize=8)
        a.set_xlabel("epoch (head on cached features, then whole network)" if heads else "epoch")
        a.grid(alpha=0.3)
    ax.set_ylabel("mIoU (%)")
    ax.legend(fontsize=8)
    ax_loss.set_ylabel("training loss")
    data = figure_png(fig)
    plt.close(fig)
    return data

"""The adaptation run folder (``mapsam adapt --out RUN``): the one owner of its names.

::

    RUN/adapt.json                     config, recipe, per-scene steps and rounds, summary
    RUN/adapt.png, RUN/adapt.md        the figure and table of the run
    RUN/checkpoints/NN_<scene>.pt      each scene's training (round 1; resumable)
    RUN/checkpoints/NN_<scene>_rR.pt   its relabelling round R
    RUN/rounds/NN_<scene>_rR.pt        the network a round kept, which labels round R + 1
    RUN/models/<scene>.pt              independent mode: each scene's network
    RUN/model.pt                       sequential mode: the network after the sequence
    RUN/labels/, RUN/labels_rR/        pipeline runs that labelled the scenes here (round R)

and the online folder (``mapsam online --out DIR``)::

    DIR/model.pt                       the source weights and the stream's domain's set
    DIR/map.npz, DIR/mesh.ply          the map the stream built (as a pipeline run's)
    DIR/online.json                    config, counters, rounds, every scored frame
"""

from __future__ import annotations

from pathlib import Path

from mapsam.output_folder import LegacyRecord

ADAPT_KIND = "adapt"
"""The kind of folder ``mapsam adapt`` owns (see mapsam.output_folder)."""
RECORD_FILE = "adapt.json"
RECORD = LegacyRecord(RECORD_FILE, ("config", "checkpoint", "scenes", "steps"))
"""What ``adapt --adopt`` checks: an older mapsam's adapt folder holds adapt.json with these."""
FIGURE_FILE = "adapt.png"
TABLE_FILE = "adapt.md"
MODEL_FILE = "model.pt"
"""The sequential run's final network, with batch-norm statistics per domain."""
MODELS_DIR = "models"
"""The independent run's networks, one per scene."""
ONLINE_KIND = "online"
"""The kind of folder ``mapsam online`` owns."""
ONLINE_RECORD = "online.json"
LABELS_DIR = "labels"
"""The pipeline run that labels scenes here when no --labels-from is given (round 1)."""


def labels_root(root: Path, round_: int) -> Path:
    """The pipeline run labelling round ``round_`` (0-based): ``labels``, then ``labels_r2``..."""
    return root / (LABELS_DIR if round_ == 0 else f"{LABELS_DIR}_r{round_ + 1}")


def checkpoint_path(root: Path, position: int, scene_name: str, round_: int = 0) -> Path:
    """Where scene ``position`` trains in round ``round_`` (0-based)."""
    suffix = "" if round_ == 0 else f"_r{round_ + 1}"
    return root / "checkpoints" / f"{position:02d}_{scene_name}{suffix}.pt"


def round_model_path(root: Path, position: int, scene_name: str, round_: int) -> Path:
    """The network round ``round_`` kept, saved so that its hash keys the next round's labels."""
    return root / "rounds" / f"{position:02d}_{scene_name}_r{round_ + 1}.pt"

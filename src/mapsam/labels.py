"""The NYU40 label set: the one place that knows ids, names, colours and the ScanNet mapping.

Label images hold NYU40 ids (uint8, 1..40); 0 means unknown and is ignored by the metric, the
loss and the map fusion. A network's output channel ``c`` is NYU40 id ``c + 1``.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from mapsam.errors import InputError

NUM_CLASSES = 40
"""Number of NYU40 classes (ids 1..40); arrays indexed by id have ``NUM_CLASSES + 1`` entries."""
UNKNOWN = 0
"""The id of unlabelled / ignored pixels."""

NAMES: tuple[str, ...] = (
    "unknown", "wall", "floor", "cabinet", "bed", "chair", "sofa", "table", "door", "window",
    "bookshelf", "picture", "counter", "blinds", "desk", "shelves", "curtain", "dresser",
    "pillow", "mirror", "floormat", "clothes", "ceiling", "books", "refrigerator", "television",
    "paper", "towel", "showercurtain", "box", "whiteboard", "person", "nightstand", "toilet",
    "sink", "lamp", "bathtub", "bag", "otherstructure", "otherfurniture", "otherprop",
)  # fmt: skip
"""``NAMES[i]`` is the name of NYU40 id ``i``; ``NAMES[0]`` is 'unknown'."""

ID: dict[str, int] = {name: i for i, name in enumerate(NAMES)}
"""Name -> NYU40 id, e.g. ``ID["wall"] == 1``."""

# The palette ScanNet's benchmark scripts use for NYU40 (index = id), so mapsam's pictures look
# like the ones users already know.
PALETTE = np.array(
    [
        (0, 0, 0), (174, 199, 232), (152, 223, 138), (31, 119, 180), (255, 187, 120),
        (188, 189, 34), (140, 86, 75), (255, 152, 150), (214, 39, 40), (197, 176, 213),
        (148, 103, 189), (196, 156, 148), (23, 190, 207), (178, 76, 76), (247, 182, 210),
        (66, 188, 102), (219, 219, 141), (140, 57, 197), (202, 185, 52), (51, 176, 203),
        (200, 54, 131), (92, 193, 61), (78, 71, 183), (172, 114, 82), (255, 127, 14),
        (91, 163, 138), (153, 98, 156), (140, 153, 101), (158, 218, 229), (100, 125, 154),
        (178, 127, 135), (120, 185, 128), (146, 111, 194), (44, 160, 44), (112, 128, 144),
        (96, 207, 209), (227, 119, 194), (213, 92, 176), (94, 106, 211), (82, 84, 163),
        (100, 85, 144),
    ],
    dtype=np.uint8,
)  # fmt: skip
"""RGB colour of each NYU40 id, shape (41, 3); id 0 is black."""


def check_label_image(labels: np.ndarray, what: str = "label image") -> np.ndarray:
    """Return ``labels`` as uint8 after checking it is 2-D and holds only ids 0..40."""
    labels = np.asarray(labels)
    if labels.ndim != 2:
        raise InputError(f"{what}: expected an HxW label image, got shape {labels.shape}")
    if labels.size and (labels.min() < 0 or labels.max() > NUM_CLASSES):
        raise InputError(
            f"{what}: label ids must lie in 0..{NUM_CLASSES} (NYU40), "
            f"found {int(labels.min())}..{int(labels.max())}"
        )
    return labels.astype(np.uint8, copy=False)


def colorize(labels: np.ndarray) -> np.ndarray:
    """HxW NYU40 ids -> HxWx3 uint8 RGB with the NYU40 palette."""
    return PALETTE[check_label_image(labels)]


def legend(ids, width: int) -> np.ndarray:
    """A white RGB strip ``width`` wide naming each NYU40 id in ``ids`` beside its colour, so
    that a label picture can be read without the palette (unknown, id 0, shown as black)."""
    import cv2

    ids = sorted({int(i) for i in ids})
    per_row = max(1, width // 150)
    cell_w, cell_h = width // per_row, 20
    img = np.full((max(1, -(-len(ids) // per_row)) * cell_h + 6, width, 3), 255, np.uint8)
    for k, c in enumerate(ids):
        x, y = (k % per_row) * cell_w + 6, (k // per_row) * cell_h + 4
        cv2.rectangle(img, (x, y), (x + 14, y + 14), PALETTE[c].tolist(), -1)
        cv2.rectangle(img, (x, y), (x + 14, y + 14), (120, 120, 120), 1)
        at = (x + 20, y + 12)
        cv2.putText(img, NAMES[c], at, cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
    return img


def class_to_channel(labels: np.ndarray) -> np.ndarray:
    """NYU40 ids -> network channel indices (id - 1); unknown becomes -1."""
    return labels.astype(np.int64) - 1


def channel_to_class(channels: np.ndarray) -> np.ndarray:
    """Network channel indices (argmax of 40 logits) -> NYU40 ids as uint8."""
    return (np.asarray(channels) + 1).astype(np.uint8)


def load_scannet_mapping(tsv_path: str | Path) -> np.ndarray:
    """Read ScanNet's ``scannetv2-labels.combined.tsv`` into a lookup table raw id -> NYU40 id.

    The table is indexed by the raw ScanNet label id (column ``id``) and holds its ``nyu40id``;
    ids the file does not list map to 0 (unknown). The file comes from the user's ScanNet
    download; mapsam never ships it.
    """
    path = Path(tsv_path)
    if not path.is_file():
        raise InputError(f"{path}: ScanNet label mapping (scannetv2-labels.combined.tsv) not found")
    pairs: list[tuple[int, int]] = []
    with path.open(newline="", encoding="utf-8") as f:
        reader = csv.DictReader(f, delimiter="\t")
        missing = {"id", "nyu40id"} - set(reader.fieldnames or ())
        if missing:
            raise InputError(f"{path}: missing column(s) {sorted(missing)} in the header")
        for line_no, row in enumerate(reader, start=2):
            try:
                raw, nyu = int(row["id"]), int(row["nyu40id"] or 0)
            except ValueError as e:
                raise InputError(f"{path}:{line_no}: cannot parse id / nyu40id ({e})") from None
            if not 0 <= nyu <= NUM_CLASSES or raw < 0:
                raise InputError(f"{path}:{line_no}: id {raw} -> nyu40id {nyu} out of range")
            pairs.append((raw, nyu))
    if not pairs:
        raise InputError(f"{path}: no label rows")
    table = np.zeros(max(raw for raw, _ in pairs) + 1, dtype=np.uint8)
    for raw, nyu in pairs:
        table[raw] = nyu
    return table


def map_raw_labels(raw: np.ndarray, table: np.ndarray) -> np.ndarray:
    """Map a raw ScanNet label image through ``table``; ids past its end become unknown."""
    raw = np.asarray(raw, dtype=np.int64)
    out = np.zeros(raw.shape, dtype=np.uint8)
    inside = raw < len(table)
    out[inside] = table[raw[inside]]
    return out

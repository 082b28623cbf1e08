"""Any network's output as NYU40 labels and confidence: its class ids mapped through a class map.

mapsam's own network already speaks NYU40; another network has its own classes. A class map
names, for each of the network's classes (an output channel, a label id, or the name that
stands for ``{class}`` in a file pattern), the NYU40 id it becomes (0 = unknown: ignored by the
map and the metric). ``mapsam import-labels`` and ``mapsam segment --onnx`` both turn the
network's output into a label folder (:mod:`mapsam.data.label_folder`) through this module, so
the two agree on how probabilities become labels.

The class map is a text file, one ``CLASS NYU40`` pair a line (NYU40 as an id or a name of
:data:`mapsam.labels.NAMES`; ``#`` starts a comment), or a JSON object of the same pairs.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from mapsam import labels as nyu40
from mapsam.camera import Size
from mapsam.errors import InputError


def nyu40_id(text: str | int, where: str) -> int:
    """An NYU40 id given as a number (0..40) or a class name ('books')."""
    word = str(text).strip()
    if word.isdigit() and int(word) <= nyu40.NUM_CLASSES:
        return int(word)
    if word in nyu40.ID:
        return nyu40.ID[word]
    raise InputError(f"{where}: {word!r} is neither an NYU40 id (0..40) nor an NYU40 name")


def read_class_map(path: Path) -> dict[str, int]:
    """The network class -> NYU40 id pairs of a class map file (keys as written)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: class map not found")
    text = path.read_text(encoding="utf-8", errors="replace")
    if path.suffix == ".json":
        try:
            pairs = json.loads(text)
        except json.JSONDecodeError as e:
            raise InputError(f"{path}: class map is not valid JSON ({e})") from None
        if not isinstance(pairs, dict):
            raise InputError(f"{path}: class map must be a JSON object of class: NYU40 pairs")
        items = [(str(k), v, f"{path}: {k}") for k, v in pairs.items()]
    else:
        items = []
        for n, line in enumerate(text.splitlines(), start=1):
            words = line.split("#", 1)[0].split()
            if not words:
                continue
            if len(words) != 2:
                raise InputError(f"{path}:{n}: expected 'CLASS NYU40', got {line.strip()!r}")
            items.append((words[0], words[1], f"{path}:{n}"))
    table: dict[str, int] = {}
    for key, value, where in items:
        if key in table:
            raise InputError(f"{where}: class {key!r} is mapped twice")
        table[key] = nyu40_id(value, where)
    if not table:
        raise InputError(f"{path}: class map holds no pairs")
    return table


def id_table(class_map: dict[str, int], where: str) -> dict[int, int]:
    """The class map with integer keys (network channels or label ids)."""
    if not all(k.isdigit() for k in class_map):
        bad = next(k for k in class_map if not k.isdigit())
        raise InputError(f"{where}: class {bad!r} is not a number (channel or label id)")
    return {int(k): v for k, v in class_map.items()}


def channel_table(
    class_map: dict[str, int], channels: int, where: str, map_file: Path
) -> list[int]:
    """NYU40 id of each of ``channels`` output channels; every channel must be mapped."""
    table = id_table(class_map, str(map_file))
    missing = [c for c in range(channels) if c not in table]
    if missing:
        raise InputError(
            f"{where}: {channels} channels, but {map_file} maps no channel {missing[0]} "
            f"({len(missing)} unmapped; map a class to 0 = unknown to ignore it)"
        )
    extra = sorted(set(table) - set(range(channels)))
    if extra:
        raise InputError(f"{where}: {channels} channels, but {map_file} maps channel {extra[0]}")
    return [table[c] for c in range(channels)]


def resize_scores(scores: np.ndarray, size: Size) -> np.ndarray:
    """(C,H,W) float32 scores at ``size`` (area when shrinking, bilinear when enlarging)."""
    if (scores.shape[2], scores.shape[1]) == tuple(size):
        return scores
    interp = cv2.INTER_AREA if size[0] < scores.shape[2] else cv2.INTER_LINEAR
    return np.stack([cv2.resize(s, tuple(size), interpolation=interp) for s in scores])


def softmax(logits: np.ndarray) -> np.ndarray:
    """Softmax over the first axis (channels)."""
    e = np.exp(logits - logits.max(0, keepdims=True))
    return e / e.sum(0, keepdims=True)


def fuse_probabilities(
    probs: np.ndarray,
    nyu_of: list[int],
    background: int | None = None,
    threshold: float = 0.5,
) -> tuple[np.ndarray, np.ndarray]:
    """Labels (uint8 NYU40) and confidence (float32) of (C,H,W) class probabilities.

    Classes mapped to one NYU40 id add up (the chance the pixel is any of them, at most 1).
    The label is the most probable id and its confidence that probability, except with
    ``background`` (for networks that score each object alone): a pixel where no other id
    reaches ``threshold`` (0.5: where ``1 -`` the largest probability is the most probable;
    lower: a network's own detection threshold) is background, with confidence ``1 -`` that
    largest probability, or the background channel's own when that is higher.
    """
    ids = sorted(set(nyu_of))
    merged = np.zeros((len(ids), *probs.shape[1:]), np.float32)
    for c, nyu in enumerate(nyu_of):
        merged[ids.index(nyu)] += probs[c]
    np.clip(merged, 0, 1, out=merged)
    if background is None:
        best = merged.argmax(0)
        labels = np.asarray(ids, np.uint8)[best]
        return labels, np.take_along_axis(merged, best[None], 0)[0]
    others = [k for k, nyu in enumerate(ids) if nyu != background]
    own = merged[ids.index(background)] if background in ids else np.zeros_like(merged[0])
    if not others:
        return np.full(own.shape, background, np.uint8), np.maximum(own, 1 - own)
    best = np.asarray(others)[merged[others].argmax(0)]
    rest = np.take_along_axis(merged, best[None], 0)[0]
    is_background = (rest < threshold) | (own > rest)
    labels = np.where(is_background, background, np.asarray(ids, np.uint8)[best])
    confidence = np.where(is_background, np.maximum(own, 1 - rest), rest)
    return labels.astype(np.uint8), confidence.astype(np.float32)


def map_label_ids(raw: np.ndarray, table: dict[int, int], where: str) -> np.ndarray:
    """A label image of network ids as NYU40 ids; an id the class map lacks is an error."""
    present = np.unique(raw)
    unknown = [int(v) for v in present if int(v) not in table]
    if unknown:
        raise InputError(
            f"{where}: label id {unknown[0]} is not in the class map "
            f"({len(unknown)} unmapped ids: {unknown[:8]})"
        )
    lookup = np.zeros(int(present.max()) + 1, np.uint8)
    for v in present:
        lookup[int(v)] = table[int(v)]
    return lookup[raw]

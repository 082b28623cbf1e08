"""Which frames a stage uses: every k-th, tracked poses only, and the evaluation split."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import TypeVar

import numpy as np

from mapsam.camera import is_finite_pose
from mapsam.config import option
from mapsam.data.scannet import COLOR_DIR, Scene
from mapsam.errors import InputError

EVAL_FRACTION = 0.8
"""The protocol evaluates on the first 80% of valid frames; the rest validate adaptation."""

SelectionT = TypeVar("SelectionT", bound="SelectionConfig")


@dataclass
class SelectionConfig:
    """Which frames a one-stage command (info, segment, evaluate, map, render) takes."""

    every: int = option(1, "take every k-th frame of the scene")

    def validate(self: SelectionT) -> SelectionT:
        """Raise InputError for a stride that selects no frame, before any work starts."""
        if self.every < 1:
            raise InputError(f"--every must be >= 1, got {self.every}")
        return self


@dataclass(frozen=True)
class FrameSelection:
    """Frame ids of a scene, by role. ``frames`` have finite poses; ``valid`` also have GT."""

    frames: list[int]
    skipped_pose: list[int]
    valid: list[int]
    evaluation: list[int]
    validation: list[int]

    def to_dict(self) -> dict[str, list[int]]:
        return asdict(self)


def split_valid(valid: list[int], eval_fraction: float = EVAL_FRACTION) -> tuple[list, list]:
    """First ``eval_fraction`` of the valid frames (rounded) and the rest, in frame order."""
    n_eval = round(len(valid) * eval_fraction)
    return valid[:n_eval], valid[n_eval:]


def select_frames(
    scene: Scene, every: int = 1, eval_fraction: float = EVAL_FRACTION, read_gt: bool = True
) -> FrameSelection:
    """Take every ``every``-th frame, skip non-finite poses, and split frames with GT.

    A frame is valid for evaluation when its GT labels at least one pixel; reading GT costs
    a PNG decode per frame, so ``read_gt=False`` skips it (no valid frames then).
    """
    if every < 1:
        raise ValueError(f"every must be >= 1, got {every}")
    frames, skipped = [], []
    for i in scene.frame_ids[::every]:
        (frames if is_finite_pose(scene.read_pose(i)) else skipped).append(i)
    valid = []
    if read_gt and scene.has_gt:
        for i in frames:
            gt = scene.read_gt(i)
            if gt is not None and gt.any():
                valid.append(i)
    evaluation, validation = split_valid(valid, eval_fraction)
    return FrameSelection(frames, skipped, valid, evaluation, validation)


def require_frames(scene: Scene, sel: FrameSelection) -> FrameSelection:
    """``sel``, unless it holds no frame to work on: an empty scene, or one whose every pose is
    non-finite, is an InputError (a command would otherwise succeed having done nothing)."""
    if not scene.frame_ids:
        raise InputError(f"{scene.root}: no frames (no colour images in {COLOR_DIR}/)")
    if not sel.frames:
        raise InputError(
            f"{scene.root}: none of the {len(sel.skipped_pose)} selected frames has a finite "
            "pose (all are skipped as untracked): nothing to work on"
        )
    return sel


def spread(items: Sequence, n: int) -> list:
    """``n`` items evenly spaced over ``items``, the first and last included (all of them when
    there are fewer): frames to show, to sample or to replay."""
    if n >= len(items):
        return list(items)
    if n <= 0:
        return []
    return [items[i] for i in np.linspace(0, len(items) - 1, n).round().astype(int)]

"""The replay pool and the 1:1 mixing of replay frames into a scene's training epochs.

Forgetting is held back by showing the network, beside the new scene, frames it learnt before:
a fixed number of frames spread evenly over all earlier scenes (their pseudo / refined labels)
plus a share of the source set with its GT. Which frames, and in which order, depends only on
the seed, the scene's position and the epoch, so a resumed run trains on the same batches.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from mapsam.adaptation.config import ReplayConfig
from mapsam.data.selection import spread
from mapsam.segmentation.dataset import LabelledFrame
from mapsam.segmentation.train import Plan


def replay_pool(
    earlier: Sequence[Sequence[LabelledFrame]],
    source: Sequence[LabelledFrame],
    cfg: ReplayConfig,
) -> list[LabelledFrame]:
    """``cfg.replay`` frames split evenly over the earlier scenes (each scene's share spread
    over its frames), then ``cfg.source_fraction`` of the source frames, spread the same way;
    empty when ``cfg.mix`` is 0 (no replay: the pool must not even weigh the loss's classes)."""
    pool: list[LabelledFrame] = []
    if cfg.mix <= 0:
        return pool
    if earlier and cfg.replay > 0:
        share = np.full(len(earlier), cfg.replay // len(earlier))
        share[: cfg.replay % len(earlier)] += 1
        for frames, n in zip(earlier, share, strict=True):
            pool += spread(frames, int(n))
    pool += spread(source, round(len(source) * cfg.source_fraction))
    return pool


def mixed_plan(n_current: int, n_pool: int, mix: float, seed: int, position: int) -> Plan:
    """Each epoch: every current frame once, in a fresh order, with ``mix`` pool frames after
    each (drawn without repeats while the pool lasts). Indices ``>= n_current`` are pool frames.
    """
    per_frame = mix if n_pool else 0.0

    def plan(epoch: int) -> list[int]:
        rng = np.random.default_rng([seed, position, epoch, 2])
        current = rng.permutation(n_current)
        n_replay = round(n_current * per_frame)
        passes = -(-n_replay // n_pool) if n_replay else 0
        draws = [int(d) for _ in range(passes) for d in rng.permutation(n_pool)][:n_replay]
        order: list[int] = []
        taken = 0
        for k, c in enumerate(current):
            order.append(int(c))
            due = round((k + 1) * per_frame)
            order += [n_current + d for d in draws[taken:due]]
            taken = due
        return order

    return plan

"""Weight-space ensembling: keep the network part of the way between where a scene's training
started and where it ended.

Fine-tuning from a good starting point ends in the same basin of the loss, so the straight line
between the two weight sets is itself a line of good networks (Wortsman et al., "Robust
fine-tuning of zero-shot models", WiSE-FT). Half-way along it a network keeps much more of what
the starting network knew, gives up part of the gain (and can even beat the fine-tuned end on
the new data, whose labels here are noisy: pseudo or refined, never GT); it costs no training,
only an average.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch

from mapsam.errors import InputError


def merge_state(
    start: Mapping[str, torch.Tensor], end: Mapping[str, torch.Tensor], share: float
) -> dict[str, torch.Tensor]:
    """``(1 - share) * start + share * end`` for every floating tensor of two state dicts of one
    architecture (weights and batch-norm running statistics alike); the others (batch counts)
    are ``end``'s. ``share`` (in [0, 1]) 1 is ``end``, 0 is ``start``."""
    if start.keys() != end.keys():
        raise InputError("cannot merge weights of two different networks")
    return {
        k: torch.lerp(start[k].to(v.dtype), v, share) if v.is_floating_point() else v.clone()
        for k, v in end.items()
    }

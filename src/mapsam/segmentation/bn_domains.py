"""Batch-norm statistics per domain: one set of weights, running statistics chosen per scene.

Fine-tuning on a target room moves two things: the weights, and the batch-norm running
statistics, which follow the colours and lighting of the batches seen. Kept per domain (as
AdaBN does, Li et al., "Revisiting Batch Normalization for Practical Domain Adaptation"), the
target's statistics serve the target while the source keeps its own, so much of the gain stays
where it was made and the source does not pay for it. A checkpoint holds the model's own
statistics (the source's) in its weights and the adapted ones under ``bn_domains``
(domain name -> buffer name -> tensor); :class:`mapsam.segmentation.inference.Labeler`
applies the set of the scene it processes.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from contextlib import contextmanager

import torch
from torch import nn

from mapsam.data.scannet import Scene
from mapsam.errors import InputError

BNState = dict[str, torch.Tensor]
SOURCE = "source"
"""The name of the model's own statistics."""


def bn_state(model: nn.Module) -> BNState:
    """Copies of every batch-norm running statistic, keyed as in ``model.state_dict()``."""
    out = {}
    for name, m in model.named_modules():
        if isinstance(m, nn.modules.batchnorm._BatchNorm):
            for buf in ("running_mean", "running_var", "num_batches_tracked"):
                value = getattr(m, buf)
                if value is not None:
                    out[f"{name}.{buf}" if name else buf] = value.detach().clone()
    return out


def apply_bn_state(model: nn.Module, state: Mapping[str, torch.Tensor]) -> None:
    """Write a :func:`bn_state` into ``model`` (same architecture), in place."""
    buffers = dict(model.named_buffers())
    missing = [k for k in state if k not in buffers]
    if missing:
        raise InputError(f"batch-norm statistics do not fit the model: no buffer {missing[0]!r}")
    with torch.no_grad():
        for k, v in state.items():
            buffers[k].copy_(v.to(buffers[k].device, buffers[k].dtype))


@contextmanager
def using_bn(model: nn.Module, state: Mapping[str, torch.Tensor] | None) -> Iterator[nn.Module]:
    """The model with ``state`` applied inside the block, its own statistics restored after."""
    if state is None:
        yield model
        return
    own = bn_state(model)
    apply_bn_state(model, state)
    try:
        yield model
    finally:
        apply_bn_state(model, own)


def scene_domain(scene: Scene) -> str:
    """The domain a scene belongs to: what its ``mapsam.json`` says, else its folder name."""
    return str(scene.meta.get("domain") or scene.name)


def resolve_domain(domains: Mapping[str, BNState], wanted: str, scene: Scene | None = None) -> str:
    """The name of the statistics to use: ``wanted`` (``source`` = the model's own), or with
    ``auto`` the scene's domain when the checkpoint holds it, else ``source``."""
    if wanted == "auto":
        name = scene_domain(scene) if scene is not None else SOURCE
        return name if name in domains else SOURCE
    if wanted != SOURCE and wanted not in domains:
        known = ", ".join([SOURCE, *sorted(domains)])
        raise InputError(f"no batch-norm statistics for domain {wanted!r} (known: {known})")
    return wanted


def pick_domain(
    domains: Mapping[str, BNState], wanted: str, scene: Scene | None = None
) -> BNState | None:
    """The statistics :func:`resolve_domain` names; None for the model's own."""
    name = resolve_domain(domains, wanted, scene)
    return None if name == SOURCE else domains[name]

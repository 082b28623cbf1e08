"""Batch-norm statistics per domain: one set of weights, running statistics chosen per scene.

Fine-tuning on a target room moves two things: the weights, and the batch-norm running
statistics, which follow the colours and lighting of the batches seen. Kept per domain (as
AdaBN does, Li et al., "Revisiting Batch Normalization for Practical Domain Adaptation"), the
target's statistics serve the target while the source keeps its own, so much of the gain stays
where it was made and the source does not pay for it. A checkpoint holds the model's own
statistics (the source's) in its weights and the adapted ones under ``bn_domains``
(domain name -> buffer name -> tensor); :class:`mapsam.segmentation.inference.Labeler`
applies the set of the scene it processes. A set may also hold trained parameters: batch norm's
scale and shift (then a domain has its own of those too, as in domain-specific batch norm, Chang
et al., "Domain-Specific Batch Normalization for Unsupervised Domain Adaptation"), and with them
the decoder head (a domain's own classifier on the source's features). Whatever a set holds,
the model's own tensors stay the source's, so the source domain runs the source network.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from contextlib import AbstractContextManager, contextmanager, nullcontext
from dataclasses import dataclass
from functools import partial
from typing import Literal

import torch
from torch import nn

from mapsam.data.scannet import Scene
from mapsam.errors import InputError

BNState = dict[str, torch.Tensor]
SOURCE = "source"
"""The name of the model's own statistics."""


STATISTICS = ("running_mean", "running_var", "num_batches_tracked")
AFFINE = ("weight", "bias")
HEAD = "classifier."
"""The decoder head's parameter names start so (torchvision's DeepLabV3, every backbone)."""
DomainParams = Literal["none", "bn", "bn-head"]
"""Which trained parameters a domain keeps its own of: none (statistics only), batch norm's scale
and shift, or those and the decoder head."""


def domain_parameters(model: nn.Module, kept: DomainParams) -> list[str]:
    """The names of the parameters that ``kept`` gives each domain its own of."""
    if kept == "none":
        return []
    names = []
    for n, m in model.named_modules():
        if isinstance(m, nn.modules.batchnorm._BatchNorm) and m.affine:
            names += [f"{n}.{k}" if n else k for k in AFFINE]
    if kept == "bn-head":
        names += [n for n, _ in model.named_parameters() if n.startswith(HEAD) and n not in names]
    return names


def train_domain_only(model: nn.Module, train_params: str) -> list[str]:
    """The parameters each domain keeps its own of under ``train_params`` (``all``: none, every
    weight shared and trained), and, when there are some, only those left trainable: so
    nothing the source domain uses moves (``mapsam adapt`` and ``mapsam online``)."""
    params = domain_parameters(model, "none" if train_params == "all" else train_params)
    if params:
        for name, p in model.named_parameters():
            p.requires_grad_(name in params)
    return params


def domain_rates(
    model: nn.Module, params: Sequence[str], bn_lr: float, head_lr: float
) -> dict[str, float]:
    """Learning rates of the per-domain ``params``: ``bn_lr`` for batch norm's scale and
    shift, ``head_lr`` for the decoder head's (the whole network's rate barely moves so few
    weights)."""
    bn = set(domain_parameters(model, "bn"))
    return {p: bn_lr if p in bn else head_lr for p in params}


def bn_state(model: nn.Module, params: Sequence[str] = ()) -> BNState:
    """Copies of every batch-norm running statistic and of the parameters named ``params``
    (see :func:`domain_parameters`), keyed as in ``model.state_dict()``."""
    out = {}
    for name, m in model.named_modules():
        if isinstance(m, nn.modules.batchnorm._BatchNorm):
            for key in STATISTICS:
                value = getattr(m, key)
                if value is not None:
                    out[f"{name}.{key}" if name else key] = value.detach().clone()
    held = dict(model.named_parameters())
    return out | {k: held[k].detach().clone() for k in params}


def _tensors(model: nn.Module, keys: Iterable[str]) -> dict[str, torch.Tensor]:
    """The model's buffers and parameters named ``keys``; a key it lacks is refused."""
    held = dict(model.named_buffers()) | dict(model.named_parameters())
    missing = [k for k in keys if k not in held]
    if missing:
        raise InputError(f"batch-norm statistics do not fit the model: no tensor {missing[0]!r}")
    return {k: held[k] for k in keys}


def apply_bn_state(model: nn.Module, state: Mapping[str, torch.Tensor]) -> None:
    """Write a :func:`bn_state` into ``model`` (same architecture), in place."""
    with torch.no_grad():
        for k, t in _tensors(model, state).items():
            t.copy_(state[k].to(t.device, t.dtype))


@contextmanager
def using_bn(model: nn.Module, state: Mapping[str, torch.Tensor] | None) -> Iterator[nn.Module]:
    """The model with ``state`` applied inside the block, its own values restored after."""
    if state is None:
        yield model
        return
    own = {k: t.detach().clone() for k, t in _tensors(model, state).items()}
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


def bn_layers(model: nn.Module) -> list[nn.modules.batchnorm._BatchNorm]:
    """The batch-norm layers of ``model``."""
    return [m for m in model.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]


@torch.no_grad()
def settle_statistics(model: nn.Module, batches: Iterable[torch.Tensor], share: float) -> None:
    """Move every batch-norm layer's running statistics ``share`` of the way from the model's
    own to those of ``batches`` (averaged over all of them, as AdaBN estimates a domain's), in
    place; the rest of the network is in eval mode meanwhile and every mode is restored after.

    Why (``--bn blend``): the statistics a few small training batches of one room leave behind
    follow that room's content as much as its look, and estimated on a target alone they were
    seen to cost a strong source model 17 points; the source's, kept as a prior (as Schneider
    et al., "Improving robustness against common corruptions by covariate shift adaptation",
    weigh them), hold what the room's frames cannot show. Held fixed afterwards, training and
    inference normalise alike."""
    layers = bn_layers(model)
    before = [(m.running_mean.clone(), m.running_var.clone(), m.momentum) for m in layers]
    counts = [m.num_batches_tracked.clone() for m in layers]
    modes = [m.training for m in model.modules()]
    model.eval()
    for m in layers:
        m.reset_running_stats()
        m.momentum = None  # a cumulative average: every batch weighs the same
        m.train()
    seen, estimated = 0, False
    try:
        for x in batches:
            model(x)
            seen += 1
        if not seen:
            raise InputError("no frames to estimate batch-norm statistics on")
        estimated = True
    finally:  # on failure the model's own statistics go back as they were
        for m, (mean, var, momentum), count in zip(layers, before, counts, strict=True):
            m.running_mean.copy_(torch.lerp(mean, m.running_mean, share) if estimated else mean)
            m.running_var.copy_(torch.lerp(var, m.running_var, share) if estimated else var)
            m.num_batches_tracked.copy_(count)
            m.momentum = momentum
        for m, mode in zip(model.modules(), modes, strict=True):
            m.training = mode


@dataclass(frozen=True)
class BNRouting:
    """Which training frames of a mixed batch another domain's statistics normalise.

    Replay mixes frames of other domains (the source set, earlier rooms) into a scene's
    batches. Normalised by batch statistics, they would pull the scene's statistics towards a
    mixture and train the weights under a normalisation that inference never uses (it applies
    one domain's set to one scene). Routed, a replay frame is normalised by its own domain's
    stored statistics (batch norm in eval mode, nothing updated) and the scene's frames by
    their batch statistics, which alone update the scene's set: domain-specific batch norm
    (after Chang et al., "Domain-Specific Batch Normalization for Unsupervised Domain
    Adaptation"), with shared affine weights."""

    states: tuple[BNState | None, ...]
    """Per training-set index: None = the domain being trained, else the statistics to use."""

    def groups(
        self, indices: Sequence[int]
    ) -> tuple[list[int], list[tuple[BNState | None, list[int]]]]:
        """The batch positions of ``indices`` normalised by batch statistics (the trained
        domain's frames), and the others by the stored statistics that normalise them (None:
        the trained domain's running ones, for a lone frame of it: batch norm cannot take a
        batch of one)."""
        own = [p for p, i in enumerate(indices) if self.states[i] is None]
        trained = own if len(own) > 1 else []
        stored: dict[int, tuple[BNState | None, list[int]]] = {}
        for p, i in enumerate(indices):
            if p not in trained:
                state = self.states[i]
                stored.setdefault(id(state), (state, []))[1].append(p)
        return trained, list(stored.values())

    def parts(
        self, model: nn.Module, indices: Sequence[int]
    ) -> list[tuple[list[int], Callable[[], AbstractContextManager]]]:
        """The batch's groups for :func:`mapsam.segmentation.train.train_step`, each with the
        context that normalises it."""
        trained, stored = self.groups(indices)
        out = [(trained, nullcontext)] if trained else []
        return out + [(pos, partial(normalised_by, model, state)) for state, pos in stored]


@contextmanager
def normalised_by(model: nn.Module, state: Mapping[str, torch.Tensor] | None) -> Iterator[None]:
    """Batch norm in eval mode with ``state`` (None: the model's own running statistics) inside
    the block; statistics and modes restored after, nothing updated."""
    layers = bn_layers(model)
    modes = [m.training for m in layers]
    for m in layers:
        m.eval()
    try:
        with using_bn(model, state):
            yield
    finally:
        for m, mode in zip(layers, modes, strict=True):
            m.train(mode)

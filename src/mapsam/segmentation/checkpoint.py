"""Saving and loading DeepLabV3 weights: mapsam's own format and what other code writes.

mapsam's format is a ``torch.save`` dict: ``format``, ``version``, ``backbone``, ``classes`` (the
NYU40 names of the 40 channels), ``config`` and ``metrics`` (the run record) and ``state_dict``;
while training runs it also holds ``train_state`` (optimizer, schedule, RNG, history) so that an
interrupted run resumes exactly. Also accepted: a plain torchvision state dict of
``deeplabv3_*`` (keys ``backbone.*``, ``classifier.*``), and PyTorch-Lightning (or
DataParallel / ``torch.compile``) checkpoints whose keys carry wrapper prefixes such as
``model.`` or ``net.``, which are stripped. Files load with ``weights_only=True``; one holding
other pickled Python objects loads only when the caller says it trusts the file.
"""

from __future__ import annotations

import pickle
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from mapsam import labels as nyu40
from mapsam.errors import InputError
from mapsam.io import atomic_path, not_written
from mapsam.segmentation.model import BACKBONES, build_model

FORMAT = "mapsam-deeplabv3"
VERSION = 1
CLASSES: tuple[str, ...] = nyu40.NAMES[1:]
"""Channel c predicts NYU40 id c + 1, named ``CLASSES[c]``."""
MODEL_ROOTS = ("backbone.", "classifier.", "aux_classifier.")
WRAPPER_PREFIXES = (
    "module.",
    "_orig_mod.",
    "model.",
    "_model.",
    "net.",
    "network.",
    "seg_model.",
    "segmentation_model.",
    "deeplab.",
)
"""Attribute names that training wrappers put in front of the DeepLabV3 keys."""
CLASSIFIER_KEY = "classifier.4.weight"
"""The last conv of torchvision's DeepLabHead: its first dimension is the class count."""


@dataclass
class Checkpoint:
    """A loaded model and what its file said about it."""

    model: nn.Module
    backbone: str
    path: Path
    kind: str
    """'mapsam', 'state_dict' or 'prefixed' (Lightning-style)."""
    config: dict[str, Any] = field(default_factory=dict)
    metrics: dict[str, Any] = field(default_factory=dict)
    train_state: dict[str, Any] | None = None
    bn_domains: dict[str, dict[str, torch.Tensor]] = field(default_factory=dict)
    """Batch-norm statistics (and scale and shift, where trained per domain) per adapted domain
    (see :mod:`mapsam.segmentation.bn_domains`)."""


def save_checkpoint(
    path: str | Path,
    model: nn.Module,
    backbone: str,
    config: Mapping[str, Any] | None = None,
    metrics: Mapping[str, Any] | None = None,
    train_state: Mapping[str, Any] | None = None,
    half: bool = False,
    bn_domains: Mapping[str, Mapping[str, torch.Tensor]] | None = None,
) -> None:
    """Write mapsam's format atomically; ``half`` stores float weights as float16 (half size).
    ``bn_domains`` (kept in float32: a few hundred kB at most) are batch-norm statistics per
    domain, and with them the domain's own scale and shift where it has them."""
    state = {
        k: v.detach().to("cpu", torch.float16 if half and v.is_floating_point() else None)
        for k, v in model.state_dict().items()
    }
    obj: dict[str, Any] = {
        "format": FORMAT,
        "version": VERSION,
        "backbone": backbone,
        "classes": list(CLASSES),
        "config": dict(config or {}),
        "metrics": dict(metrics or {}),
        "state_dict": state,
    }
    if train_state is not None:
        obj["train_state"] = dict(train_state)
    if bn_domains:
        obj["bn_domains"] = {
            d: {k: v.detach().cpu() for k, v in state.items()} for d, state in bn_domains.items()
        }
    # Into an open file, not a path: torch names the archive's inner folder after the file, and
    # the temporary name is random, so the same network would give other bytes on every save
    # (and another sha256, which keys the labels a network made: a resumed run relabelled).
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        try:
            torch.save(obj, f)
        except RuntimeError as e:  # torch's zip writer reports a full disk as a RuntimeError
            raise not_written(path, str(e).splitlines()[0]) from None


def is_mapsam_checkpoint(path: Path) -> bool:
    """Whether ``path`` is a checkpoint in mapsam's own format (what mapsam may replace)."""
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception:  # any file torch cannot read as weights is not one
        return False
    return isinstance(obj, dict) and obj.get("format") == FORMAT


def read_file(path: str | Path, trusted: bool = False) -> Any:
    """``torch.load`` on the CPU with errors that name the file and what to do."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: checkpoint file not found")
    try:
        return torch.load(path, map_location="cpu", weights_only=not trusted)
    except pickle.UnpicklingError as e:
        if "Unsupported global" in str(e):
            raise InputError(
                f"{path}: the checkpoint holds pickled Python objects besides weights; load it "
                "only if you trust its source: `mapsam segment`, `run` and `experiment` take "
                "--trust-checkpoint (trusted=True in Python)"
            ) from None
        raise InputError(f"{path}: not a readable PyTorch checkpoint (corrupt file?)") from None
    except (RuntimeError, EOFError, OSError, ValueError, zipfile.BadZipFile) as e:
        first = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise InputError(f"{path}: not a readable PyTorch checkpoint ({first})") from None


def _tensors_only(obj: Any) -> bool:
    return isinstance(obj, Mapping) and bool(obj) and all(torch.is_tensor(v) for v in obj.values())


def find_state_dict(obj: Any, path: Path) -> tuple[dict[str, torch.Tensor], str]:
    """The weights inside whatever a file held, with the kind of file it was.

    A wrapper's ``state_dict`` may hold non-tensor entries (metric states); they are dropped.
    """
    if isinstance(obj, nn.Module):
        return obj.state_dict(), "state_dict"
    if isinstance(obj, Mapping) and obj.get("format") == FORMAT:
        return dict(obj["state_dict"]), "mapsam"
    if _tensors_only(obj):
        return dict(obj), "state_dict"
    if isinstance(obj, Mapping):
        for key in ("state_dict", "model_state_dict", "model", "net"):
            inner = obj.get(key)
            if isinstance(inner, Mapping) and any(torch.is_tensor(v) for v in inner.values()):
                return {k: v for k, v in inner.items() if torch.is_tensor(v)}, "prefixed"
    raise InputError(f"{path}: no state dict found (expected mapsam's format or tensor weights)")


def strip_prefixes(state: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Drop wrapper prefixes until keys start at the DeepLabV3 model; keep only model keys.

    Keys outside the model (a loss's class weights, metric buffers) are left out; a file with no
    model key at all keeps its keys, so that the mismatch error can name them.
    """
    out: dict[str, torch.Tensor] = {}
    for key, value in state.items():
        k = key
        while not k.startswith(MODEL_ROOTS):
            prefix = next((p for p in WRAPPER_PREFIXES if k.startswith(p)), None)
            if prefix is None:
                break
            k = k[len(prefix) :]
        if k.startswith(MODEL_ROOTS):
            out[k] = value
    return out or dict(state)


def infer_backbone(state: Mapping[str, torch.Tensor], path: Path) -> str:
    """Which of :data:`BACKBONES` a state dict belongs to, from its key names."""
    if "backbone._conv_stem.weight" in state:
        return "efficientnet_lite0"
    if "backbone.layer4.0.conv1.weight" in state:
        if "backbone.layer3.22.conv1.weight" in state:
            return "resnet101"
        raise InputError(f"{path}: a ResNet backbone other than ResNet-101 (not supported)")
    if "backbone.16.0.weight" in state:
        return "mobilenet_v3_large"
    first = ", ".join(list(state)[:3])
    raise InputError(
        f"{path}: cannot tell the backbone from the keys (first: {first}); "
        f"name it (one of {', '.join(BACKBONES)})"
    )


def check_classes(state: Mapping[str, torch.Tensor], path: Path, classes: Any = None) -> None:
    """The file must predict the 40 NYU40 classes, in NYU40 order."""
    expected = nyu40.NUM_CLASSES
    if CLASSIFIER_KEY in state and state[CLASSIFIER_KEY].shape[0] != expected:
        n = state[CLASSIFIER_KEY].shape[0]
        raise InputError(
            f"{path}: the classifier predicts {n} classes ({CLASSIFIER_KEY} has shape "
            f"{tuple(state[CLASSIFIER_KEY].shape)}); mapsam needs {expected} (NYU40)"
        )
    if classes is not None and list(classes) != list(CLASSES):
        if len(classes) != expected:
            raise InputError(f"{path}: {len(classes)} classes; mapsam needs {expected} (NYU40)")
        c = next(i for i, (a, b) in enumerate(zip(classes, CLASSES, strict=True)) if a != b)
        raise InputError(
            f"{path}: channel {c} is {classes[c]!r}, but NYU40 id {c + 1} is {CLASSES[c]!r}"
        )


def load_weights(model: nn.Module, state: Mapping[str, torch.Tensor], path: Path) -> None:
    """Load ``state`` after checking every key and shape, naming the first that does not fit."""
    own = model.state_dict()
    if not any(k.startswith("aux_classifier.") for k in own):
        state = {k: v for k, v in state.items() if not k.startswith("aux_classifier.")}
    missing = [k for k in own if k not in state]
    unexpected = [k for k in state if k not in own]
    if missing or unexpected:
        parts = []
        if missing:
            parts.append(f"missing key {missing[0]!r} ({len(missing)} missing)")
        if unexpected:
            parts.append(f"unexpected key {unexpected[0]!r} ({len(unexpected)} unexpected)")
        raise InputError(f"{path}: weights do not fit the model: {'; '.join(parts)}")
    for k, v in own.items():
        if state[k].shape != v.shape:
            raise InputError(
                f"{path}: key {k!r} has shape {tuple(state[k].shape)}, "
                f"the model expects {tuple(v.shape)}"
            )
    model.load_state_dict({k: state[k].to(v.dtype) for k, v in own.items()})


def load_checkpoint(
    path: str | Path,
    backbone: str | None = None,
    device: torch.device | str = "cpu",
    trusted: bool = False,
) -> Checkpoint:
    """Build the model a checkpoint describes and load its weights (any accepted format).

    ``backbone`` is needed only when the keys do not tell it; given with a mapsam file, it must
    match the file's.
    """
    path = Path(path)
    obj = read_file(path, trusted)
    state, kind = find_state_dict(obj, path)
    meta: Mapping[str, Any] = obj if kind == "mapsam" else {}
    state = strip_prefixes(state)
    stored = meta.get("backbone")
    if backbone and stored and backbone != stored:
        raise InputError(f"{path}: holds a {stored} model, not {backbone}")
    name = stored or backbone or infer_backbone(state, path)
    if name not in BACKBONES:
        raise InputError(f"{path}: unknown backbone {name!r} (one of {', '.join(BACKBONES)})")
    check_classes(state, path, meta.get("classes"))
    model = build_model(name, pretrained=False)
    load_weights(model, state, path)
    domains = dict(meta.get("bn_domains", {}))
    own = model.state_dict()
    for domain, stats in domains.items():
        bad = [k for k, v in stats.items() if k not in own or own[k].shape != v.shape]
        if bad:
            raise InputError(f"{path}: batch-norm statistics of {domain!r} do not fit ({bad[0]!r})")
    return Checkpoint(
        model=model.to(device),
        backbone=name,
        path=path,
        kind=kind,
        config=dict(meta.get("config", {})),
        metrics=dict(meta.get("metrics", {})),
        train_state=meta.get("train_state"),
        bn_domains=domains,
    )

"""Checking one frame's inputs and laying them out as integration wants them.

Bad input raises InputError naming the value; usable depth is [min_depth, max_depth] (NaN is
not). Images are flattened with a zero border of one pixel, so that a voxel projecting just
outside the image reads 'no measurement' with no bounds test.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from mapsam import labels as nyu40
from mapsam.camera import Size
from mapsam.errors import InputError
from mapsam.mapping import integrate_kernels as kernels
from mapsam.mapping.compiled import use_compiled
from mapsam.mapping.config import MapConfig
from mapsam.mapping.semantics import MeasurementModel

ArrayLike = np.ndarray | torch.Tensor
TOUCH_ROWS = 120
"""Block touching samples every s-th pixel, s = height // TOUCH_ROWS: the gap between samples
(a few mm to 3 cm) is far below a block, and a block missed at a band's rim only holds voxels
with |sdf| near the truncation, which do not decide the surface."""


@dataclass
class FrameTensors:
    """One frame prepared for integration."""

    depth: torch.Tensor
    """((H+2) * (W+2),) float32 metres, 0 where the depth is not usable."""
    weight: torch.Tensor
    """((H+2) * (W+2),) float32 measurement weight, 0 where the depth is not usable."""
    size: Size
    """(W, H) of the image before padding."""
    points: torch.Tensor
    """(3, N) float32 world points of the (strided) usable depth pixels, for block touching."""
    labels: torch.Tensor | None = None
    """((H+2) * (W+2),) float32 NYU40 ids (0 = ignore) of hard-label measurements."""
    scores: torch.Tensor | None = None
    """((H+2) * (W+2), C) score increments of soft measurements (all 0 = ignore)."""


def prepare_frame(
    cfg: MapConfig,
    model: MeasurementModel | None,
    depth: ArrayLike,
    pose: np.ndarray,
    touch_rays: torch.Tensor,
    stride: int,
    labels: ArrayLike | None,
    probs: ArrayLike | None,
    confidence: ArrayLike | None,
    device: torch.device,
    compiled: bool | None = None,
) -> FrameTensors | None:
    """The frame's tensors, or None when no pixel has usable depth.

    ``touch_rays`` (3, N) are the camera rays (z = 1) of every ``stride``-th pixel;
    ``compiled``: see :func:`~mapsam.mapping.compiled.use_compiled`.
    """
    d = _as_image(depth, "depth", device)
    if not d.is_floating_point():
        raise InputError(f"depth: expected float metres, got {d.dtype}")
    h, w = d.shape
    hard = model is not None and labels is not None
    planes = torch.empty((3 if hard else 2, h + 2, w + 2), device=device)
    if use_compiled(compiled, device):
        depth_range = np.array([cfg.min_depth, cfg.max_depth], dtype=np.float32)
        inverse_square = cfg.weighting == "inverse_square"
        rot = np.ascontiguousarray(pose[:3, :3], dtype=np.float32)
        found = kernels.usable_depth(
            d.float().numpy(), depth_range, inverse_square, planes.numpy(), stride,
            touch_rays.numpy(), rot, pose[:3, 3].astype(np.float32),
        )  # fmt: skip
        points = torch.from_numpy(found)
    else:
        for border in (planes[:, 0], planes[:, -1], planes[:, :, 0], planes[:, :, -1]):
            border.zero_()
        rot = torch.from_numpy(pose[:3, :3]).float().to(device)
        centre = torch.from_numpy(pose[:3, 3]).float().to(device)
        points = _usable_depth(cfg, d, planes, stride, touch_rays, rot, centre)
    if points.shape[1] == 0:
        return None
    frame = FrameTensors(
        depth=planes[0].view(-1),
        weight=planes[1].view(-1),
        size=(w, h),
        points=points,
    )
    if labels is not None and probs is not None:
        raise InputError("give labels or probs, not both")
    if model is None:
        return frame
    threshold = cfg.min_confidence
    if probs is not None:
        frame.scores = _soft_scores(model, probs, (w, h), threshold, device)
        return frame
    if labels is None:
        return frame
    label_p = planes[2, 1:-1, 1:-1]
    label_p.copy_(_label_image(labels, (w, h), device))
    if confidence is not None and threshold > 0:
        conf = _as_image(confidence, "confidence", device)
        _check_size(conf, (w, h), "confidence")
        label_p.masked_fill_(conf < threshold, 0)
    frame.labels = planes[2].view(-1)
    return frame


def _usable_depth(
    cfg: MapConfig,
    d: torch.Tensor,
    planes: torch.Tensor,
    stride: int,
    touch_rays: torch.Tensor,
    rot: torch.Tensor,
    centre: torch.Tensor,
) -> torch.Tensor:
    """Fill the depth and weight planes; the world points (3, M) of the usable samples of
    ``depth[::stride, ::stride]`` (torch operations; the CPU runs the compiled loop)."""
    depth_p, weight_p = planes[0, 1:-1, 1:-1], planes[1, 1:-1, 1:-1]
    # usable depth: min_depth < d < max_depth, NaN not; in float arithmetic (sign of a product
    # that is positive inside the range), as torch's comparisons into bool tensors are slow
    d = d.float().nan_to_num(0.0, 0.0, 0.0)
    inside = (d - cfg.min_depth).mul_(cfg.max_depth - d).clamp_(min=0).sign_()
    torch.mul(d, inside, out=depth_p)
    if cfg.weighting == "inverse_square":  # 1 / 0 = inf marks no depth: weight 0
        torch.mul(depth_p, depth_p, out=weight_p).reciprocal_().nan_to_num_(posinf=0.0)
    else:
        weight_p.copy_(depth_p > 0)
    strided = depth_p[::stride, ::stride].reshape(-1)
    sub = strided.nonzero().squeeze(1)
    x, y, z = touch_rays.index_select(1, sub) * strided.index_select(0, sub)
    # term by term, as the compiled loop sums (a matmul's order would differ in rounding)
    return rot[:, :1] * x + rot[:, 1:2] * y + rot[:, 2:] * z + centre[:, None]


def _as_image(image: ArrayLike, what: str, device: torch.device) -> torch.Tensor:
    t = torch.as_tensor(image, device=device)
    if t.ndim != 2 or t.numel() == 0:
        raise InputError(f"{what}: expected a non-empty HxW image, got shape {tuple(t.shape)}")
    return t


def _check_size(image: torch.Tensor, size: Size, what: str) -> None:
    w, h = size
    if image.shape[:2] != (h, w):
        raise InputError(
            f"{what}: size {image.shape[1]}x{image.shape[0]} does not match the {w}x{h} depth"
        )


def _label_image(labels: ArrayLike, size: Size, device: torch.device) -> torch.Tensor:
    if isinstance(labels, np.ndarray) and labels.dtype == np.uint8:
        top = int(labels.max()) if labels.size else 0  # numpy is quick on uint8; no sync
        lab = _as_image(labels, "labels", device)
        low = 0
    else:
        lab = _as_image(labels, "labels", device)
        if lab.is_floating_point() or lab.dtype == torch.bool:
            raise InputError(f"labels: expected integer NYU40 ids, got {lab.dtype}")
        low, top = (int(v) for v in torch.aminmax(lab.int()))
    _check_size(lab, size, "labels")
    if low < 0 or top > nyu40.NUM_CLASSES:
        raise InputError(f"labels: ids must lie in 0..{nyu40.NUM_CLASSES}, found {low}..{top}")
    return lab


def _soft_scores(
    model: MeasurementModel,
    probs: ArrayLike,
    size: Size,
    threshold: float,
    device: torch.device,
) -> torch.Tensor:
    """Padded ((H+2) * (W+2), C) score increments; ignored pixels hold 0."""
    w, h = size
    q = torch.as_tensor(probs, device=device).float()
    if q.shape != (h, w, model.num_classes):
        raise InputError(
            f"probs: expected shape {(h, w, model.num_classes)} to match the {w}x{h} depth, "
            f"got {tuple(q.shape)}"
        )
    low, high = torch.aminmax(q)
    if not bool(torch.isfinite(q).all()) or float(low) < 0 or float(high) > 1:
        raise InputError("probs: values must be finite probabilities in [0, 1]")
    out = torch.zeros((h + 2, w + 2, model.num_classes), device=device)
    inner = out[1:-1, 1:-1]
    inner.copy_(model.soft_scores(q))
    if threshold > 0:
        inner.masked_fill_((q.amax(-1) < threshold)[..., None], 0)
    return out.view(-1, model.num_classes)

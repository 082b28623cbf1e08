"""Depth units measured from geometry: the scale at which overlapping views agree.

With poses in metres, depth in the right units is consistent across views: a pixel of one frame,
back-projected at its depth and projected into a neighbouring frame, lands where that frame
measures the same depth. Depth read at a wrong scale moves the point in proportion while the
camera's translation stays fixed, so the point lands elsewhere and at another depth. The
robust disagreement of a few frame pairs, searched over a factor on the stored depth
(log-spaced, then refined), is least at the factor that turns the stored depth into metres.

The search says when it cannot tell instead of guessing: poses without translation agree at
every scale, as do views of a flat wall seen while moving along it, and a handful of valid
pixels agree with anything.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from mapsam.camera import backproject, invert_pose, is_finite_pose, project, transform_points

ANCHORS = 8
"""Frame pairs compared: one per anchor frame, the anchors spread over the frames given."""
WINDOW = 30
"""How many following frames an anchor's partner is looked for in."""
BASELINE_M = 0.3
"""A partner is the first following frame this far from its anchor (parallax to measure)..."""
MAX_ANGLE_DEG = 30.0
"""...that still looks the same way (so that the two views overlap)."""
MIN_BASELINE_M = 1e-3
"""Pairs that moved less say nothing about the scale."""
POINTS_PER_PAIR = 2000
MIN_POINTS = 300
TOLERANCE = 0.03
"""Relative depth difference at which two views' depths stop agreeing (the robust kernel's
width; sensor noise and nearest-pixel sampling stay well below it)."""
RANGE_M = (0.1, 30.0)
"""The search puts the stored median depth anywhere in this range (metres)."""
COARSE_STEP = 1.04
"""Ratio between neighbouring factors of the coarse search."""
MARGIN = 0.02
"""Factors whose cost lies within this of the least (a cost of 1 = no pixel agrees) are not
told apart from the best one."""
MAX_SPREAD = 1.25
"""The measurement counts when the factors within ``MARGIN`` span at most this ratio..."""
MIN_AGREEING = 0.2
"""...and at least this share of the sampled pixels agree at the best factor."""


@dataclass
class DepthView:
    """One frame as the measurement sees it: ``depth`` HxW float metres as stored (0 = no
    measurement), ``K`` the depth image's 3x3 intrinsics, ``pose`` the depth camera's
    camera-to-world pose."""

    depth: np.ndarray
    K: np.ndarray
    pose: np.ndarray

    @classmethod
    def of_frame(
        cls, depth: np.ndarray, K: np.ndarray, pose: np.ndarray, depth_to_color: np.ndarray | None
    ) -> DepthView:
        """The view of a frame whose ``pose`` is the colour camera's, its depth camera offset
        by ``depth_to_color`` (None: the cameras share a centre)."""
        return cls(depth, K, pose @ depth_to_color if depth_to_color is not None else pose)


@dataclass
class ScaleMeasurement:
    """``factor`` turns the stored depth into metres (None when it cannot be told; ``reason``
    says why); ``spread`` the range of factors that agree almost as well."""

    factor: float | None
    reason: str | None
    pairs: int
    points: int
    agreeing_share: float = 0.0
    spread: tuple[float, float] | None = None


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle between the optical axes of two camera-to-world poses."""
    return float(np.degrees(np.arccos(np.clip(a[:3, 2] @ b[:3, 2], -1.0, 1.0))))


def choose_pairs(ids: list[int], pose_of: Callable[[int], np.ndarray]) -> list[tuple[int, int]]:
    """Up to ``ANCHORS`` (anchor, partner) frame ids: anchors spread over ``ids``, each with
    the first of its next ``WINDOW`` frames that moved ``BASELINE_M`` looking the same way,
    else the one of them that moved most (pairs that did not move are left out)."""
    if len(ids) < 2:
        return []
    pairs = []
    picks = np.unique(np.linspace(0, len(ids) - 2, min(ANCHORS, len(ids) - 1)).round())
    for k in picks.astype(int):
        anchor = pose_of(ids[k])
        if not is_finite_pose(anchor):
            continue
        best, moved = None, MIN_BASELINE_M
        for j in ids[k + 1 : k + 1 + WINDOW]:
            pose = pose_of(j)
            if not is_finite_pose(pose) or _angle_deg(anchor, pose) > MAX_ANGLE_DEG:
                continue
            baseline = float(np.linalg.norm(pose[:3, 3] - anchor[:3, 3]))
            if baseline >= moved:
                best, moved = j, baseline
            if baseline >= BASELINE_M:
                break
        if best is not None:
            pairs.append((ids[k], best))
    return pairs


@dataclass
class _Pair:
    points: np.ndarray  # (N, 3) anchor pixels in the anchor camera, at the stored scale
    a_to_b: np.ndarray  # 4x4, anchor camera to partner camera
    depth_b: np.ndarray
    K_b: np.ndarray


def _prepare(a: DepthView, b: DepthView) -> _Pair:
    valid = np.flatnonzero(a.depth.ravel() > 0)
    keep = valid[np.linspace(0, len(valid) - 1, min(POINTS_PER_PAIR, len(valid))).astype(int)]
    points = backproject(a.depth.astype(np.float64), a.K).reshape(-1, 3)[keep]
    return _Pair(points, invert_pose(b.pose) @ a.pose, b.depth, b.K)


def _costs(pair: _Pair, factors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per factor, the summed robust cost and the count of agreeing pixels of one pair."""
    moved = transform_points(factors[:, None, None] * pair.points, pair.a_to_b)
    uv, z = project(moved, pair.K_b)
    h, w = pair.depth_b.shape
    u, v = np.rint(uv[..., 0]).astype(np.int64), np.rint(uv[..., 1]).astype(np.int64)
    inside = (z > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    measured = np.zeros(z.shape)
    measured[inside] = pair.depth_b[v[inside], u[inside]]
    measured *= factors[:, None]
    seen = measured > 0
    r = np.zeros(z.shape)
    r[seen] = np.log(z[seen] / measured[seen])
    cost = np.where(seen, r**2 / (r**2 + TOLERANCE**2), 1.0)
    return cost.sum(1), (seen & (np.abs(r) < TOLERANCE)).sum(1)


def measure_depth_factor(pairs: list[tuple[DepthView, DepthView]]) -> ScaleMeasurement:
    """The factor on the stored depth at which the pairs' views agree best (see the module)."""
    if not pairs:
        return ScaleMeasurement(
            None,
            "the camera does not move between tracked frames (poses without translation)",
            0,
            0,
        )
    prepared = [_prepare(a, b) for a, b in pairs]
    points = sum(len(p.points) for p in prepared)
    if points < MIN_POINTS:
        reason = f"too few valid depth pixels ({points} in {len(pairs)} frame pairs)"
        return ScaleMeasurement(None, reason, len(pairs), points)
    stored = np.concatenate([a.depth[a.depth > 0] for a, _ in pairs])
    median = float(np.median(stored))

    def evaluate(factors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        results = [_costs(p, factors) for p in prepared]
        return sum(c for c, _ in results) / points, sum(n for _, n in results) / points

    lo, hi = (np.log(m / median) for m in RANGE_M)
    coarse = np.exp(np.arange(lo, hi + np.log(COARSE_STEP), np.log(COARSE_STEP)))
    cost, _ = evaluate(coarse)
    best = int(np.argmin(cost))
    near = cost <= cost[best] + MARGIN
    first, last = best, best
    while first > 0 and near[first - 1]:
        first -= 1
    while last < len(coarse) - 1 and near[last + 1]:
        last += 1
    spread = (float(coarse[first]), float(coarse[last]))
    factor = float(coarse[best])
    for step in (np.log(COARSE_STEP), np.log(COARSE_STEP) / 20):  # refine around the best
        fine = factor * np.exp(np.linspace(-step, step, 41))
        fine_cost, agreeing = evaluate(fine)
        factor, share = float(fine[np.argmin(fine_cost)]), float(agreeing[np.argmin(fine_cost)])
    reason = None
    if first == 0 or last == len(coarse) - 1 or spread[1] / spread[0] > MAX_SPREAD:
        reason = (
            f"the views agree about as well at {spread[0]:.3g}x-{spread[1]:.3g}x the stored "
            "depth (too little parallax: camera motion without translation, or along a flat "
            "surface)"
        )
    elif share < MIN_AGREEING:
        reason = (
            f"the views do not agree at any scale (at best {100 * share:.0f}% of the pixels "
            "match: poses not in metres, or not the depth camera's?)"
        )
    spread = (min(spread[0], factor), max(spread[1], factor))  # the refined one lies in it
    return ScaleMeasurement(None if reason else factor, reason, len(pairs), points, share, spread)

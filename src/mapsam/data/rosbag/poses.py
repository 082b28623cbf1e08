"""Camera poses over time (ROS quaternions become matrices in :func:`mapsam.camera.pose_matrices`).

A pose stream is one stamped topic (:class:`StampedPoses`) or a TF chain of static and moving
transforms (:class:`TransformChain`); both answer one question, ``at``: the pose nearest each
query stamp and how far (in seconds) the stamps used lie from it, so that the caller applies
one tolerance to every source.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np

from mapsam.camera import invert_pose
from mapsam.data.rosbag.sync import nearest
from mapsam.errors import InputError


@dataclass
class StampedPoses:
    """A pose stream: (N,) stamps in ns and (N, 4, 4) transforms, in any order."""

    stamps: list[int] = field(default_factory=list)
    poses: list[np.ndarray] = field(default_factory=list)

    def add(self, stamp: int, pose: np.ndarray) -> None:
        self.stamps.append(stamp)
        self.poses.append(pose)

    def at(self, queries: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(M, 4, 4) poses nearest the (M,) query stamps and their gaps in seconds."""
        index, gaps = nearest(np.asarray(self.stamps, dtype=np.int64), queries)
        if not self.poses:
            return np.full((len(queries), 4, 4), np.nan), gaps
        return np.stack(self.poses)[index], gaps


@dataclass
class TransformChain:
    """parent <- ... <- child as links, each a constant 4x4 or a stream, maybe inverted."""

    links: list[tuple[np.ndarray | StampedPoses, bool]]

    def at(self, queries: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Chain product at each query; the gap is the worst of the moving links' gaps."""
        poses = np.broadcast_to(np.eye(4), (len(queries), 4, 4)).copy()
        gaps = np.zeros(len(queries))
        for link, inverted in self.links:
            if isinstance(link, StampedPoses):
                step, link_gaps = link.at(queries)
                gaps = np.maximum(gaps, link_gaps)
            else:
                step = np.broadcast_to(link, (len(queries), 4, 4))
            poses = poses @ (invert_pose(step) if inverted else step)
        return poses, gaps


class TransformTree:
    """TF as ROS records it: edges parent -> child, static ones (/tf_static) and moving ones."""

    def __init__(self) -> None:
        self.static: dict[tuple[str, str], np.ndarray] = {}
        self.moving: dict[tuple[str, str], StampedPoses] = {}

    def add(self, stamp: int, parent: str, child: str, pose: np.ndarray, static: bool) -> None:
        if static:
            self.static[(parent, child)] = pose
        else:
            self.moving.setdefault((parent, child), StampedPoses()).add(stamp, pose)

    def chain(self, parent: str, child: str, what: str) -> TransformChain:
        """The transform path from ``child`` up to ``parent`` (edges may be walked backwards)."""
        if parent == child:
            raise InputError(f"{what}: TF parent and child are the same frame {parent!r}")
        edges = {**self.static, **self.moving}
        neighbours: dict[str, list[tuple[str, tuple[str, str], bool]]] = {}
        for a, b in edges:
            neighbours.setdefault(a, []).append((b, (a, b), False))
            neighbours.setdefault(b, []).append((a, (a, b), True))
        came_from: dict[str, tuple[str, tuple[str, str], bool] | None] = {parent: None}
        queue = deque([parent])
        while queue and child not in came_from:
            frame = queue.popleft()
            for nxt, edge, inverted in neighbours.get(frame, []):
                if nxt not in came_from:
                    came_from[nxt] = (frame, edge, inverted)
                    queue.append(nxt)
        if child not in came_from:
            known = ", ".join(f"{a} -> {b}" for a, b in sorted(edges)) or "none"
            raise InputError(
                f"{what}: no TF path from {parent!r} to {child!r} "
                f"(transforms in the bag: {known}); set --tf-parent / --tf-child"
            )
        links = []
        frame = child
        while (step := came_from[frame]) is not None:
            frame, edge, inverted = step
            links.append((self.moving.get(edge, self.static.get(edge)), inverted))
        return TransformChain(links[::-1])

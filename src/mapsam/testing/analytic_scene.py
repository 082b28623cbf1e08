"""A box room with boxes and spheres inside, ray traced exactly: ground truth for the map.

Depth and labels of any camera are computed in closed form (slab and sphere intersections), so
the map's tests and benchmark know the true surface and classes with no data set. World axes:
z up, the room spans ``[0, size]``; cameras use OpenCV axes like every mapsam pose.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mapsam import labels as nyu40
from mapsam.camera import Size, pixel_rays
from mapsam.data.frame import Frame


@dataclass(frozen=True)
class Box:
    lo: tuple[float, float, float]
    hi: tuple[float, float, float]
    label: int


@dataclass(frozen=True)
class Sphere:
    centre: tuple[float, float, float]
    radius: float
    label: int


@dataclass
class AnalyticRoom:
    """Room interior ``[0, size]`` (walls, floor, ceiling) holding boxes and spheres."""

    size: tuple[float, float, float] = (6.0, 5.0, 3.0)
    boxes: list[Box] = field(default_factory=list)
    spheres: list[Sphere] = field(default_factory=list)

    def trace(self, origin: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ray parameter t of the first hit and its NYU40 label, for rays ``origin + t dirs``."""
        hi = np.asarray(self.size)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / dirs
            exits = np.where(dirs > 0, (hi - origin) * inv, -origin * inv)
        exits = np.where(np.isfinite(exits) & (exits > 0), exits, np.inf)
        axis = exits.argmin(1)
        t = exits[np.arange(len(dirs)), axis]
        up = dirs[:, 2] > 0
        room_labels = np.where(
            axis < 2, nyu40.ID["wall"], np.where(up, nyu40.ID["ceiling"], nyu40.ID["floor"])
        )
        label = room_labels.astype(np.uint8)
        for box in self.boxes:
            with np.errstate(divide="ignore", invalid="ignore"):
                a = (np.asarray(box.lo) - origin) * inv
                b = (np.asarray(box.hi) - origin) * inv
            near = np.nanmax(np.minimum(a, b), 1)
            far = np.nanmin(np.maximum(a, b), 1)
            hit = (near <= far) & (near > 0) & (near < t)
            t = np.where(hit, near, t)
            label = np.where(hit, box.label, label)
        for s in self.spheres:
            oc = origin - np.asarray(s.centre)
            a = (dirs * dirs).sum(1)
            b = (dirs * oc).sum(1)
            c = (oc * oc).sum() - s.radius**2
            disc = b * b - a * c
            root = (-b - np.sqrt(np.maximum(disc, 0))) / a
            hit = (disc > 0) & (root > 0) & (root < t)
            t = np.where(hit, root, t)
            label = np.where(hit, s.label, label)
        return t, label.astype(np.uint8)

    def render(self, K: np.ndarray, pose: np.ndarray, size: Size) -> tuple[np.ndarray, np.ndarray]:
        """Exact depth (float32 metres along the optical axis) and NYU40 labels of a camera."""
        w, h = size
        cam = pixel_rays(np.asarray(K, np.float64), size, np.zeros(0))
        dirs = cam.reshape(-1, 3) @ pose[:3, :3].T  # z-component 1 in the camera: t = depth
        t, label = self.trace(pose[:3, 3], dirs)
        return t.reshape(h, w).astype(np.float32), label.reshape(h, w)

    def frames(self, poses: list[np.ndarray], K: np.ndarray, size: Size) -> list[Frame]:
        """Frames (grey RGB, exact depth and GT) seen from ``poses``."""
        out = []
        for i, pose in enumerate(poses):
            depth, gt = self.render(K, pose, size)
            rgb = np.full((size[1], size[0], 3), 128, np.uint8)
            out.append(Frame(i, rgb, depth, pose, K.copy(), K.copy(), gt))
        return out


def furnished_room(size: tuple[float, float, float] = (6.0, 5.0, 3.0)) -> AnalyticRoom:
    """A room with a table, a cabinet, a bed-sized box and two balls, away from the walk."""
    sx, sy, _ = size
    boxes = [
        Box((0.3, 0.3, 0.0), (1.1, 1.5, 0.75), nyu40.ID["table"]),
        Box((sx - 0.7, 0.4, 0.0), (sx - 0.1, 2.0, 1.8), nyu40.ID["cabinet"]),
        Box((sx - 2.2, sy - 1.2, 0.0), (sx - 0.2, sy - 0.1, 0.5), nyu40.ID["bed"]),
    ]
    spheres = [
        Sphere((0.7, 0.9, 1.0), 0.25, nyu40.ID["otherprop"]),
        Sphere((0.8, sy - 0.8, 0.4), 0.4, nyu40.ID["chair"]),
    ]
    return AnalyticRoom(size, boxes, spheres)


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Camera-to-world pose (OpenCV axes) at ``eye`` looking at ``target``, world z up."""
    forward = target - eye
    forward = forward / np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([right, down, forward], 1)
    pose[:3, 3] = eye
    return pose


def orbit_poses(room: AnalyticRoom, count: int, height: float = 1.4) -> list[np.ndarray]:
    """A walk on an ellipse around the room centre, looking outwards and slightly down, with
    some sway, so that every wall and object is seen from several sides."""
    centre = np.asarray(room.size) / 2
    poses = []
    for i in range(count):
        a = 2 * np.pi * i / count
        eye = np.array([
            centre[0] + 0.25 * room.size[0] * np.cos(a),
            centre[1] + 0.25 * room.size[1] * np.sin(a),
            height + 0.2 * np.sin(3 * a),
        ])  # fmt: skip
        look = a + 0.9 + 0.5 * np.sin(2 * a)
        target = eye + np.array([np.cos(look), np.sin(look), -0.35 - 0.2 * np.cos(a)])
        poses.append(look_at(eye, target))
    return poses


def pinhole(size: Size, fov_deg: float = 60.0) -> np.ndarray:
    """Intrinsics of a ``size`` camera with a horizontal field of view (pixel centres)."""
    w, h = size
    f = 0.5 * w / np.tan(np.radians(fov_deg) / 2)
    return np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])


def box_surface_points(room: tuple[float, float, float], spacing: float) -> np.ndarray:
    """Points on the six faces of the box ``[0, room]``, ``spacing`` apart."""
    axes = [np.arange(0, r + 1e-9, spacing) for r in room]
    faces = []
    for a in range(3):
        b, c = [i for i in range(3) if i != a]
        gb, gc = np.meshgrid(axes[b], axes[c], indexing="ij")
        for value in (0.0, room[a]):
            pts = np.empty((gb.size, 3))
            pts[:, a], pts[:, b], pts[:, c] = value, gb.ravel(), gc.ravel()
            faces.append(pts)
    return np.concatenate(faces)

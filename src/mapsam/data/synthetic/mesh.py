"""Triangle soup for the renderer: primitives (box, frustum, sphere, wavy sheet) with UVs in metres.

Every vertex carries position, normal, texture coordinates in metres along the surface (so a
material's pattern keeps its physical size on any part), a material index and an instance id
(one id per labelled object; the instance -> NYU40 table turns the rendered id image into GT).
Parts are built in a local frame and placed with a 4x4 transform; the world has z up and the
floor at z = 0.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

VERTEX_FLOATS = 9
"""position (3), normal (3), uv in metres (2), material index (1)."""


def rotation_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotation_x(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def transform(yaw: float = 0.0, offset: tuple[float, float, float] = (0, 0, 0)) -> np.ndarray:
    """4x4 rigid transform: rotate about z by ``yaw`` then translate by ``offset``."""
    T = np.eye(4)
    T[:3, :3] = rotation_z(yaw)
    T[:3, 3] = offset
    return T


@dataclass
class Triangles:
    """Triangles of one primitive in a local frame: (n, 3, 3) corners, normals and (n, 3, 2) UVs."""

    corners: np.ndarray
    normals: np.ndarray
    uvs: np.ndarray

    def transformed(self, T: np.ndarray) -> Triangles:
        R = T[:3, :3]
        return Triangles(self.corners @ R.T + T[:3, 3], self.normals @ R.T, self.uvs)


def _quads(corners: np.ndarray, normals: np.ndarray, uvs: np.ndarray) -> Triangles:
    """(n, 4, ...) quads (counter-clockwise seen from the normal side) -> 2n triangles."""
    idx = np.array([0, 1, 2, 0, 2, 3])
    return Triangles(
        corners[:, idx].reshape(-1, 3, 3),
        normals[:, idx].reshape(-1, 3, 3),
        uvs[:, idx].reshape(-1, 3, 2),
    )


def quad(origin, edge_u, edge_v, uv0: tuple[float, float] = (0.0, 0.0)) -> Triangles:
    """A parallelogram from ``origin`` spanned by ``edge_u`` and ``edge_v`` (normal u x v)."""
    o, eu, ev = (np.asarray(a, dtype=np.float64) for a in (origin, edge_u, edge_v))
    n = np.cross(eu, ev)
    n /= np.linalg.norm(n)
    lu, lv = np.linalg.norm(eu), np.linalg.norm(ev)
    corners = np.array([[o, o + eu, o + eu + ev, o + ev]])
    uvs = np.array([[(0, 0), (lu, 0), (lu, lv), (0, lv)]]) + np.asarray(uv0)
    return _quads(corners, np.broadcast_to(n, (1, 4, 3)).copy(), uvs)


def box(size, center=(0.0, 0.0, 0.0)) -> Triangles:
    """An axis-aligned box of ``size`` (x, y, z) around ``center``; faces UV-mapped in metres."""
    sx, sy, sz = (float(s) for s in size)
    c = np.asarray(center, dtype=np.float64)
    hx, hy, hz = sx / 2, sy / 2, sz / 2
    faces = [  # origin, edge_u, edge_v (u x v = outward normal)
        ((-hx, -hy, -hz), (0, sy, 0), (sx, 0, 0)),  # bottom (-z)
        ((-hx, -hy, hz), (sx, 0, 0), (0, sy, 0)),  # top (+z)
        ((-hx, -hy, -hz), (sx, 0, 0), (0, 0, sz)),  # front (-y)
        ((hx, hy, -hz), (-sx, 0, 0), (0, 0, sz)),  # back (+y)
        ((-hx, hy, -hz), (0, -sy, 0), (0, 0, sz)),  # left (-x)
        ((hx, -hy, -hz), (0, sy, 0), (0, 0, sz)),  # right (+x)
    ]
    return merge([quad(c + np.asarray(o), u, v) for o, u, v in faces])


def frustum(
    r_bottom: float, r_top: float, height: float, segments: int = 16, caps: bool = True
) -> Triangles:
    """A cylinder or truncated cone standing on z = 0 (lamp shades, legs, bins), smooth-shaded."""
    a = np.linspace(0, 2 * np.pi, segments + 1)
    a0, a1 = a[:-1], a[1:]
    slope = (r_bottom - r_top) / height

    def ring(r, z, ang):
        return np.stack([r * np.cos(ang), r * np.sin(ang), np.full_like(ang, z)], -1)

    def nrm(ang):
        v = np.stack([np.cos(ang), np.sin(ang), np.full_like(ang, slope)], -1)
        return v / np.linalg.norm(v, axis=-1, keepdims=True)

    corners = np.stack(
        [
            ring(r_bottom, 0, a0),
            ring(r_bottom, 0, a1),
            ring(r_top, height, a1),
            ring(r_top, height, a0),
        ],
        1,
    )
    normals = np.stack([nrm(a0), nrm(a1), nrm(a1), nrm(a0)], 1)
    r_mid = (r_bottom + r_top) / 2
    uvs = np.stack(
        [
            np.stack([a0 * r_mid, np.zeros_like(a0)], -1),
            np.stack([a1 * r_mid, np.zeros_like(a1)], -1),
            np.stack([a1 * r_mid, np.full_like(a1, height)], -1),
            np.stack([a0 * r_mid, np.full_like(a0, height)], -1),
        ],
        1,
    )
    parts = [_quads(corners, normals, uvs)]
    if caps:
        for r, z, sign in ((r_top, height, 1.0), (r_bottom, 0.0, -1.0)):
            if r <= 0:
                continue
            rim0, rim1 = ring(r, z, a0), ring(r, z, a1)
            centre = np.broadcast_to([0.0, 0.0, z], rim0.shape)
            tri = np.stack([centre, rim0, rim1] if sign > 0 else [centre, rim1, rim0], 1)
            parts.append(
                Triangles(tri, np.broadcast_to([0, 0, sign], tri.shape).copy(), tri[..., :2].copy())
            )
    return merge(parts)


def sphere(radius: float, segments: int = 12, center=(0.0, 0.0, 0.0)) -> Triangles:
    """A UV sphere (globe lamps, vases, balls), smooth-shaded."""
    th = np.linspace(0, np.pi, segments + 1)
    ph = np.linspace(0, 2 * np.pi, 2 * segments + 1)
    T, P = np.meshgrid(th, ph, indexing="ij")
    n = np.stack([np.sin(T) * np.cos(P), np.sin(T) * np.sin(P), np.cos(T)], -1)
    uv = np.stack([P * radius, T * radius], -1)
    grid = [(slice(None, -1), slice(None, -1)), (slice(1, None), slice(None, -1))]
    grid += [(slice(1, None), slice(1, None)), (slice(None, -1), slice(1, None))]
    corners_n = np.stack([n[g] for g in grid], 2).reshape(-1, 4, 3)
    corners_uv = np.stack([uv[g] for g in grid], 2).reshape(-1, 4, 2)
    quads = _quads(corners_n * radius + np.asarray(center), corners_n, corners_uv)
    return quads


def wavy_sheet(width: float, height: float, amplitude: float, wavelength: float) -> Triangles:
    """A vertical sheet in the x-z plane with folds along x (curtains), facing -y."""
    n_seg = max(4, int(np.ceil(width / wavelength * 8)))
    x = np.linspace(0, width, n_seg + 1)
    y = amplitude * np.sin(2 * np.pi * x / wavelength)
    dy = amplitude * 2 * np.pi / wavelength * np.cos(2 * np.pi * x / wavelength)
    nrm = np.stack([dy, -np.ones_like(x), np.zeros_like(x)], -1)
    nrm /= np.linalg.norm(nrm, axis=-1, keepdims=True)
    s = np.concatenate([[0], np.cumsum(np.hypot(np.diff(x), np.diff(y)))])
    i0, i1 = np.arange(n_seg), np.arange(1, n_seg + 1)

    def pt(i, z):
        return np.stack([x[i], y[i], np.full(len(i), z)], -1)

    corners = np.stack([pt(i0, 0), pt(i0, height), pt(i1, height), pt(i1, 0)], 1)
    normals = np.stack([nrm[i0], nrm[i0], nrm[i1], nrm[i1]], 1)
    uvs = np.stack(
        [
            np.stack([s[i], np.full(len(i), z)], -1)
            for i, z in ((i0, 0), (i0, height), (i1, height), (i1, 0))
        ],
        1,
    )
    return _quads(corners, normals, uvs)


def merge(parts: list[Triangles]) -> Triangles:
    return Triangles(
        np.concatenate([p.corners for p in parts]),
        np.concatenate([p.normals for p in parts]),
        np.concatenate([p.uvs for p in parts]),
    )


@dataclass
class SceneMesh:
    """All triangles of a scene, tagged with material and instance, ready for one draw call."""

    _chunks: list[tuple[Triangles, int, int]] = field(default_factory=list)

    def add(self, tris: Triangles, material: int, instance: int) -> None:
        self._chunks.append((tris, material, instance))

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """(N, 9) float32 vertices (see VERTEX_FLOATS) and (N,) int32 instance ids, N = 3 x tris."""
        verts, inst = [], []
        for tris, material, instance in self._chunks:
            n = len(tris.corners) * 3
            v = np.empty((n, VERTEX_FLOATS), dtype=np.float32)
            v[:, 0:3] = tris.corners.reshape(-1, 3)
            v[:, 3:6] = tris.normals.reshape(-1, 3)
            v[:, 6:8] = tris.uvs.reshape(-1, 2)
            v[:, 8] = material
            verts.append(v)
            inst.append(np.full(n, instance, dtype=np.int32))
        return np.concatenate(verts), np.concatenate(inst)

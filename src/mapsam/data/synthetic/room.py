"""Procedural room shells: rectangular and L-shaped rooms with walls, floor, ceiling, doors,
windows (real openings, so sunlight falls through them) and ceiling lamps.

The floor plan is a union of axis-aligned rectangles inside [0, W] x [0, D]; walls run
counter-clockwise around it, so each wall's inward normal is its direction turned left.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mapsam.data.synthetic.furniture import Part, bx
from mapsam.data.synthetic.materials import MaterialLibrary
from mapsam.data.synthetic.mesh import Triangles, frustum, quad, transform

WALL_THICKNESS = 0.2
"""Depth of window reveals; walls themselves are single surfaces."""

SIZE_RANGE: dict[str, tuple[float, float, float]] = {
    # room type: (shortest side, longest side, chance of an L shape)
    "bedroom": (3.2, 6.0, 0.25),
    "living_room": (4.0, 8.0, 0.45),
    "office": (3.5, 8.0, 0.35),
    "kitchen": (3.5, 6.0, 0.3),
    "bathroom": (3.0, 4.2, 0.0),
}


@dataclass(frozen=True)
class Wall:
    a: np.ndarray
    b: np.ndarray

    @property
    def length(self) -> float:
        return float(np.linalg.norm(self.b - self.a))

    @property
    def direction(self) -> np.ndarray:
        return (self.b - self.a) / self.length

    @property
    def normal(self) -> np.ndarray:
        """Inward normal (the room is on the left of a counter-clockwise wall)."""
        d = self.direction
        return np.array([-d[1], d[0]])

    def point(self, t: float, offset: float = 0.0) -> np.ndarray:
        return self.a + self.direction * t + self.normal * offset


@dataclass(frozen=True)
class Opening:
    wall: int
    t0: float
    t1: float
    z0: float
    z1: float
    kind: str  # "door" or "window"


@dataclass
class RoomLayout:
    kind: str
    rects: list[tuple[float, float, float, float]]
    height: float
    walls: list[Wall]
    openings: list[Opening] = field(default_factory=list)

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        r = np.array(self.rects)
        lo = np.array([r[:, 0].min(), r[:, 1].min(), 0.0])
        hi = np.array([r[:, 2].max(), r[:, 3].max(), self.height])
        return lo, hi

    def inside(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        ok = np.zeros(np.broadcast(x, y).shape, bool)
        for x0, y0, x1, y1 in self.rects:
            ok |= (x >= x0) & (x <= x1) & (y >= y0) & (y <= y1)
        return ok

    def to_dict(self) -> dict:
        return {
            "kind": self.kind,
            "rects": [list(map(float, r)) for r in self.rects],
            "height": self.height,
            "openings": [o.__dict__ for o in self.openings],
        }


def make_layout(kind: str, rng: np.random.Generator) -> RoomLayout:
    """A room plan of type ``kind`` with its doors and windows."""
    short, long, p_l = SIZE_RANGE[kind]
    W, D = rng.uniform(short, long), rng.uniform(short, long)
    H = float(rng.uniform(2.5, 3.0))
    if rng.random() < p_l and min(W, D) >= 5.0:
        cw, cd = W * rng.uniform(0.35, 0.5), D * rng.uniform(0.35, 0.5)
        pts = [(0, 0), (W, 0), (W, D - cd), (W - cw, D - cd), (W - cw, D), (0, D)]
        rects = [(0, 0, W, D - cd), (0, D - cd, W - cw, D)]
    else:
        pts = [(0, 0), (W, 0), (W, D), (0, D)]
        rects = [(0, 0, W, D)]
    mirror_x, mirror_y = rng.random() < 0.5, rng.random() < 0.5
    if mirror_x:
        pts = [(W - x, y) for x, y in pts]
        rects = [(W - x1, y0, W - x0, y1) for x0, y0, x1, y1 in rects]
    if mirror_y:
        pts = [(x, D - y) for x, y in pts]
        rects = [(x0, D - y1, x1, D - y0) for x0, y0, x1, y1 in rects]
    if mirror_x != mirror_y:
        pts = pts[::-1]  # keep the outline counter-clockwise
    corners = [np.array(p, dtype=np.float64) for p in pts]
    walls = [Wall(corners[i], corners[(i + 1) % len(corners)]) for i in range(len(corners))]
    layout = RoomLayout(kind, [tuple(map(float, r)) for r in rects], H, walls)
    _add_openings(layout, rng)
    return layout


def _free_span(
    layout: RoomLayout, wall: int, width: float, rng: np.random.Generator, margin: float = 0.35
) -> float | None:
    """Start of a random span of ``width`` on ``wall`` clear of other openings, or None."""
    length = layout.walls[wall].length
    for _ in range(20):
        if length - 2 * margin < width:
            return None
        t0 = float(rng.uniform(margin, length - margin - width))
        if all(
            o.wall != wall or t0 + width + margin <= o.t0 or t0 >= o.t1 + margin
            for o in layout.openings
        ):
            return t0
    return None


def _add_openings(layout: RoomLayout, rng: np.random.Generator) -> None:
    n_walls = len(layout.walls)
    n_doors = 2 if layout.kind in ("living_room", "office") and rng.random() < 0.3 else 1
    for _ in range(n_doors):
        w = float(rng.uniform(0.8, 0.95))
        for wall in rng.permutation(n_walls):
            t0 = _free_span(layout, int(wall), w, rng, margin=0.25)
            if t0 is not None:
                h = float(rng.uniform(2.0, 2.1))
                layout.openings.append(Opening(int(wall), t0, t0 + w, 0.0, h, "door"))
                break
    n_windows = int(rng.integers(0, 2)) if layout.kind == "bathroom" else int(rng.integers(1, 4))
    for _ in range(n_windows):
        for wall in rng.permutation(n_walls):
            length = layout.walls[int(wall)].length
            if length < 1.6:
                continue
            w = float(rng.uniform(0.8, min(2.0, length - 0.8)))
            t0 = _free_span(layout, int(wall), w, rng)
            if t0 is not None:
                sill = float(
                    rng.uniform(1.2, 1.4) if layout.kind == "bathroom" else rng.uniform(0.75, 1.0)
                )
                top = float(min(rng.uniform(2.0, 2.25), layout.height - 0.2))
                layout.openings.append(Opening(int(wall), t0, t0 + w, sill, top, "window"))
                break


def _wall_rect(wall: Wall, t0: float, t1: float, z0: float, z1: float) -> Triangles:
    """The inward-facing piece of a wall between t0..t1 along it and z0..z1, UVs continuous."""
    d3 = np.array([*wall.direction, 0.0])
    origin = np.array([*wall.point(t1), z0])
    return quad(origin, -d3 * (t1 - t0), (0, 0, z1 - z0), uv0=(-t1, z0))


def build_shell(layout: RoomLayout, mats: MaterialLibrary, rng: np.random.Generator) -> list[Part]:
    """Floor, ceiling, walls (with baseboards), doors and windows of a room as labelled parts."""
    parts: list[Part] = []
    H = layout.height
    floor, ceiling, wall_mat = mats.shared("floor"), mats.shared("ceiling"), mats.shared("wall")
    for x0, y0, x1, y1 in layout.rects:
        parts.append(
            Part(quad((x0, y0, 0), (x1 - x0, 0, 0), (0, y1 - y0, 0), (x0, y0)), floor, "floor")
        )
        parts.append(
            Part(quad((x0, y0, H), (0, y1 - y0, 0), (x1 - x0, 0, 0), (y0, x0)), ceiling, "ceiling")
        )
    base_mat = mats.shared("frame") if rng.random() < 0.6 else mats.shared("wood")
    for i, wall in enumerate(layout.walls):
        holes = sorted((o for o in layout.openings if o.wall == i), key=lambda o: o.t0)
        t = 0.0
        for o in holes:
            if o.t0 > t:
                parts.append(Part(_wall_rect(wall, t, o.t0, 0, H), wall_mat, "wall"))
                parts.append(Part(_baseboard(wall, t, o.t0), base_mat, "wall"))
            if o.kind == "window":
                parts.append(Part(_wall_rect(wall, o.t0, o.t1, 0, o.z0), wall_mat, "wall"))
                parts.append(Part(_baseboard(wall, o.t0, o.t1), base_mat, "wall"))
                parts.append(Part(_wall_rect(wall, o.t0, o.t1, o.z1, H), wall_mat, "wall"))
                parts += _window(wall, o, mats, rng, wall_mat)
            else:
                parts.append(Part(_wall_rect(wall, o.t0, o.t1, o.z1, H), wall_mat, "wall"))
                parts += _door(wall, o, mats)
            t = o.t1
        if t < wall.length:
            parts.append(Part(_wall_rect(wall, t, wall.length, 0, H), wall_mat, "wall"))
            parts.append(Part(_baseboard(wall, t, wall.length), base_mat, "wall"))
    return parts


def _on_wall(wall: Wall, tris: Triangles, t: float, offset: float = 0.0) -> Triangles:
    """Place object-frame geometry (back at +y, x along the wall) against ``wall`` at ``t``."""
    n = wall.normal
    yaw = float(np.arctan2(n[0], -n[1]))  # object +y -> -normal (towards the wall)
    p = wall.point(t, offset)
    return tris.transformed(transform(yaw, (p[0], p[1], 0.0)))


def _baseboard(wall: Wall, t0: float, t1: float) -> Triangles:
    return _on_wall(wall, bx(t1 - t0, 0.015, 0.08, 0, -0.0075), (t0 + t1) / 2)


def _door(wall: Wall, o: Opening, mats: MaterialLibrary) -> list[Part]:
    w, h = o.t1 - o.t0, o.z1
    leaf = mats.shared("wood", 1) if mats.rng.random() < 0.5 else mats.shared("frame")
    frame, metal = mats.shared("frame"), mats.shared("metal")
    tc = (o.t0 + o.t1) / 2
    side = 1 if mats.rng.random() < 0.5 else -1
    pieces = [
        (bx(w, 0.04, h - 0.01, 0, -0.02, 0.0), leaf),
        (bx(0.07, 0.025, h + 0.07, -w / 2 - 0.035, -0.0125, 0.0), frame),
        (bx(0.07, 0.025, h + 0.07, w / 2 + 0.035, -0.0125, 0.0), frame),
        (bx(w + 0.14, 0.025, 0.07, 0, -0.0125, h), frame),
        (bx(0.025, 0.06, 0.12, side * (w / 2 - 0.08), -0.07, 0.95), metal),
    ]
    return [Part(_on_wall(wall, tris, tc), m, "door") for tris, m in pieces]


def _window(
    wall: Wall, o: Opening, mats: MaterialLibrary, rng: np.random.Generator, wall_mat: int
) -> list[Part]:
    """Reveals (wall), the view through the glass (emissive, lets the sun in), frame and sill."""
    style = mats.style
    w, h, T = o.t1 - o.t0, o.z1 - o.z0, WALL_THICKNESS
    tc = (o.t0 + o.t1) / 2
    parts: list[Part] = []
    reveals = [
        bx(0.001, T, h, -w / 2, T / 2, o.z0),
        bx(0.001, T, h, w / 2, T / 2, o.z0),
        bx(w, T, 0.001, 0, T / 2, o.z1),
    ]
    parts += [Part(_on_wall(wall, r, tc), wall_mat, "wall") for r in reveals]
    sky = np.asarray(style.window_color, np.float32)
    view = mats.special("sky", sky, sky * 0.6, emissive=style.window_brightness, shadow=False)
    mats.rows[view][1, 0] = h  # one texture tile spans the window height: skyline at the bottom
    pane = quad((w / 2, T, o.z0), (-w, 0, 0), (0, 0, h))
    parts.append(Part(_on_wall(wall, pane, tc), view, "window"))
    frame = mats.shared("frame")
    f = 0.05
    bars = [
        bx(f, 0.06, h, -w / 2 + f / 2, T * 0.5, o.z0),
        bx(f, 0.06, h, w / 2 - f / 2, T * 0.5, o.z0),
        bx(w, 0.06, f, 0, T * 0.5, o.z1 - f),
        bx(w, 0.06, f, 0, T * 0.5, o.z0),
        bx(0.035, 0.05, h, 0, T * 0.5, o.z0),
    ]
    if rng.random() < 0.5:
        bars.append(bx(w, 0.05, 0.035, 0, T * 0.5, o.z0 + h * 0.62))
    parts += [Part(_on_wall(wall, b, tc), frame, "window") for b in bars]
    sill = bx(w + 0.1, T + 0.06, 0.03, 0, T / 2 - 0.03, o.z0 - 0.03)
    parts.append(Part(_on_wall(wall, sill, tc), mats.shared("stone"), "window"))
    return parts


def ceiling_lamps(
    layout: RoomLayout, count: int, mats: MaterialLibrary, rng: np.random.Generator
) -> tuple[list[Part], np.ndarray]:
    """Lamp fixtures on the ceiling (lamp, emissive) spread over the room; light positions."""
    lo, hi = layout.bounds
    xs, ys = np.meshgrid(
        np.arange(lo[0] + 0.8, hi[0] - 0.8, 0.25), np.arange(lo[1] + 0.8, hi[1] - 0.8, 0.25)
    )
    cand = np.stack([xs.ravel(), ys.ravel()], 1)
    cand = cand[layout.inside(cand[:, 0], cand[:, 1])]
    if len(cand) == 0:
        cand = np.array([(lo[:2] + hi[:2]) / 2])
    chosen = [
        cand[int(np.argmin(np.linalg.norm(cand - cand.mean(0), axis=1)))]
        if count == 1
        else cand[int(rng.integers(len(cand)))]
    ]
    while len(chosen) < count:  # farthest point sampling spreads the lamps
        d = np.min([np.linalg.norm(cand - c, axis=1) for c in chosen], axis=0)
        chosen.append(cand[int(np.argmax(d))])
    H = layout.height
    glow = mats.tinted((1.0, 0.98, 0.95), emissive=3.0, shadow=False)
    rim = mats.tinted((0.9, 0.9, 0.9), 0.3, shadow=False)
    parts, lights = [], []
    for c in chosen:
        r = float(rng.uniform(0.15, 0.25))
        drop = float(rng.uniform(0.04, 0.5)) if rng.random() < 0.4 else 0.0
        tz = H - 0.06 - drop
        parts.append(
            Part(
                frustum(r, r * 0.8, 0.06).transformed(transform(0, (c[0], c[1], tz))), glow, "lamp"
            )
        )
        if drop > 0:
            stem = frustum(0.01, 0.01, drop).transformed(transform(0, (c[0], c[1], H - drop)))
            parts.append(Part(stem, rim, "lamp"))
        lights.append((c[0], c[1], tz - 0.15))
    return parts, np.array(lights)

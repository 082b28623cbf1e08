"""Furnishing a room: what goes where, without intersections, per room type.

Every object is checked as an axis-aligned 3-D box (exact for yaw in 90-degree steps, which all
wall furniture uses) against the room outline, the boxes of everything placed before, and
keep-out boxes in front of doors and windows. Furniture that belongs against a wall stands with
its back to one; tables stand free with chairs around them; lamps, televisions, books and props
stand on top surfaces; pictures, shelves, whiteboards and mirrors hang on free wall spans.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mapsam.data.synthetic import furniture as F
from mapsam.data.synthetic.furniture import Kit, Model
from mapsam.data.synthetic.mesh import transform, wavy_sheet
from mapsam.data.synthetic.room import RoomLayout

TOUCH = 2e-3
"""Boxes closer than this count as touching, not intersecting."""


@dataclass
class Placed:
    model: Model
    T: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    wall: int | None = None
    tops: list[tuple] = field(default_factory=list)  # world (x0, y0, x1, y1, z, max_h)
    taken: list[list[tuple]] = field(default_factory=list)  # per top: occupied 2-D rects


def model_bounds(model: Model, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    pts = np.concatenate([p.tris.corners.reshape(-1, 3) for p in model.parts])
    pts = pts @ T[:3, :3].T + T[:3, 3]
    return pts.min(0), pts.max(0)


def _world_tops(model: Model, T: np.ndarray) -> list[tuple]:
    out = []
    for x0, y0, x1, y1, z, max_h in model.tops:
        c = np.array([[x0, y0, 0], [x1, y1, 0]]) @ T[:3, :3].T + T[:3, 3]
        lo, hi = c.min(0), c.max(0)
        out.append((lo[0], lo[1], hi[0], hi[1], z + T[2, 3], max_h))
    return out


class Placer:
    """Keeps what is placed and answers where a new object can go."""

    def __init__(self, layout: RoomLayout, kit: Kit) -> None:
        self.layout = layout
        self.kit = kit
        self.rng = kit.rng
        self.placed: list[Placed] = []
        self.keepout: list[tuple[np.ndarray, np.ndarray, str]] = []
        for o in layout.openings:
            wall = layout.walls[o.wall]
            depth, z0, z1 = (
                (0.9, 0.0, o.z1 + 0.05) if o.kind == "door" else (0.3, o.z0 - 0.03, o.z1)
            )
            pad = 0.1 if o.kind == "door" else 0.05
            corners = np.array(
                [wall.point(o.t0 - pad), wall.point(o.t1 + pad), wall.point(o.t0 - pad, depth)]
            )
            lo = np.array([*corners.min(0), z0])
            hi = np.array([*corners.max(0), z1])
            self.keepout.append((lo, hi, o.kind))

    # -- checks -------------------------------------------------------------------------------
    def fits(
        self,
        lo: np.ndarray,
        hi: np.ndarray,
        ignore: tuple = (),
        windows_ok: bool = False,
        clearance: float = 0.0,
    ) -> bool:
        xs, ys = [lo[0] - clearance, hi[0] + clearance], [lo[1] - clearance, hi[1] + clearance]
        cx, cy = np.meshgrid([*xs, (lo[0] + hi[0]) / 2], [*ys, (lo[1] + hi[1]) / 2])
        if not self.layout.inside(cx, cy).all() or hi[2] > self.layout.height - 0.02:
            return False
        g = np.array([clearance, clearance, 0.0])
        for other in self.placed:
            if other in ignore:
                continue
            if np.all(lo - g < other.hi - TOUCH) and np.all(other.lo + TOUCH < hi + g):
                return False
        for klo, khi, kind in self.keepout:
            if windows_ok and kind == "window":
                continue
            if np.all(lo < khi) and np.all(klo < hi):
                return False
        return True

    def add(self, model: Model, T: np.ndarray, wall: int | None = None) -> Placed:
        lo, hi = model_bounds(model, T)
        tops = _world_tops(model, T)
        p = Placed(model, T, lo, hi, wall, tops, [[] for _ in tops])
        self.placed.append(p)
        return p

    # -- strategies ---------------------------------------------------------------------------
    def wall_transform(
        self, wall: int, t: float, depth: float, z: float = 0.0, gap: float = 0.01
    ) -> np.ndarray:
        w = self.layout.walls[wall]
        n = w.normal
        p = w.point(t, depth / 2 + gap)
        return transform(float(np.arctan2(n[0], -n[1])), (p[0], p[1], z))

    def against_wall(
        self,
        model: Model,
        tries: int = 40,
        wall: int | None = None,
        t: float | None = None,
        z: float = 0.0,
        windows_ok: bool = False,
        ignore: tuple = (),
    ) -> Placed | None:
        w, d, _ = model.size
        walls = self.layout.walls
        for _ in range(tries):
            i = int(self.rng.integers(len(walls))) if wall is None else wall
            length = walls[i].length
            if length < w + 0.1:
                continue
            ti = (
                t if t is not None else float(self.rng.uniform(w / 2 + 0.05, length - w / 2 - 0.05))
            )
            gap = 0.0 if z > 0 else 0.01
            T = self.wall_transform(i, ti, d, z, gap)
            lo, hi = model_bounds(model, T)
            if self.fits(lo, hi, ignore, windows_ok):
                return self.add(model, T, i)
            if t is not None:
                return None
        return None

    def free(
        self, model: Model, clearance: float, tries: int = 60, any_yaw: bool = False
    ) -> Placed | None:
        lo_r, hi_r = self.layout.bounds
        for _ in range(tries):
            x, y = (float(self.rng.uniform(lo_r[i] + 0.5, hi_r[i] - 0.5)) for i in range(2))
            yaw = (
                float(self.rng.uniform(0, 2 * np.pi))
                if any_yaw
                else int(self.rng.integers(4)) * np.pi / 2
            )
            T = transform(yaw, (x, y, 0.0))
            lo, hi = model_bounds(model, T)
            if self.fits(lo, hi, clearance=clearance):
                return self.add(model, T)
        return None

    def on_top(
        self, model: Model, parents: list[Placed] | None = None, tries: int = 25
    ) -> Placed | None:
        """Stand ``model`` on a free spot of a top surface (tables, shelves, cabinets)."""
        w, d, h = model.size
        spots = [
            (p, k)
            for p in (parents if parents is not None else self.placed)
            for k, top in enumerate(p.tops)
            if top[2] - top[0] > w + 0.02 and top[3] - top[1] > d + 0.02 and top[5] >= h
        ]
        for _ in range(tries if spots else 0):
            p, k = spots[int(self.rng.integers(len(spots)))]
            x0, y0, x1, y1, z, _ = p.tops[k]
            yaw = float(self.rng.uniform(-0.3, 0.3)) + (np.pi / 2 if self.rng.random() < 0.3 else 0)
            T = transform(yaw, (0.0, 0.0, z))
            lo, hi = model_bounds(model, T)
            half = (hi - lo)[:2] / 2
            if x1 - x0 < 2 * half[0] or y1 - y0 < 2 * half[1]:
                continue
            cx = float(self.rng.uniform(x0 + half[0], x1 - half[0]))
            cy = float(self.rng.uniform(y0 + half[1], y1 - half[1]))
            rect = (cx - half[0], cy - half[1], cx + half[0], cy + half[1])
            if any(
                r[0] < rect[2] and rect[0] < r[2] and r[1] < rect[3] and rect[1] < r[3]
                for r in p.taken[k]
            ):
                continue
            T = transform(yaw, (cx, cy, z))
            lo, hi = model_bounds(model, T)
            if self.fits(lo, hi, ignore=(p,), windows_ok=True):
                p.taken[k].append(rect)
                return self.add(model, T)
        return None

    def on_wall(
        self,
        model: Model,
        z_range: tuple[float, float],
        tries: int = 40,
        wall: int | None = None,
        t: float | None = None,
    ) -> Placed | None:
        """Hang ``model`` on a wall span free of openings and furniture."""
        z_lo, z_hi = z_range
        if z_hi < z_lo:
            return None
        for _ in range(tries):
            z = float(self.rng.uniform(z_lo, z_hi))
            p = self.against_wall(model, tries=1, wall=wall, t=t, z=z)
            if p is not None:
                return p
        return None


# -- room programs ------------------------------------------------------------------------------
def _table_with_chairs(pl: Placer, n_max: int) -> None:
    k = pl.kit
    table = pl.free(F.table(k), clearance=0.75)
    if table is None:
        return
    (x0, y0), (x1, y1) = table.lo[:2], table.hi[:2]
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    seats = [(cx, y0), (cx, y1), (x0, cy), (x1, cy)]
    if x1 - x0 > 1.2:
        seats += [(cx - (x1 - x0) / 4, y0), (cx + (x1 - x0) / 4, y1)]
    for sx, sy in seats[: max(1, n_max)]:
        chair = F.chair(k)
        d = chair.size[1]
        # the chair's back (+y) points away from the table, so it faces the table
        outward = np.array([sx - cx, sy - cy])
        outward /= np.linalg.norm(outward) + 1e-9
        pos = np.array([sx, sy]) + outward * (d / 2 + 0.05)
        yaw_c = float(np.arctan2(-outward[0], outward[1]))
        T = transform(yaw_c, (pos[0], pos[1], 0.0))
        lo, hi = model_bounds(chair, T)
        if pl.fits(lo, hi):
            pl.add(chair, T)


def _in_front(
    pl: Placer, host: Placed, model: Model, distance: float, yaw_flip: bool
) -> Placed | None:
    """Put ``model`` in front of ``host`` (along host's -y), facing it or turned the same way."""
    R = host.T[:3, :3]
    front = -R[:2, 1]
    hc = (host.lo[:2] + host.hi[:2]) / 2
    host_half = abs(front @ ((host.hi[:2] - host.lo[:2]) / 2))
    pos = hc + front * (host_half + distance + model.size[1] / 2)
    yaw = float(np.arctan2(R[1, 0], R[0, 0])) + (np.pi if yaw_flip else 0.0)
    T = transform(yaw, (pos[0], pos[1], 0.0))
    lo, hi = model_bounds(model, T)
    return pl.add(model, T) if pl.fits(lo, hi) else None


def _beside(pl: Placer, host: Placed) -> list[Placed]:
    """Nightstands left and right of a bed, against the same wall."""
    wall = pl.layout.walls[host.wall]
    centre = (host.lo[:2] + host.hi[:2]) / 2
    t_host = float((centre - wall.a) @ wall.direction)
    half = abs(wall.direction @ ((host.hi[:2] - host.lo[:2]) / 2))
    out = []
    for side in (-1, 1):
        m = F.nightstand(pl.kit) if side == -1 or not out else out[0].model
        t = t_host + side * (half + 0.05 + m.size[0] / 2)
        p = pl.against_wall(m, wall=host.wall, t=t)
        if p is not None:
            out.append(p)
    return out


def _desk_with_chair(pl: Placer) -> None:
    desk = pl.against_wall(F.desk(pl.kit))
    if desk is not None:
        _in_front(pl, desk, F.chair(pl.kit), 0.05, yaw_flip=True)
        for _ in range(int(pl.rng.integers(0, 2))):
            pl.on_top(F.television(pl.kit), [desk])


def _curtains(pl: Placer, chance: float) -> None:
    k, H = pl.kit, pl.layout.height
    for o in pl.layout.openings:
        if o.kind != "window" or pl.rng.random() >= chance:
            continue
        top = min(H - 0.06, o.z1 + 0.15)
        if pl.rng.random() < 0.3:  # blinds inside the opening instead of curtains
            _blinds(pl, o)
            continue
        bottom = 0.02 if pl.rng.random() < 0.7 else max(0.3, o.z0 - 0.2)
        mat = k.mats.shared("fabric", 2 + int(pl.rng.integers(2)))
        rod = k.metal()
        for side in (-1, 1):
            pw = float(pl.rng.uniform(0.25, 0.45))
            m = Model("curtain", (pw, 0.16, top - bottom + 0.03))
            sheet = wavy_sheet(pw, top - bottom, 0.03, float(pl.rng.uniform(0.1, 0.16)))
            m.add(sheet.transformed(transform(0, (-pw / 2, 0.0, bottom))), mat)
            m.add(F.bx(pw + 0.05, 0.02, 0.02, 0, 0, top + 0.005), rod)
            t = o.t0 + 0.1 - pw / 2 if side == -1 else o.t1 - 0.1 + pw / 2
            pl.against_wall(m, wall=o.wall, t=t, windows_ok=True)


def _blinds(pl: Placer, o) -> None:
    w = o.t1 - o.t0 - 0.1
    drop = (o.z1 - o.z0) * float(pl.rng.uniform(0.3, 0.7))
    m = Model("blinds", (w, 0.05, drop))
    mat = pl.kit.mats.tinted(
        pl.kit.mats.jitter(pl.kit.rng.choice(np.asarray(pl.kit.mats.style.frame_colors)))
    )
    n = max(3, int(drop / 0.05))
    for i in range(n):
        m.add(F.bx(w, 0.04, 0.006, 0, 0, drop - (i + 1) * drop / n), mat)
    m.add(F.bx(w, 0.05, 0.03, 0, 0, drop - 0.03), mat)
    wall = pl.layout.walls[o.wall]
    n2 = wall.normal
    p = wall.point((o.t0 + o.t1) / 2, -0.1)  # inside the reveal, in front of the glass
    T = transform(float(np.arctan2(n2[0], -n2[1])), (p[0], p[1], o.z1 - drop - 0.01))
    pl.add(m, T)


def _wall_art(pl: Placer, n: int) -> None:
    for _ in range(n):
        pic = F.picture(pl.kit)
        pl.on_wall(pic, (1.1, min(1.9, pl.layout.height - 0.2) - pic.size[2]))


def _clutter(pl: Placer, n: int) -> None:
    k = pl.kit
    for _ in range(n):
        r = pl.rng.random()
        if r < 0.25:
            m = F.box_prop(k)
            if pl.against_wall(m, tries=15) is None:
                pl.free(m, 0.3, tries=15, any_yaw=True)
        elif r < 0.45:
            pl.on_top(F.box_prop(k, size=k.uniform(0.12, 0.3)))
        elif r < 0.65:
            m = F.Model("books", (0.25, 0.2, 0.15))
            z = 0.0
            for _ in range(int(pl.rng.integers(1, 5))):
                t = k.uniform(0.02, 0.05)
                m.add(F.bx(k.uniform(0.16, 0.25), k.uniform(0.12, 0.2), t, z0=z), k.mats.accent())
                z += t
            m.size = (0.25, 0.2, z)
            pl.on_top(m)
        else:
            prop = F.small_prop(k)
            if pl.on_top(prop) is None and prop.size[2] > 0.4:
                pl.against_wall(prop, tries=10)


def _lamp_on(pl: Placer, host: Placed | None) -> None:
    if host is not None:
        pl.on_top(F.lamp(pl.kit, table_lamp=True), [host])


def furnish(layout: RoomLayout, kit: Kit, style) -> Placer:
    """Place furniture and objects for ``layout.kind``; returns the placer with everything."""
    pl = Placer(layout, kit)
    rng, k = kit.rng, kit
    area = float(sum((x1 - x0) * (y1 - y0) for x0, y0, x1, y1 in layout.rects))
    big = area > 20
    _curtains(pl, 0.2 if layout.kind == "bathroom" else 0.7)
    if layout.kind == "bedroom":
        bed = pl.against_wall(F.bed(k))
        if bed is not None:
            for ns in _beside(pl, bed):
                _lamp_on(pl, ns)
        pl.against_wall(F.cabinet(k, tall=True))
        if rng.random() < 0.7:
            dresser = pl.against_wall(F.dresser(k))
            if dresser is not None and rng.random() < 0.4:
                pl.on_top(F.television(k), [dresser])
        if rng.random() < 0.6:
            _desk_with_chair(pl)
        if rng.random() < 0.4:
            pl.against_wall(F.bookshelf(k))
    elif layout.kind == "living_room":
        sofa = pl.against_wall(F.sofa(k))
        if sofa is not None:
            _in_front(pl, sofa, F.table(k, height=k.uniform(0.38, 0.46)), 0.45, yaw_flip=False)
        tv_stand = pl.against_wall(F.cabinet(k, tall=False))
        if tv_stand is not None:
            pl.on_top(F.television(k), [tv_stand])
        elif rng.random() < 0.5:
            pl.on_wall(F.television(k, on_wall=True), (1.0, 1.4))
        for _ in range(int(rng.integers(1, 3))):
            pl.against_wall(F.bookshelf(k))
        for _ in range(int(rng.integers(1, 3))):
            if rng.random() < 0.5:
                pl.free(F.chair(k), 0.5)
            else:
                pl.against_wall(F.chair(k))
        if rng.random() < 0.5:
            pl.free(F.ottoman(k), 0.5)
        if rng.random() < 0.6:
            pl.against_wall(F.lamp(k, table_lamp=False))
        if big and rng.random() < 0.5:
            _table_with_chairs(pl, 4)
    elif layout.kind == "office":
        for _ in range(int(rng.integers(1, 4 if big else 3))):
            _desk_with_chair(pl)
        for _ in range(int(rng.integers(1, 3))):
            pl.against_wall(F.bookshelf(k))
        for _ in range(int(rng.integers(1, 3))):
            pl.against_wall(F.cabinet(k))
        pl.on_wall(F.whiteboard(k), (0.8, 1.1))
        if big and rng.random() < 0.6:
            _table_with_chairs(pl, 6)
    elif layout.kind == "kitchen":
        walls = sorted(range(len(layout.walls)), key=lambda i: -layout.walls[i].length)
        for j, i in enumerate(walls[:2]):
            length = min(layout.walls[i].length - 0.3, float(rng.uniform(1.8, 3.6)))
            if length > 1.2:
                pl.against_wall(F.counter(k, length, with_sink=j == 0), wall=i)
        pl.against_wall(F.refrigerator(k))
        pl.against_wall(F.cabinet(k, tall=True))
        _table_with_chairs(pl, 4)
    else:  # bathroom
        pl.against_wall(F.toilet(k))
        sink = pl.against_wall(F.vanity_sink(k))
        if sink is not None:
            wall = layout.walls[sink.wall]
            centre = (sink.lo[:2] + sink.hi[:2]) / 2
            t = float((centre - wall.a) @ wall.direction)
            pl.on_wall(F.mirror(k), (1.15, 1.3), wall=sink.wall, t=t, tries=5)
        if rng.random() < 0.7:
            pl.against_wall(F.bathtub(k))
        if rng.random() < 0.5:
            pl.against_wall(F.cabinet(k, tall=False))
    for _ in range(int(rng.integers(0, 3))):
        shelf = F.wall_shelf(k)
        pl.on_wall(shelf, (1.2, min(1.8, layout.height - 0.4) - shelf.size[2]))
    _wall_art(pl, int(rng.integers(style.wall_art[0], style.wall_art[1] + 1)))
    if layout.kind != "bathroom" and rng.random() < 0.7:
        rug = Model("floormat", (k.uniform(1.2, 2.2), k.uniform(0.8, 1.6), 0.008))
        rug.add(F.bx(*rug.size), k.mats.shared("rug"))
        pl.free(rug, 0.1)
    _clutter(pl, int(rng.integers(style.clutter[0], style.clutter[1] + 1)))
    return pl

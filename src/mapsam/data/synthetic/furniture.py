"""Multi-part furniture and objects, built in their own frame and labelled with NYU40 classes.

Object frame: x across the object, y from its front (-y) to its back (+y, the side that goes
against a wall), z up from the floor (z = 0), origin at the centre of the footprint. A model
knows its bounding size, the parts (each with a material and a NYU40 class, so books inside a
bookshelf or pillows on a bed get their own labels) and its top surfaces, where the placement
puts small objects. Shape variants (style.SHAPE_VARIANTS) change the build, which is what the
domains use to make the same class look different.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from mapsam.data.synthetic.materials import MaterialLibrary
from mapsam.data.synthetic.mesh import Triangles, box, frustum, rotation_x, sphere, transform


@dataclass
class Part:
    tris: Triangles
    material: int
    cls: str


@dataclass
class Model:
    """An object in its own frame: bounding ``size`` (w, d, h), parts and top surfaces."""

    cls: str
    size: tuple[float, float, float]
    parts: list[Part] = field(default_factory=list)
    tops: list[tuple[float, float, float, float, float, float]] = field(default_factory=list)
    """(x0, y0, x1, y1, z, max_height) rectangles where small objects may stand."""

    def add_top(self, x0: float, y0: float, x1: float, y1: float, z: float, max_h: float = 0.6):
        if x1 - x0 > 0.05 and y1 - y0 > 0.05:
            self.tops.append((x0, y0, x1, y1, z, max_h))

    def add(self, tris: Triangles, material: int, cls: str | None = None) -> None:
        self.parts.append(Part(tris, material, cls or self.cls))


@dataclass
class Kit:
    """What a builder needs: the random generator, the materials and the style's variants."""

    rng: np.random.Generator
    mats: MaterialLibrary
    variants: dict[str, tuple[str, ...]]

    def uniform(self, lo: float, hi: float) -> float:
        return float(self.rng.uniform(lo, hi))

    def variant(self, cls: str, default: str) -> str:
        options = self.variants.get(cls, (default,))
        return options[int(self.rng.integers(len(options)))]

    def wood(self) -> int:
        return self.mats.shared("wood", int(self.rng.integers(2)))

    def fabric(self) -> int:
        return self.mats.shared("fabric", int(self.rng.integers(3)))

    def metal(self) -> int:
        return self.mats.shared("metal")


def bx(sx: float, sy: float, sz: float, cx: float = 0.0, cy: float = 0.0, z0: float = 0.0):
    """A box of size (sx, sy, sz) centred at (cx, cy) in x-y, standing on height ``z0``."""
    return box((sx, sy, sz), (cx, cy, z0 + sz / 2))


def cyl(r: float, h: float, cx: float = 0.0, cy: float = 0.0, z0: float = 0.0, r_top=None, seg=12):
    return frustum(r, r if r_top is None else r_top, h, seg).transformed(transform(0, (cx, cy, z0)))


def legs(
    m: Model,
    w: float,
    d: float,
    h: float,
    t: float,
    mat: int,
    inset: float = 0.03,
    round_legs: bool = False,
) -> None:
    for sx in (-1, 1):
        for sy in (-1, 1):
            cx, cy = sx * (w / 2 - inset - t / 2), sy * (d / 2 - inset - t / 2)
            m.add(cyl(t / 2, h, cx, cy) if round_legs else bx(t, t, h, cx, cy), mat)


# -- furniture -----------------------------------------------------------------------------------
def chair(k: Kit) -> Model:
    v = k.variant("chair", "four_leg")
    w, d, seat = k.uniform(0.42, 0.5), k.uniform(0.42, 0.5), k.uniform(0.43, 0.47)
    back = seat + k.uniform(0.38, 0.48)
    m = Model("chair", (w, d, back))
    wood, fab, metal = k.wood(), k.fabric(), k.metal()
    if v in ("four_leg", "slat_back"):
        legs(m, w, d, seat - 0.04, 0.04, wood, inset=0.01)
        m.add(bx(w, d, 0.04, z0=seat - 0.04), fab if v == "four_leg" else wood)
        if v == "four_leg":
            m.add(bx(w, 0.04, back - seat, 0, d / 2 - 0.02, seat), wood)
        else:
            for sx in (-1, 1):
                m.add(bx(0.035, 0.035, back - seat, sx * (w / 2 - 0.03), d / 2 - 0.02, seat), wood)
            for i in range(3):
                m.add(bx(w - 0.06, 0.02, 0.05, 0, d / 2 - 0.02, seat + 0.12 + i * 0.1), wood)
    elif v == "pedestal":
        for i in range(5):
            a = 2 * np.pi * i / 5
            arm = bx(0.3, 0.04, 0.04, 0.15, 0, 0.03).transformed(transform(a))
            m.add(arm, metal)
        m.add(cyl(0.03, seat - 0.1, z0=0.05), metal)
        m.add(bx(w, d, 0.08, z0=seat - 0.08), fab)
        m.add(bx(0.05, 0.03, 0.2, 0, d / 2 - 0.03, seat), metal)
        m.add(bx(w * 0.95, 0.06, back - seat - 0.15, 0, d / 2 - 0.03, seat + 0.15), fab)
    elif v == "cantilever":
        t = 0.025
        for sx in (-1, 1):
            x = sx * (w / 2 - t)
            m.add(bx(t, d, t, x, 0, 0), metal)
            m.add(bx(t, t, seat, x, -d / 2 + t, 0), metal)
            m.add(bx(t, t, back - seat, x, d / 2 - t, seat), metal)
        m.add(bx(w, d, 0.03, z0=seat - 0.03), fab)
        m.add(bx(w, 0.03, 0.22, 0, d / 2 - t, back - 0.24), fab)
    else:  # stool: round seat on three legs and a foot ring
        r = min(w, d) / 2
        m.size = (2 * r, 2 * r, seat)
        for i in range(3):
            a = 2 * np.pi * i / 3
            m.add(cyl(0.018, seat - 0.04, 0.7 * r * np.cos(a), 0.7 * r * np.sin(a)), metal)
        m.add(cyl(r, 0.05, z0=seat - 0.05, seg=16), wood)
        for i in range(3):
            a = 2 * np.pi * i / 3 + np.pi / 3
            ring = bx(0.02, 1.2 * r, 0.02, z0=0.22).transformed(transform(a))
            m.add(ring, metal)
    return m


def table(k: Kit, height: float | None = None) -> Model:
    v = k.variant("table", "four_leg")
    h = height or k.uniform(0.72, 0.76)
    w, d = k.uniform(0.9, 1.6), k.uniform(0.7, 0.95)
    wood, metal = k.wood(), k.metal()
    if v == "pedestal_round":
        w = d = k.uniform(0.8, 1.1)
    m = Model("table", (w, d, h))
    top = 0.035
    if v == "four_leg":
        legs(m, w, d, h - top, 0.05, wood)
        for sy in (-1, 1):
            m.add(bx(w - 0.1, 0.02, 0.08, 0, sy * (d / 2 - 0.05), h - top - 0.08), wood)
        m.add(bx(w, d, top, z0=h - top), wood)
    elif v == "pedestal_round":
        m.add(cyl(0.25, 0.04, seg=20), metal)
        m.add(cyl(0.05, h - top - 0.04, z0=0.04), metal)
        m.add(cyl(w / 2, top, z0=h - top, seg=28), wood)
    elif v == "trestle":
        for sx in (-1, 1):
            x = sx * (w / 2 - 0.15)
            m.add(bx(0.06, d - 0.1, 0.06, x, 0, 0), wood)
            m.add(bx(0.06, 0.08, h - top - 0.06, x, 0, 0.06), wood)
        m.add(bx(w - 0.3, 0.05, 0.05, 0, 0, h * 0.35), wood)
        m.add(bx(w, d, top + 0.01, z0=h - top - 0.01), wood)
    else:  # glass top on a thin metal frame
        legs(m, w, d, h - 0.02, 0.03, metal, inset=0.02)
        for sy in (-1, 1):
            m.add(bx(w - 0.04, 0.03, 0.03, 0, sy * (d / 2 - 0.035), h - 0.05), metal)
        glass = k.mats.tinted((0.55, 0.70, 0.72), specular=0.9)
        m.add(bx(w, d, 0.015, z0=h - 0.015), glass)
    m.add_top(-w / 2 + 0.05, -d / 2 + 0.05, w / 2 - 0.05, d / 2 - 0.05, h)
    return m


def desk(k: Kit) -> Model:
    v = k.variant("desk", "panel")
    w, d, h = k.uniform(1.1, 1.6), k.uniform(0.6, 0.75), k.uniform(0.72, 0.76)
    m = Model("desk", (w, d, h))
    wood, metal = k.wood(), k.metal()
    top = 0.03
    if v == "panel":
        for sx in (-1, 1):
            m.add(bx(0.03, d, h - top, sx * (w / 2 - 0.015)), wood)
        m.add(bx(w - 0.06, 0.02, 0.4, 0, d / 2 - 0.05, h - top - 0.4), wood)
    elif v == "legs":
        legs(m, w, d, h - top, 0.035, metal, inset=0.03, round_legs=True)
    else:  # drawer pedestal on one side, a panel on the other
        pw = 0.4
        m.add(bx(pw, d - 0.04, h - top, w / 2 - pw / 2), wood)
        for i in range(3):
            m.add(bx(pw - 0.04, 0.02, 0.2, w / 2 - pw / 2, -d / 2 + 0.01, 0.06 + i * 0.22), wood)
            m.add(bx(0.1, 0.02, 0.015, w / 2 - pw / 2, -d / 2 - 0.01, 0.2 + i * 0.22), metal)
        m.add(bx(0.03, d - 0.04, h - top, -w / 2 + 0.015), wood)
    m.add(bx(w, d, top, z0=h - top), wood)
    m.add_top(-w / 2 + 0.05, -d / 2 + 0.1, w / 2 - 0.05, d / 2 - 0.05, h)
    return m


def sofa(k: Kit) -> Model:
    v = k.variant("sofa", "boxy")
    w, d, h = k.uniform(1.6, 2.3), k.uniform(0.85, 0.95), k.uniform(0.78, 0.88)
    m = Model("sofa", (w, d, h))
    fab, fab2, metal = k.fabric(), k.fabric(), k.metal()
    arm = 0.2 if v != "low_legged" else 0.1
    base_z = 0.0 if v != "low_legged" else 0.16
    seat_h = 0.42
    m.add(bx(w, d, seat_h - 0.12 - base_z, z0=base_z), fab)
    if v == "low_legged":
        legs(m, w, d, base_z, 0.04, metal, inset=0.08)
    n = 3 if w > 1.9 else 2
    cw = (w - 2 * arm) / n
    for i in range(n):
        cx = -w / 2 + arm + cw * (i + 0.5)
        m.add(bx(cw - 0.01, d - 0.25, 0.12, cx, -0.1, seat_h - 0.12), fab2)
    back_h = h - seat_h + 0.12
    if v == "rounded":
        lying = np.eye(4)
        lying[:3, :3] = rotation_x(-np.pi / 2)  # a cylinder along z now runs along +y
        for sx in (-1, 1):
            lying[:3, 3] = (sx * (w / 2 - 0.14), -d / 2, 0.5)
            m.add(bx(0.28, d, 0.5, sx * (w / 2 - 0.14)), fab)
            m.add(frustum(0.14, 0.14, d, 16).transformed(lying), fab)
        m.add(bx(w - 0.56, 0.22, back_h, 0, d / 2 - 0.11, seat_h - 0.12), fab)
    else:
        for sx in (-1, 1):
            m.add(bx(arm, d, seat_h + 0.2 - base_z, sx * (w / 2 - arm / 2), 0, base_z), fab)
        m.add(bx(w - 2 * arm, 0.2, back_h, 0, d / 2 - 0.1, seat_h - 0.12), fab)
    for i in range(int(k.rng.integers(0, 3))):
        px = (-1) ** i * (w / 2 - arm - 0.3)
        pillow = bx(0.42, 0.14, 0.4, 0, 0, 0).transformed(transform(0, (px, d / 2 - 0.3, seat_h)))
        m.add(pillow, k.mats.accent() if k.rng.random() < 0.5 else fab2, "pillow")
    return m


def bed(k: Kit) -> Model:
    v = k.variant("bed", "panel")
    w = k.uniform(1.4, 1.8) if k.rng.random() < 0.7 else k.uniform(0.9, 1.0)
    d = k.uniform(2.0, 2.1)
    m = Model("bed", (w, d, 1.0))
    wood, sheet, cover = k.wood(), k.mats.shared("fabric", 3), k.fabric()
    frame_top = 0.3 if v == "platform" else 0.42
    if v == "platform":
        m.add(bx(w + 0.1, d + 0.05, frame_top - 0.05, 0, -0.025, 0.05), wood)
    else:
        legs(m, w, d, 0.15, 0.06, wood, inset=0.0)
        m.add(bx(w, d, frame_top - 0.15 - 0.1, 0, 0, 0.15), wood)
    mz = frame_top - 0.1 if v != "platform" else frame_top
    m.add(bx(w - 0.04, d - 0.06, 0.2, 0, 0, mz), sheet)
    m.add(bx(w + 0.02, d * 0.65, 0.03, 0, -d * 0.175, mz + 0.2), cover)
    m.add(bx(w + 0.02, 0.03, 0.25, 0, -d / 2 - 0.01, mz - 0.03), cover)
    head_h = {"panel": 1.0, "platform": 0.75, "four_poster": 1.1}[v]
    m.add(bx(w + 0.06, 0.06, head_h - 0.05, 0, d / 2 + 0.0, 0.05), wood)
    if v == "four_poster":
        top = 1.9
        m.size = (w, d, top)
        for sx in (-1, 1):
            for sy in (-1, 1):
                m.add(bx(0.06, 0.06, top, sx * (w / 2), sy * (d / 2)), wood)
            m.add(bx(0.05, d, 0.05, sx * w / 2, 0, top - 0.05), wood)
        for sy in (-1, 1):
            m.add(bx(w, 0.05, 0.05, 0, sy * d / 2, top - 0.05), wood)
    else:
        m.size = (w, d, head_h)
    n_pillows = 2 if w > 1.2 else 1
    for i in range(n_pillows):
        px = 0 if n_pillows == 1 else (i - 0.5) * w / 2
        pw = min(0.6, w / n_pillows - 0.08)
        m.add(bx(pw, 0.38, 0.13, px, d / 2 - 0.3, mz + 0.2), sheet, "pillow")
    return m


def cabinet(k: Kit, tall: bool | None = None) -> Model:
    v = k.variant("cabinet", "panel_doors")
    tall = k.rng.random() < 0.4 if tall is None else tall
    w, d = k.uniform(0.6, 1.2), k.uniform(0.42, 0.6)
    h = k.uniform(1.7, 2.1) if tall else k.uniform(0.75, 1.0)
    m = Model("cabinet", (w, d, h))
    wood, metal = k.wood(), k.metal()
    z0 = 0.15 if v == "legged" else 0.0
    if v == "legged":
        legs(m, w, d, z0, 0.04, metal, inset=0.04, round_legs=True)
    if v == "open_shelves":
        for sx in (-1, 1):
            m.add(bx(0.025, d, h, sx * (w / 2 - 0.0125)), wood)
        m.add(bx(w, 0.02, h, 0, d / 2 - 0.01), wood)
        n = max(2, int(h / 0.35))
        for i in range(n + 1):
            z = i * (h - 0.025) / n
            m.add(bx(w - 0.05, d - 0.02, 0.025, 0, -0.01, z), wood)
            if i < n:
                gap = (h - 0.025) / n - 0.04
                m.add_top(-w / 2 + 0.05, -d / 2 + 0.03, w / 2 - 0.05, d / 2 - 0.05, z + 0.025, gap)
    else:
        m.add(bx(w, d - 0.02, h - z0, 0, 0.01, z0), wood)
        n_doors = 2 if w > 0.75 else 1
        dw = w / n_doors
        for i in range(n_doors):
            cx = -w / 2 + dw * (i + 0.5)
            m.add(bx(dw - 0.01, 0.02, h - z0 - 0.02, cx, -d / 2, z0 + 0.01), wood)
            hx = cx + (0.35 if i == 0 and n_doors == 2 else -0.35) * dw
            hz = z0 + (h - z0) * (0.5 if tall else 0.8)
            m.add(bx(0.015, 0.02, 0.12, hx, -d / 2 - 0.02, hz - 0.06), metal)
    m.add_top(-w / 2 + 0.03, -d / 2 + 0.03, w / 2 - 0.03, d / 2 - 0.03, h)
    return m


def dresser(k: Kit) -> Model:
    w, d, h = k.uniform(0.8, 1.3), k.uniform(0.45, 0.55), k.uniform(0.8, 1.1)
    m = Model("dresser", (w, d, h))
    wood, wood2, metal = k.wood(), k.wood(), k.metal()
    m.add(bx(w, d - 0.02, h, 0, 0.01), wood)
    n = 3 if h < 0.95 else 4
    dh = (h - 0.1) / n
    for i in range(n):
        z = 0.08 + i * dh
        m.add(bx(w - 0.04, 0.02, dh - 0.02, 0, -d / 2, z), wood2)
        for sx in (-1, 1):
            m.add(bx(0.08, 0.02, 0.015, sx * w / 4, -d / 2 - 0.02, z + dh / 2), metal)
    m.add_top(-w / 2 + 0.03, -d / 2 + 0.03, w / 2 - 0.03, d / 2 - 0.03, h)
    return m


def nightstand(k: Kit) -> Model:
    v = k.variant("nightstand", "drawers")
    w, d, h = k.uniform(0.4, 0.55), k.uniform(0.35, 0.45), k.uniform(0.5, 0.62)
    m = Model("nightstand", (w, d, h))
    wood, metal = k.wood(), k.metal()
    if v == "round":
        r = min(w, d) / 2
        m.size = (2 * r, 2 * r, h)
        m.add(cyl(r * 0.8, 0.03, seg=16), wood)
        m.add(cyl(0.03, h - 0.06, z0=0.03), metal)
        m.add(cyl(r, 0.03, z0=h - 0.03, seg=20), wood)
        m.add_top(-r * 0.6, -r * 0.6, r * 0.6, r * 0.6, h)
        return m
    if v == "open":
        for sx in (-1, 1):
            m.add(bx(0.025, d, h, sx * (w / 2 - 0.0125)), wood)
        m.add(bx(w - 0.05, d, 0.025, z0=h * 0.45), wood)
        m.add(bx(w, d, 0.03, z0=h - 0.03), wood)
        m.add(bx(w - 0.05, d, 0.025, z0=0.05), wood)
    else:
        m.add(bx(w, d - 0.02, h, 0, 0.01), wood)
        for i in range(2):
            z = 0.06 + i * (h - 0.08) / 2
            m.add(bx(w - 0.04, 0.02, (h - 0.08) / 2 - 0.02, 0, -d / 2, z), wood)
            m.add(bx(0.08, 0.02, 0.015, 0, -d / 2 - 0.02, z + (h - 0.08) / 4), metal)
    m.add_top(-w / 2 + 0.04, -d / 2 + 0.04, w / 2 - 0.04, d / 2 - 0.04, h)
    return m


def bookshelf(k: Kit) -> Model:
    v = k.variant("bookshelf", "closed")
    w, d, h = k.uniform(0.8, 1.2), k.uniform(0.3, 0.38), k.uniform(1.6, 2.0)
    m = Model("bookshelf", (w, d, h))
    wood, metal = k.wood(), k.metal()
    n = max(4, int(h / 0.36))
    if v == "closed":
        for sx in (-1, 1):
            m.add(bx(0.02, d, h, sx * (w / 2 - 0.01)), wood)
        m.add(bx(w, 0.015, h, 0, d / 2 - 0.0075), wood)
    else:
        for sx in (-1, 1):
            for sy in (-1, 1):
                m.add(bx(0.025, 0.025, h, sx * (w / 2 - 0.0125), sy * (d / 2 - 0.0125)), metal)
    inner = w - 0.04
    for i in range(n + 1):
        z = i * (h - 0.02) / n
        m.add(bx(inner if v == "closed" else w, d - 0.02, 0.02, 0, -0.005, z), wood)
        if i < n:
            _books_row(k, m, -inner / 2, inner / 2, d - 0.06, z + 0.02, (h - 0.02) / n - 0.04)
    return m


def _books_row(
    k: Kit, m: Model, x0: float, x1: float, depth: float, z: float, max_h: float
) -> None:
    """Books standing on a shelf: a run of thin tinted boxes with gaps, filling most of it."""
    x = x0 + k.uniform(0.0, 0.1)
    end = x1 - k.uniform(0.0, 0.25)
    while x < end - 0.02:
        t = k.uniform(0.02, 0.05)
        bh = min(max_h, k.uniform(0.16, 0.3))
        bd = min(depth, k.uniform(0.14, 0.24))
        m.add(bx(t, bd, bh, x + t / 2, -depth / 2 + bd / 2 + 0.02, z), k.mats.accent(), "books")
        x += t + (k.uniform(0.05, 0.2) if k.rng.random() < 0.08 else 0.002)


def counter(k: Kit, length: float, with_sink: bool) -> Model:
    """A kitchen counter run: base cabinets (cabinet), a stone top (counter) and a sink."""
    d, h = 0.6, 0.9
    m = Model("counter", (length, d, h))
    wood, stone, metal = k.wood(), k.mats.shared("stone"), k.metal()
    m.add(bx(length, d - 0.05, 0.1, 0, 0.025), k.mats.tinted((0.1, 0.1, 0.1)), "cabinet")
    n = max(1, int(length / 0.6))
    dw = length / n
    for i in range(n):
        cx = -length / 2 + dw * (i + 0.5)
        m.add(bx(dw - 0.005, d - 0.05, h - 0.14, cx, 0.025, 0.1), wood, "cabinet")
        m.add(bx(dw - 0.02, 0.02, h - 0.16, cx, -d / 2 + 0.015, 0.11), wood, "cabinet")
        m.add(bx(0.12, 0.02, 0.015, cx, -d / 2, h - 0.12), metal, "cabinet")
    m.add(bx(length, d, 0.04, z0=h - 0.04), stone)
    if with_sink:
        sx = k.uniform(-length / 2 + 0.45, length / 2 - 0.45)
        ceramic = k.mats.tinted((0.85, 0.86, 0.88), specular=0.7)
        m.add(bx(0.55, 0.42, 0.012, sx, -0.02, h), ceramic, "sink")
        m.add(
            bx(0.47, 0.34, 0.002, sx, -0.02, h + 0.012), k.mats.tinted((0.35, 0.36, 0.38)), "sink"
        )
        m.add(cyl(0.015, 0.28, sx, 0.22, h), metal, "sink")
        m.add(bx(0.03, 0.18, 0.025, sx, 0.14, h + 0.26), metal, "sink")
        m.add_top(-length / 2 + 0.05, -d / 2 + 0.05, sx - 0.35, d / 2 - 0.05, h)
        m.add_top(sx + 0.35, -d / 2 + 0.05, length / 2 - 0.05, d / 2 - 0.05, h)
    else:
        m.add_top(-length / 2 + 0.05, -d / 2 + 0.05, length / 2 - 0.05, d / 2 - 0.05, h)
    return m


def refrigerator(k: Kit) -> Model:
    w, d, h = k.uniform(0.6, 0.75), k.uniform(0.62, 0.7), k.uniform(1.75, 1.9)
    m = Model("refrigerator", (w, d, h))
    body = k.mats.tinted(k.mats.jitter(k.rng.choice([(0.92, 0.92, 0.92), (0.6, 0.62, 0.64)])), 0.5)
    metal = k.metal()
    m.add(bx(w, d - 0.04, h, 0, 0.02), body)
    split = h * 0.62
    m.add(bx(w - 0.01, 0.04, split - 0.02, 0, -d / 2 + 0.02, 0.01), body)
    m.add(bx(w - 0.01, 0.04, h - split - 0.02, 0, -d / 2 + 0.02, split + 0.01), body)
    m.add(bx(0.025, 0.03, 0.35, w / 2 - 0.08, -d / 2 - 0.015, split - 0.45), metal)
    m.add(bx(0.025, 0.03, 0.25, w / 2 - 0.08, -d / 2 - 0.015, split + 0.08), metal)
    return m


def television(k: Kit, on_wall: bool = False) -> Model:
    v = "wall" if on_wall else k.variant("television", "stand")
    if v == "wall" and not on_wall:
        v = "stand"
    w = k.uniform(0.7, 1.3)
    sh = w * 0.58
    screen = k.mats.tinted((0.03, 0.03, 0.035), specular=0.9)
    bezel = k.mats.tinted((0.08, 0.08, 0.09), specular=0.4)
    if v == "boxy":
        w = k.uniform(0.5, 0.7)
        sh = w * 0.75
        m = Model("television", (w, 0.45, sh + 0.04))
        m.add(bx(w, 0.45, sh + 0.04), k.mats.tinted((0.2, 0.2, 0.22)))
        m.add(bx(w - 0.08, 0.01, sh - 0.06, 0, -0.23, 0.05), screen)
        return m
    if v == "wall":
        m = Model("television", (w, 0.05, sh))
        m.add(bx(w, 0.04, sh, 0, 0.005), bezel)
        m.add(bx(w - 0.03, 0.005, sh - 0.03, 0, -0.017, 0.015), screen)
        return m
    m = Model("television", (w, 0.25, sh + 0.1))
    m.add(bx(0.35, 0.22, 0.02), bezel)
    m.add(bx(0.06, 0.03, 0.1, 0, 0.03, 0.02), bezel)
    m.add(bx(w, 0.04, sh, 0, 0.03, 0.1), bezel)
    m.add(bx(w - 0.03, 0.005, sh - 0.03, 0, 0.008, 0.115), screen)
    return m


def lamp(k: Kit, table_lamp: bool) -> Model:
    v = k.variant("lamp", "cone_shade")
    h = k.uniform(0.4, 0.6) if table_lamp else k.uniform(1.4, 1.7)
    s = 0.5 if table_lamp else 1.0
    metal = k.metal()
    shade = k.mats.tinted(k.mats.jitter(k.rng.choice(np.asarray(k.mats.style.fabric_colors))))
    r = 0.22 * s + 0.03
    m = Model("lamp", (2 * r, 2 * r, h))
    if v == "tripod":
        for i in range(3):
            a = 2 * np.pi * i / 3
            m.add(bx(0.02, 0.02, h * 0.7, r * 0.6 * np.cos(a), r * 0.6 * np.sin(a)), metal)
        m.add(cyl(0.03, h * 0.1, z0=h * 0.65), metal)
        m.add(cyl(r * 0.9, h * 0.25, z0=h * 0.72, r_top=r * 0.9, seg=16), shade)
        return m
    m.add(cyl(0.12 * s + 0.04, 0.03, seg=16), metal)
    if v == "globe":
        m.add(cyl(0.012, h - 2 * r * 0.8, z0=0.03), metal)
        glow = k.mats.tinted((1.0, 0.95, 0.85), emissive=0.8, shadow=False)
        m.add(sphere(r * 0.8, 10, center=(0, 0, h - r * 0.8)), glow)
    else:
        m.add(cyl(0.012, h * 0.75, z0=0.03), metal)
        m.add(cyl(r, h * 0.3, z0=h * 0.7, r_top=r * 0.6, seg=16), shade)
    return m


def toilet(k: Kit) -> Model:
    v = k.variant("toilet", "floor")
    ceramic = k.mats.tinted((0.95, 0.95, 0.94), specular=0.7)
    m = Model("toilet", (0.42, 0.7, 0.8))
    if v == "floor":
        m.add(cyl(0.14, 0.3, 0, -0.05, r_top=0.18, seg=16), ceramic)
        m.add(cyl(0.19, 0.1, 0, -0.08, 0.3, r_top=0.21, seg=20), ceramic)
        m.add(bx(0.4, 0.2, 0.4, 0, 0.25, 0.38), ceramic)
    else:
        m.size = (0.38, 0.55, 0.6)
        m.add(cyl(0.17, 0.22, 0, 0.0, 0.2, r_top=0.2, seg=20), ceramic)
        m.add(bx(0.3, 0.15, 0.3, 0, 0.2, 0.2), ceramic)
        m.add(bx(0.22, 0.02, 0.15, 0, 0.265, 0.85), k.metal())
        m.size = (0.4, 0.55, 1.0)
    m.add(cyl(0.2, 0.02, 0, -0.08, 0.4 if v == "floor" else 0.42, seg=20), ceramic)
    return m


def vanity_sink(k: Kit) -> Model:
    """A bathroom sink on a small vanity cabinet (cabinet + sink parts)."""
    w, d, h = k.uniform(0.6, 0.9), 0.48, 0.85
    m = Model("sink", (w, d, h + 0.3))
    wood, metal = k.wood(), k.metal()
    ceramic = k.mats.tinted((0.95, 0.95, 0.94), specular=0.7)
    m.add(bx(w, d, h - 0.05), wood, "cabinet")
    m.add(bx(w - 0.02, 0.02, h - 0.1, 0, -d / 2, 0.03), wood, "cabinet")
    m.add(bx(w + 0.02, d + 0.02, 0.06, 0, 0, h - 0.05), ceramic)
    m.add(bx(w - 0.15, d - 0.15, 0.003, 0, -0.02, h + 0.01), k.mats.tinted((0.7, 0.72, 0.75)))
    m.add(cyl(0.015, 0.2, 0, d / 2 - 0.06, h + 0.01), metal)
    m.add(bx(0.025, 0.12, 0.02, 0, d / 2 - 0.12, h + 0.18), metal)
    return m


def bathtub(k: Kit) -> Model:
    w, d, h = k.uniform(1.5, 1.75), k.uniform(0.7, 0.8), 0.55
    m = Model("bathtub", (w, d, h))
    ceramic = k.mats.tinted((0.95, 0.95, 0.95), specular=0.7)
    m.add(bx(w, d, h - 0.01), ceramic)
    m.add(bx(w - 0.12, d - 0.12, 0.01, 0, 0, h - 0.01), k.mats.tinted((0.8, 0.82, 0.85), 0.6))
    m.add(cyl(0.02, 0.15, w / 2 - 0.08, 0, h), k.metal())
    return m


def box_prop(k: Kit, size: float | None = None) -> Model:
    s = size or k.uniform(0.25, 0.5)
    w, d, h = s * k.uniform(0.8, 1.2), s * k.uniform(0.7, 1.0), s * k.uniform(0.6, 1.0)
    m = Model("box", (w, d, h))
    m.add(bx(w, d, h), k.mats.cardboard() if k.rng.random() < 0.7 else k.mats.accent())
    m.add_top(-w / 2 + 0.02, -d / 2 + 0.02, w / 2 - 0.02, d / 2 - 0.02, h)
    return m


def small_prop(k: Kit) -> Model:
    """Vases, bottles, bowls, cups and potted plants (otherprop)."""
    kind = int(k.rng.integers(5))
    mat = k.mats.accent()
    if kind == 0:  # vase
        r, h = k.uniform(0.05, 0.09), k.uniform(0.15, 0.35)
        m = Model("otherprop", (2 * r, 2 * r, h))
        m.add(cyl(r * 0.7, h * 0.6, r_top=r, seg=14), mat)
        m.add(cyl(r, h * 0.4, z0=h * 0.6, r_top=r * 0.5, seg=14), mat)
    elif kind == 1:  # bottle
        r, h = k.uniform(0.03, 0.045), k.uniform(0.2, 0.32)
        m = Model("otherprop", (2 * r, 2 * r, h))
        m.add(cyl(r, h * 0.65, seg=12), mat)
        m.add(cyl(r, h * 0.35, z0=h * 0.65, r_top=r * 0.35, seg=12), mat)
    elif kind == 2:  # bowl
        r = k.uniform(0.08, 0.14)
        m = Model("otherprop", (2 * r, 2 * r, 0.08))
        m.add(cyl(r * 0.5, 0.08, r_top=r, seg=16), mat)
    elif kind == 3:  # cup / mug
        r = k.uniform(0.035, 0.05)
        m = Model("otherprop", (2 * r, 2 * r, 0.1))
        m.add(cyl(r, 0.1, seg=12), mat)
    else:  # potted plant
        r, h = k.uniform(0.08, 0.16), k.uniform(0.3, 0.7)
        m = Model("otherprop", (2.4 * r, 2.4 * r, h))
        m.add(cyl(r * 0.7, h * 0.3, r_top=r, seg=12), mat)
        leaves = k.mats.tinted(k.mats.jitter((0.25, 0.5, 0.2)), 0.1)
        m.add(sphere(r * 1.2, 8, center=(0, 0, h * 0.3 + r * 1.1)), leaves)
        m.size = (2.4 * r, 2.4 * r, h * 0.3 + r * 2.3)
    return m


def ottoman(k: Kit) -> Model:
    s = k.uniform(0.45, 0.65)
    m = Model("otherfurniture", (s, s, 0.42))
    m.add(bx(s, s, 0.42), k.fabric())
    m.add_top(-s / 2 + 0.05, -s / 2 + 0.05, s / 2 - 0.05, s / 2 - 0.05, 0.42)
    return m


# -- wall-mounted things (their back at +y touches the wall; z is their lowest point) --------------
def picture(k: Kit) -> Model:
    w, h = k.uniform(0.35, 1.0), k.uniform(0.3, 0.8)
    m = Model("picture", (w, 0.04, h))
    frame = k.wood() if k.rng.random() < 0.6 else k.mats.shared("frame")
    art = k.mats.special(
        "painting",
        k.mats.jitter(k.mats.style.wall_colors[0]) * 0.9,
        k.mats.jitter(k.rng.choice(np.asarray(k.mats.style.accent_colors))),
    )
    t = 0.04
    m.add(bx(w - 2 * t, 0.015, h - 2 * t, 0, 0.005, t), art)
    for sx in (-1, 1):
        m.add(bx(t, 0.035, h, sx * (w / 2 - t / 2), 0.0), frame)
    for z in (0.0, h - t):
        m.add(bx(w - 2 * t, 0.035, t, 0, 0, z), frame)
    return m


def whiteboard(k: Kit) -> Model:
    w, h = k.uniform(1.2, 2.0), k.uniform(0.9, 1.2)
    m = Model("whiteboard", (w, 0.05, h))
    m.add(bx(w, 0.02, h, 0, 0.01), k.mats.tinted((0.96, 0.96, 0.97), specular=0.6))
    frame = k.mats.tinted((0.7, 0.72, 0.75), 0.5)
    for sx in (-1, 1):
        m.add(bx(0.02, 0.03, h, sx * w / 2, 0.0), frame)
    m.add(bx(w, 0.03, 0.02, 0, 0, h - 0.02), frame)
    m.add(bx(w * 0.5, 0.06, 0.02, 0, -0.01, 0.0), frame)
    return m


def mirror(k: Kit) -> Model:
    w, h = k.uniform(0.5, 0.8), k.uniform(0.6, 0.9)
    m = Model("mirror", (w, 0.03, h))
    m.add(
        bx(w, 0.02, h, 0, 0.005), k.mats.special("sky", (0.75, 0.78, 0.8), (0.6, 0.62, 0.65), 0.9)
    )
    m.add(bx(w + 0.04, 0.015, h + 0.04, 0, 0.01, -0.02), k.mats.shared("frame"))
    return m


def wall_shelf(k: Kit) -> Model:
    w, d = k.uniform(0.6, 1.2), k.uniform(0.2, 0.28)
    n = int(k.rng.integers(1, 4))
    gap = 0.35
    m = Model("shelves", (w, d, gap * (n - 1) + 0.25))
    wood, metal = k.wood(), k.metal()
    for i in range(n):
        z = i * gap
        m.add(bx(w, d, 0.025, 0, 0, z), wood)
        for sx in (-1, 1):
            m.add(bx(0.02, 0.02, 0.12, sx * (w / 2 - 0.1), d / 2 - 0.01, z - 0.12), metal)
        m.add_top(-w / 2 + 0.03, -d / 2 + 0.02, w / 2 - 0.03, d / 2 - 0.02, z + 0.025, gap - 0.05)
    m.size = (w, d, gap * (n - 1) + 0.025)
    return m


BUILDERS: dict[str, Callable[..., Model]] = {
    "chair": chair, "table": table, "desk": desk, "sofa": sofa, "bed": bed, "cabinet": cabinet,
    "dresser": dresser, "nightstand": nightstand, "bookshelf": bookshelf,
    "refrigerator": refrigerator, "television": television, "toilet": toilet,
    "vanity_sink": vanity_sink, "bathtub": bathtub, "box": box_prop, "prop": small_prop,
    "ottoman": ottoman, "picture": picture, "whiteboard": whiteboard, "mirror": mirror,
    "wall_shelf": wall_shelf,
}  # fmt: skip
"""Builders by kind; ``lamp``, ``counter`` take extra arguments and are called directly."""

"""Domain styles: every appearance parameter of a synthetic domain, one dataclass instance each.

The domain shift of the synthetic data lives here. A network trained on ``source`` rooms meets,
in the targets, palettes, surface patterns, lighting (colour, strength, direction), furniture
shape variants and clutter levels that the source never shows. To strengthen or weaken the shift,
derive a style with :func:`dataclasses.replace` (e.g. ``replace(DOMAINS["target-A"],
clutter=(20, 30))``) and pass it to ``generate_scene(style=...)``; the recipe stores the full
style, so such a scene regenerates exactly.

Colours are sRGB triples in 0..1; ranges are ``(low, high)`` drawn uniformly per scene.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from mapsam.errors import InputError

RGB = tuple[float, float, float]

PATTERNS = (
    "paint", "noise", "wood", "planks", "tiles", "checker", "stripes", "dots", "damask",
    "brick", "concrete", "fabric", "carpet", "marble", "plaid", "metal",
)  # fmt: skip
"""Procedural surface patterns (mapsam.data.synthetic.textures)."""

SHAPE_VARIANTS: dict[str, tuple[str, ...]] = {
    "chair": ("four_leg", "slat_back", "pedestal", "cantilever", "stool"),
    "table": ("four_leg", "pedestal_round", "trestle", "glass_top"),
    "sofa": ("boxy", "rounded", "low_legged"),
    "bed": ("panel", "platform", "four_poster"),
    "lamp": ("cone_shade", "globe", "tripod"),
    "cabinet": ("panel_doors", "legged", "open_shelves"),
    "desk": ("panel", "legs", "pedestal"),
    "bookshelf": ("closed", "open_frame"),
    "television": ("stand", "wall", "boxy"),
    "nightstand": ("drawers", "open", "round"),
    "toilet": ("floor", "wall_hung"),
}
"""Furniture classes that come in shape variants, and the variants each one knows."""

ROOM_TYPES = ("bedroom", "living_room", "office", "kitchen", "bathroom")

_SOURCE_VARIANTS: dict[str, tuple[str, ...]] = {
    "chair": ("four_leg", "slat_back"),
    "table": ("four_leg",),
    "sofa": ("boxy",),
    "bed": ("panel",),
    "lamp": ("cone_shade",),
    "cabinet": ("panel_doors",),
    "desk": ("panel",),
    "bookshelf": ("closed",),
    "television": ("stand",),
    "nightstand": ("drawers",),
    "toilet": ("floor",),
}
"""The source domain's furniture shapes: the first, most common variant of each class."""


def _field(default: Any, help: str) -> Any:
    return field(default=default, metadata={"help": help})


@dataclass(frozen=True)
class DomainStyle:
    """Appearance of one synthetic domain (defaults = the source domain)."""

    name: str = _field("source", "domain name, as given to --domain")
    description: str = _field("bright Nordic daylight rooms", "one line for people")
    wall_colors: tuple[RGB, ...] = _field(
        ((0.92, 0.90, 0.85), (0.88, 0.84, 0.76), (0.82, 0.82, 0.80), (0.80, 0.84, 0.76)),
        "wall paint palette",
    )
    wall_patterns: tuple[str, ...] = _field(("paint", "paint", "noise"), "wall patterns")
    floor_colors: tuple[RGB, ...] = _field(
        ((0.78, 0.62, 0.42), (0.85, 0.74, 0.56), (0.70, 0.70, 0.68)), "floor palette"
    )
    floor_patterns: tuple[str, ...] = _field(("planks", "planks", "carpet"), "floor patterns")
    ceiling_colors: tuple[RGB, ...] = _field(((0.95, 0.95, 0.93),), "ceiling palette")
    wood_colors: tuple[RGB, ...] = _field(
        ((0.80, 0.65, 0.45), (0.90, 0.89, 0.86), (0.86, 0.76, 0.60)),
        "furniture body palette (cabinets, tables, frames)",
    )
    wood_patterns: tuple[str, ...] = _field(("wood", "wood", "paint"), "furniture patterns")
    fabric_colors: tuple[RGB, ...] = _field(
        ((0.60, 0.60, 0.62), (0.78, 0.72, 0.62), (0.45, 0.52, 0.62), (0.90, 0.90, 0.88)),
        "upholstery, bedding and curtain palette",
    )
    fabric_patterns: tuple[str, ...] = _field(("fabric", "fabric", "carpet"), "fabric patterns")
    metal_colors: tuple[RGB, ...] = _field(
        ((0.72, 0.72, 0.74), (0.15, 0.15, 0.16)), "legs, handles, frames"
    )
    accent_colors: tuple[RGB, ...] = _field(
        ((0.75, 0.35, 0.30), (0.35, 0.55, 0.45), (0.85, 0.75, 0.35), (0.35, 0.45, 0.65)),
        "small objects, books, picture motifs",
    )
    stone_colors: tuple[RGB, ...] = _field(
        ((0.90, 0.90, 0.88), (0.55, 0.55, 0.55)), "counter tops, window sills"
    )
    stone_patterns: tuple[str, ...] = _field(("marble", "noise"), "counter top patterns")
    frame_colors: tuple[RGB, ...] = _field(((0.95, 0.95, 0.95),), "door and window frames")
    rug_patterns: tuple[str, ...] = _field(("carpet", "fabric"), "rug patterns")
    pattern_scale: float = _field(1.0, "multiplies the physical size of every pattern")
    pattern_contrast: float = _field(0.5, "0 = flat colour, 1 = strongest pattern")
    color_jitter: float = _field(0.05, "per-object random change of palette colours")
    lamp_count: tuple[int, int] = _field((1, 2), "ceiling lamps per room")
    lamp_intensity: tuple[float, float] = _field((3.0, 4.0), "ceiling lamp power")
    lamp_color: tuple[float, float, float] = _field((1.0, 0.96, 0.90), "ceiling lamp colour")
    sun_intensity: tuple[float, float] = _field((1.2, 1.8), "sunlight through windows (0 = none)")
    sun_color: tuple[float, float, float] = _field((1.0, 0.97, 0.92), "sunlight colour")
    sun_elevation_deg: tuple[float, float] = _field((25.0, 40.0), "sun height above horizon")
    window_brightness: float = _field(2.2, "brightness of the view through windows")
    window_color: tuple[float, float, float] = _field(
        (0.80, 0.88, 1.0), "colour of the view through windows"
    )
    ambient: float = _field(0.32, "indirect light level")
    ambient_color: tuple[float, float, float] = _field((0.95, 0.97, 1.0), "indirect light colour")
    shadow_floor: float = _field(0.2, "share of a lamp's light left in its shadows (0 = black)")
    exposure: float = _field(2.0, "camera gain before the tone curve")
    white_balance: tuple[float, float, float] = _field((1.0, 1.0, 1.0), "camera RGB gains")
    shape_variants: dict[str, tuple[str, ...]] = field(
        default_factory=lambda: dict(_SOURCE_VARIANTS),
        metadata={"help": "allowed furniture shape variants per class (see SHAPE_VARIANTS)"},
    )
    clutter: tuple[int, int] = _field((4, 8), "small props (boxes, vases, bottles) per room")
    wall_art: tuple[int, int] = _field((1, 3), "pictures per room")
    room_types: tuple[str, ...] = _field(ROOM_TYPES, "room types drawn from")


def _target_a() -> DomainStyle:
    return dataclasses.replace(
        DomainStyle(),
        name="target-A",
        description="dark saturated rooms at night under warm tungsten lamps",
        wall_colors=(
            (0.15, 0.38, 0.40),
            (0.45, 0.12, 0.15),
            (0.75, 0.58, 0.18),
            (0.14, 0.18, 0.35),
        ),
        wall_patterns=("damask", "stripes", "stripes"),
        floor_colors=((0.35, 0.22, 0.13), (0.50, 0.25, 0.15), (0.20, 0.14, 0.10)),
        floor_patterns=("planks", "tiles"),
        ceiling_colors=((0.85, 0.80, 0.70),),
        wood_colors=((0.30, 0.16, 0.10), (0.10, 0.09, 0.09), (0.42, 0.22, 0.12)),
        wood_patterns=("wood", "paint"),
        fabric_colors=(
            (0.55, 0.10, 0.15),
            (0.10, 0.40, 0.25),
            (0.75, 0.60, 0.25),
            (0.25, 0.15, 0.40),
        ),
        fabric_patterns=("plaid", "fabric"),
        metal_colors=((0.80, 0.65, 0.30), (0.55, 0.40, 0.25)),
        accent_colors=(
            (0.90, 0.80, 0.30),
            (0.70, 0.10, 0.10),
            (0.10, 0.50, 0.45),
            (0.95, 0.55, 0.15),
        ),
        stone_colors=((0.15, 0.15, 0.15), (0.45, 0.30, 0.25)),
        stone_patterns=("marble",),
        frame_colors=((0.25, 0.15, 0.10),),
        rug_patterns=("damask", "plaid"),
        pattern_contrast=0.75,
        lamp_count=(2, 3),
        lamp_intensity=(1.8, 2.6),
        lamp_color=(1.0, 0.68, 0.38),
        sun_intensity=(0.0, 0.0),
        window_brightness=0.25,
        window_color=(0.20, 0.25, 0.45),
        ambient=0.12,
        ambient_color=(1.0, 0.75, 0.50),
        shadow_floor=0.1,
        exposure=2.8,
        white_balance=(1.0, 0.95, 0.85),
        shape_variants={
            "chair": ("pedestal", "slat_back"),
            "table": ("pedestal_round",),
            "sofa": ("rounded",),
            "bed": ("four_poster",),
            "lamp": ("globe",),
            "cabinet": ("legged",),
            "desk": ("pedestal",),
            "bookshelf": ("open_frame",),
            "television": ("wall",),
            "nightstand": ("round",),
            "toilet": ("wall_hung",),
        },
        clutter=(8, 14),
        wall_art=(2, 4),
    )


def _target_b() -> DomainStyle:
    return dataclasses.replace(
        DomainStyle(),
        name="target-B",
        description="cool industrial lofts: concrete, brick, steel, low raking sun",
        wall_colors=((0.55, 0.56, 0.58), (0.85, 0.84, 0.82), (0.60, 0.30, 0.22)),
        wall_patterns=("concrete", "brick"),
        floor_colors=((0.50, 0.50, 0.52), (0.30, 0.30, 0.32), (0.85, 0.85, 0.85)),
        floor_patterns=("concrete", "checker", "tiles"),
        ceiling_colors=((0.60, 0.60, 0.62),),
        wood_colors=((0.40, 0.42, 0.45), (0.75, 0.62, 0.45), (0.20, 0.20, 0.22)),
        wood_patterns=("metal", "wood"),
        fabric_colors=((0.40, 0.25, 0.15), (0.22, 0.22, 0.24), (0.25, 0.35, 0.55)),
        fabric_patterns=("fabric", "noise"),
        metal_colors=((0.10, 0.10, 0.10), (0.50, 0.52, 0.55)),
        accent_colors=((0.90, 0.45, 0.10), (0.20, 0.20, 0.20), (0.85, 0.85, 0.80)),
        stone_colors=((0.40, 0.40, 0.42),),
        stone_patterns=("concrete",),
        frame_colors=((0.10, 0.10, 0.10),),
        rug_patterns=("stripes", "noise"),
        pattern_scale=1.4,
        pattern_contrast=0.6,
        lamp_count=(1, 2),
        lamp_intensity=(4.0, 5.5),
        lamp_color=(0.85, 0.95, 1.0),
        sun_intensity=(2.5, 3.5),
        sun_color=(0.95, 0.95, 1.0),
        sun_elevation_deg=(8.0, 18.0),
        window_brightness=2.8,
        window_color=(0.85, 0.90, 1.0),
        ambient=0.22,
        ambient_color=(0.85, 0.92, 1.0),
        shadow_floor=0.15,
        exposure=1.6,
        white_balance=(0.92, 1.0, 1.1),
        shape_variants={
            "chair": ("cantilever", "stool"),
            "table": ("trestle", "glass_top"),
            "sofa": ("low_legged",),
            "bed": ("platform",),
            "lamp": ("tripod",),
            "cabinet": ("open_shelves",),
            "desk": ("legs",),
            "bookshelf": ("open_frame",),
            "television": ("boxy",),
            "nightstand": ("open",),
            "toilet": ("wall_hung",),
        },
        clutter=(2, 5),
        wall_art=(0, 2),
    )


def _target_c() -> DomainStyle:
    return dataclasses.replace(
        DomainStyle(),
        name="target-C",
        description="colourful pastel rooms full of clutter under greenish lamps",
        wall_colors=(
            (0.95, 0.75, 0.80),
            (0.70, 0.92, 0.82),
            (0.78, 0.72, 0.92),
            (0.65, 0.82, 0.95),
        ),
        wall_patterns=("dots", "checker", "stripes"),
        floor_colors=((0.85, 0.55, 0.30), (0.40, 0.65, 0.80), (0.95, 0.90, 0.60)),
        floor_patterns=("carpet", "checker", "tiles"),
        ceiling_colors=((0.98, 0.95, 0.85),),
        wood_colors=(
            (0.95, 0.85, 0.30),
            (0.20, 0.70, 0.75),
            (0.85, 0.25, 0.20),
            (0.98, 0.98, 0.98),
        ),
        wood_patterns=("paint",),
        fabric_colors=(
            (0.95, 0.40, 0.60),
            (0.40, 0.80, 0.40),
            (0.30, 0.50, 0.95),
            (1.0, 0.70, 0.20),
        ),
        fabric_patterns=("checker", "stripes", "dots"),
        metal_colors=((0.90, 0.30, 0.50), (0.30, 0.70, 0.90)),
        accent_colors=(
            (1.0, 0.2, 0.6),
            (0.2, 0.9, 0.3),
            (0.2, 0.4, 1.0),
            (1.0, 0.9, 0.1),
            (0.6, 0.2, 0.9),
        ),
        stone_colors=((0.98, 0.80, 0.85), (0.75, 0.95, 0.85)),
        stone_patterns=("tiles",),
        frame_colors=((0.95, 0.60, 0.20),),
        rug_patterns=("dots", "checker"),
        pattern_scale=0.7,
        pattern_contrast=0.8,
        color_jitter=0.12,
        lamp_count=(3, 4),
        lamp_intensity=(2.0, 2.8),
        lamp_color=(0.88, 1.0, 0.82),
        sun_intensity=(0.8, 1.2),
        sun_color=(1.0, 0.95, 0.80),
        sun_elevation_deg=(50.0, 65.0),
        window_brightness=1.8,
        window_color=(0.95, 0.95, 0.70),
        ambient=0.40,
        ambient_color=(0.90, 1.0, 0.85),
        exposure=1.8,
        white_balance=(0.95, 1.05, 0.95),
        shape_variants={
            "chair": ("stool", "pedestal", "cantilever"),
            "table": ("glass_top", "pedestal_round"),
            "sofa": ("low_legged", "rounded"),
            "bed": ("platform", "four_poster"),
            "lamp": ("tripod", "globe"),
            "cabinet": ("open_shelves", "legged"),
            "desk": ("legs", "pedestal"),
            "bookshelf": ("open_frame",),
            "television": ("boxy", "wall"),
            "nightstand": ("round", "open"),
            "toilet": ("wall_hung",),
        },
        clutter=(16, 26),
        wall_art=(3, 6),
    )


DOMAINS: dict[str, DomainStyle] = {
    s.name: s for s in (DomainStyle(), _target_a(), _target_b(), _target_c())
}
"""The built-in domains: 'source' and the targets 'target-A', 'target-B', 'target-C'."""


def get_style(domain: str | DomainStyle) -> DomainStyle:
    """The style of a built-in domain by name (or a style passed through), checked."""
    if isinstance(domain, DomainStyle):
        style = domain
    elif domain in DOMAINS:
        style = DOMAINS[domain]
    else:
        raise InputError(
            f"unknown domain {domain!r}; choose one of {', '.join(DOMAINS)} "
            "(or pass a DomainStyle to generate_scene)"
        )
    return check_style(style)


def check_style(style: DomainStyle) -> DomainStyle:
    """Reject styles that cannot be built (unknown patterns or variants, empty palettes)."""
    for f in dataclasses.fields(style):
        value = getattr(style, f.name)
        if f.name.endswith("_patterns"):
            bad = [p for p in value if p not in PATTERNS]
            if bad or not value:
                raise InputError(
                    f"style {style.name!r}: {f.name} {list(value)} must be a non-empty list "
                    f"of {', '.join(PATTERNS)}"
                )
        if f.name.endswith("_colors") and not value:
            raise InputError(f"style {style.name!r}: {f.name} is empty")
    for cls, variants in style.shape_variants.items():
        known = SHAPE_VARIANTS.get(cls)
        if known is None or not variants or any(v not in known for v in variants):
            raise InputError(
                f"style {style.name!r}: shape_variants[{cls!r}] = {list(variants)}; "
                f"known classes and variants: {SHAPE_VARIANTS}"
            )
    bad_rooms = [r for r in style.room_types if r not in ROOM_TYPES]
    if bad_rooms or not style.room_types:
        raise InputError(f"style {style.name!r}: room_types must be among {ROOM_TYPES}")
    return style


def style_to_dict(style: DomainStyle) -> dict[str, Any]:
    """JSON-ready dict (tuples become lists) for the recipe."""

    def convert(v: Any) -> Any:
        if isinstance(v, tuple | list):
            return [convert(x) for x in v]
        if isinstance(v, dict):
            return {k: convert(x) for k, x in v.items()}
        return v

    return {f.name: convert(getattr(style, f.name)) for f in dataclasses.fields(style)}


def style_from_dict(values: dict[str, Any]) -> DomainStyle:
    """Inverse of :func:`style_to_dict`; unknown keys are an error, missing keys keep defaults."""
    names = {f.name for f in dataclasses.fields(DomainStyle)}
    unknown = set(values) - names
    if unknown:
        raise InputError(f"style: unknown parameter(s) {sorted(unknown)}")

    def convert(v: Any) -> Any:
        if isinstance(v, list):
            return tuple(convert(x) for x in v)
        if isinstance(v, dict):
            return {k: convert(x) for k, x in v.items()}
        return v

    return check_style(DomainStyle(**{k: convert(v) for k, v in values.items()}))

"""Materials of a scene: which texture, tint, gloss and light emission each surface has.

A scene keeps a few textures per role (walls share one paint, furniture shares one or two
woods), as real rooms do; small objects reuse a plain texture with their own tint, so a scene
needs some 20-40 texture layers. The table handed to the renderer has one row per material:
``[tint.rgb, layer] [repeat_m, specular, 0, emissive] [casts_shadow, 0, 0, 0]``.
"""

from __future__ import annotations

import colorsys
from dataclasses import dataclass, field

import numpy as np

from mapsam.data.synthetic.style import DomainStyle
from mapsam.data.synthetic.textures import REPEAT_M, make_texture

ROLE_SOURCES: dict[str, tuple[str, str | None]] = {
    # role: (palette field, pattern field or None for a fixed pattern)
    "wall": ("wall_colors", "wall_patterns"),
    "floor": ("floor_colors", "floor_patterns"),
    "ceiling": ("ceiling_colors", None),
    "wood": ("wood_colors", "wood_patterns"),
    "fabric": ("fabric_colors", "fabric_patterns"),
    "metal": ("metal_colors", None),
    "stone": ("stone_colors", "stone_patterns"),
    "frame": ("frame_colors", None),
    "rug": ("fabric_colors", "rug_patterns"),
    "accent": ("accent_colors", None),
}
"""Roles whose colours and patterns come from the domain style."""

GLOSS = {"wood": 0.25, "metal": 0.6, "stone": 0.45, "ceramic": 0.7, "screen": 0.9, "floor": 0.2}
"""Specular strength per role (others 0.05)."""


@dataclass
class MaterialLibrary:
    """Builds and remembers a scene's materials and texture layers."""

    style: DomainStyle
    rng: np.random.Generator
    layers: list[np.ndarray] = field(default_factory=list)
    rows: list[np.ndarray] = field(default_factory=list)
    _shared: dict[tuple[str, int], int] = field(default_factory=dict)
    _plain_layer: int | None = None

    def _layer(self, texture: np.ndarray) -> int:
        self.layers.append(texture)
        return len(self.layers) - 1

    def _row(
        self,
        layer: int,
        repeat_m: float,
        tint=(1.0, 1.0, 1.0),
        specular: float = 0.05,
        emissive: float = 0.0,
        casts_shadow: bool = True,
    ) -> int:
        row = np.zeros((3, 4), np.float32)
        row[0] = (*tint, layer)
        row[1] = (repeat_m, specular, 0.0, emissive)
        row[2, 0] = 1.0 if casts_shadow else 0.0
        self.rows.append(row)
        return len(self.rows) - 1

    def jitter(self, rgb) -> np.ndarray:
        """A palette colour, randomly shifted in hue and value by the style's color_jitter."""
        j = self.style.color_jitter
        h, s, v = colorsys.rgb_to_hsv(*np.clip(rgb, 0, 1))
        h = (h + self.rng.uniform(-j, j) * 0.5) % 1.0
        s = float(np.clip(s * (1 + self.rng.uniform(-j, j) * 2), 0, 1))
        v = float(np.clip(v * (1 + self.rng.uniform(-j, j) * 2), 0, 1))
        return np.array(colorsys.hsv_to_rgb(h, s, v), np.float32)

    def _pick_color(self, palette: str) -> np.ndarray:
        colors = getattr(self.style, palette)
        return self.jitter(colors[int(self.rng.integers(len(colors)))])

    def _second_color(self, palette: str, base: np.ndarray) -> np.ndarray:
        colors = getattr(self.style, palette)
        if len(colors) > 1 and self.rng.random() < 0.6:
            return self.jitter(colors[int(self.rng.integers(len(colors)))])
        return np.clip(base * self.rng.choice([0.7, 1.25]), 0, 1).astype(np.float32)

    def textured(self, role: str, pattern: str | None = None) -> int:
        """A new material of ``role`` with its own texture drawn from the style."""
        palette, patterns = ROLE_SOURCES[role]
        if pattern is None:
            if patterns is None:
                pattern = "metal" if role == "metal" else "paint"
            else:
                options = getattr(self.style, patterns)
                pattern = options[int(self.rng.integers(len(options)))]
        base = self._pick_color(palette)
        second = self._second_color(palette, base)
        tex = make_texture(pattern, base, second, self.rng, self.style.pattern_contrast)
        repeat = REPEAT_M[pattern] * self.style.pattern_scale * float(self.rng.uniform(0.85, 1.2))
        return self._row(self._layer(tex), repeat, specular=GLOSS.get(role, 0.05))

    def shared(self, role: str, variant: int = 0) -> int:
        """The scene's ``variant``-th material of ``role``, made on first use."""
        key = (role, variant)
        if key not in self._shared:
            self._shared[key] = self.textured(role)
        return self._shared[key]

    def tinted(self, rgb, specular: float = 0.1, emissive: float = 0.0, shadow: bool = True) -> int:
        """A plain material of one colour (books, props, screens), sharing one texture layer."""
        if self._plain_layer is None:
            grey = np.full(3, 1.0, np.float32)
            self._plain_layer = self._layer(make_texture("plain", grey, grey, self.rng, 0.5))
        return self._row(
            self._plain_layer, 1.0, tuple(np.clip(rgb, 0, 4)), specular, emissive, shadow
        )

    def cardboard(self) -> int:
        if ("cardboard", 0) not in self._shared:
            brown = self.jitter((0.66, 0.50, 0.32))
            self._shared[("cardboard", 0)] = self.special("cardboard", brown, brown)
        return self._shared[("cardboard", 0)]

    def accent(self) -> int:
        return self.tinted(self._pick_color("accent_colors"), specular=0.15)

    def special(
        self,
        pattern: str,
        base,
        second,
        specular: float = 0.05,
        emissive: float = 0.0,
        shadow: bool = True,
    ) -> int:
        """A material with a fixed pattern (window view, painting, cardboard, leaves)."""
        tex = make_texture(pattern, np.asarray(base), np.asarray(second), self.rng, 0.6)
        return self._row(
            self._layer(tex),
            REPEAT_M[pattern],
            specular=specular,
            emissive=emissive,
            casts_shadow=shadow,
        )

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """(L, 256, 256, 3) uint8 texture layers and the (M, 3, 4) float32 material table."""
        return np.stack(self.layers), np.stack(self.rows)

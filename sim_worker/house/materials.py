"""Materials of a house: home-like palettes per material kind, jittered per house; the ones every room shares."""

from __future__ import annotations

import numpy as np

from sim_worker.house.schema import Material

_WOOD = [(0.62, 0.45, 0.28), (0.50, 0.33, 0.20), (0.72, 0.56, 0.38), (0.40, 0.26, 0.16), (0.80, 0.66, 0.48), (0.55, 0.40, 0.30)]
_TILE = [(0.92, 0.92, 0.90), (0.80, 0.80, 0.78), (0.85, 0.78, 0.68), (0.55, 0.60, 0.65), (0.70, 0.82, 0.86), (0.35, 0.35, 0.38), (0.88, 0.84, 0.74)]
_PAINT = [(0.93, 0.92, 0.88), (0.90, 0.86, 0.78), (0.82, 0.88, 0.84), (0.80, 0.85, 0.92), (0.95, 0.88, 0.80), (0.88, 0.80, 0.82), (0.75, 0.78, 0.70), (0.97, 0.96, 0.94)]
_PAPER = [((0.90, 0.85, 0.72), (0.65, 0.50, 0.30)), ((0.80, 0.86, 0.90), (0.40, 0.50, 0.65)), ((0.92, 0.90, 0.86), (0.55, 0.25, 0.25)), ((0.75, 0.82, 0.70), (0.35, 0.45, 0.30)), ((0.95, 0.93, 0.88), (0.30, 0.30, 0.35))]
_CARPET = [(0.55, 0.50, 0.45), (0.40, 0.42, 0.50), (0.60, 0.35, 0.30), (0.70, 0.66, 0.58), (0.35, 0.45, 0.40)]
_STONE = [(0.75, 0.72, 0.66), (0.60, 0.58, 0.55), (0.82, 0.78, 0.70)]
_FABRIC = [(0.30, 0.35, 0.50), (0.55, 0.25, 0.22), (0.45, 0.50, 0.42), (0.70, 0.65, 0.55), (0.25, 0.25, 0.28), (0.60, 0.55, 0.35)]

FLOOR_KINDS = {  # the floor materials a room kind draws from
    "living": ("wood", "carpet", "wood"),
    "kitchen": ("tiles", "stone", "tiles"),
    "bedroom": ("carpet", "wood"),
    "bath": ("tiles",),
    "office": ("wood", "carpet"),
    "dining": ("wood", "stone"),
    "corridor": ("wood", "tiles", "stone"),
}


class Materials:
    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.table: dict[str, Material] = {}

    def _jitter(self, rgb: tuple[float, float, float], amount: float = 0.04) -> list[float]:
        return [round(float(np.clip(c + self.rng.uniform(-amount, amount), 0.0, 1.0)), 3) for c in rgb]

    def add(self, name: str, kind: str, color: list[float], accent: list[float], scale: float) -> str:
        if name not in self.table:
            seed = int(self.rng.integers(0, 2**31 - 1))
            self.table[name] = Material(kind=kind, color=color, accent=accent, scale=round(scale, 3), seed=seed)
        return name

    def pick(self, name: str, kind: str) -> str:
        """A material of `kind` with a home-like palette."""
        if name in self.table:
            return name
        r = self.rng
        if kind == "wood":
            c = self._jitter(_WOOD[r.integers(len(_WOOD))])
            return self.add(name, kind, c, [round(v * 0.7, 3) for v in c], float(r.uniform(0.8, 1.2)))
        if kind == "tiles":
            c = self._jitter(_TILE[r.integers(len(_TILE))], 0.02)
            g = [0.35, 0.35, 0.35] if sum(c) > 1.8 and r.random() < 0.5 else [0.85, 0.85, 0.82]
            return self.add(name, kind, c, g, float(r.uniform(0.7, 1.5)))
        if kind == "carpet":
            c = self._jitter(_CARPET[r.integers(len(_CARPET))])
            return self.add(name, kind, c, [min(1.0, v * 1.3) for v in c], 1.0)
        if kind == "stone":
            c = self._jitter(_STONE[r.integers(len(_STONE))])
            return self.add(name, kind, c, [0.45, 0.43, 0.40], float(r.uniform(0.4, 0.7)))
        if kind == "paint":
            return self.add(name, kind, self._jitter(_PAINT[r.integers(len(_PAINT))], 0.02), [0.5, 0.5, 0.5], 0.5)
        if kind == "wallpaper":
            base, ink = _PAPER[r.integers(len(_PAPER))]
            return self.add(name, kind, self._jitter(base, 0.02), self._jitter(ink), float(r.uniform(1.0, 2.0)))
        if kind == "fabric":
            c = self._jitter(_FABRIC[r.integers(len(_FABRIC))])
            return self.add(name, kind, c, [min(1.0, v * 1.25) for v in c], 2.0)
        if kind == "books":
            return self.add(name, kind, self._jitter(_WOOD[r.integers(len(_WOOD))]), self._jitter(_WOOD[r.integers(len(_WOOD))]), 1.0)
        if kind == "picture":
            frame = self._jitter(_WOOD[r.integers(len(_WOOD))] if r.random() < 0.6 else (0.1, 0.1, 0.1))
            return self.add(name, kind, [0.5, 0.5, 0.5], frame, 1.0)
        raise ValueError(f"no palette for material kind {kind!r}")


def house_materials(m: Materials) -> None:
    """Materials every room shares: real homes repeat these, and so do matching failures."""
    m.add("ceiling", "paint", m._jitter((0.95, 0.95, 0.93), 0.02), [0.5, 0.5, 0.5], 0.5)
    m.add("door_frame", "plain", m._jitter((0.93, 0.92, 0.88), 0.03), [0.5, 0.5, 0.5], 1.0)
    m.pick("door_leaf", "wood")
    m.add("ceramic", "plain", [0.95, 0.95, 0.95], [0.5, 0.5, 0.5], 1.0)
    m.add("steel", "metal", [0.75, 0.76, 0.78], [0.5, 0.5, 0.5], 1.0)
    m.add("screen", "plain", [0.06, 0.06, 0.07], [0.5, 0.5, 0.5], 1.0)
    m.add("terracotta", "plain", [0.68, 0.36, 0.24], [0.5, 0.5, 0.5], 1.0)
    m.add("leaves", "fabric", [0.22, 0.45, 0.20], [0.35, 0.60, 0.25], 3.0)
    m.add("cardboard", "plain", [0.70, 0.55, 0.38], [0.5, 0.5, 0.5], 1.0)
    m.add("glass", "plain", [0.70, 0.82, 0.92], [0.5, 0.5, 0.5], 1.0)
    m.add("window_frame", "plain", [0.96, 0.96, 0.96], [0.5, 0.5, 0.5], 1.0)
    m.add("lamp", "plain", [1.0, 0.98, 0.90], [0.5, 0.5, 0.5], 1.0)

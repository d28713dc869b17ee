"""Procedural houses in the manner of the Gibson test scenes.

A house is 3 to 8 rectangular rooms of 2.5 to 7 m, laid out either along a corridor ("spine") or by
recursive subdivision of a rectangular footprint ("bsp"). Rooms that share a wall are joined by doorways
(0.8 to 1.0 m gaps) along a random spanning tree plus a few extra loops, so every room is reachable.

Each room's walls are a lining of half the wall thickness on its own side of the shared wall line, so the
two faces of an interior wall can carry the two rooms' materials. Furniture is placed against walls or in
the open and accepted only if it overlaps nothing, keeps a clear zone in front of every doorway, and
leaves the room's free floor (inflated by the body radius plus a margin) one connected piece.

Appearance is meant to help keypoint matching and to fail the way real homes do: distinct floor and wall
materials per room, pictures, wall shelves and windows, but also one ceiling material everywhere, identical
door frames and door leaves, bare rooms, and now and then two look-alike rooms sharing their materials and
furnishing seed.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from sim_worker.house.schema import Door, House, HouseObject, Material, Room, Wall

ROOM_MIN_M = 2.5
ROOM_MAX_M = 7.0
ROOMS_MIN = 3
ROOMS_MAX = 8
DOOR_MIN_M = 0.8
DOOR_MAX_M = 1.0
LINING_M = 0.06  # each room's half of a wall; interior walls are 2 x LINING_M thick
DOOR_HEIGHT_M = 2.1
DOOR_CLEAR_DEPTH_M = 1.0  # nothing that blocks motion stands this close in front of a doorway
BODY_RADIUS_M = 0.1
CLEARANCE_MARGIN_M = 0.05  # the generator's connectivity check inflates obstacles by radius + margin
GRID_M = 0.05
SPLITS = ("train", "val", "test", "custom")

_WOOD = [(0.62, 0.45, 0.28), (0.50, 0.33, 0.20), (0.72, 0.56, 0.38), (0.40, 0.26, 0.16), (0.80, 0.66, 0.48), (0.55, 0.40, 0.30)]
_TILE = [(0.92, 0.92, 0.90), (0.80, 0.80, 0.78), (0.85, 0.78, 0.68), (0.55, 0.60, 0.65), (0.70, 0.82, 0.86), (0.35, 0.35, 0.38), (0.88, 0.84, 0.74)]
_PAINT = [(0.93, 0.92, 0.88), (0.90, 0.86, 0.78), (0.82, 0.88, 0.84), (0.80, 0.85, 0.92), (0.95, 0.88, 0.80), (0.88, 0.80, 0.82), (0.75, 0.78, 0.70), (0.97, 0.96, 0.94)]
_PAPER = [((0.90, 0.85, 0.72), (0.65, 0.50, 0.30)), ((0.80, 0.86, 0.90), (0.40, 0.50, 0.65)), ((0.92, 0.90, 0.86), (0.55, 0.25, 0.25)), ((0.75, 0.82, 0.70), (0.35, 0.45, 0.30)), ((0.95, 0.93, 0.88), (0.30, 0.30, 0.35))]
_CARPET = [(0.55, 0.50, 0.45), (0.40, 0.42, 0.50), (0.60, 0.35, 0.30), (0.70, 0.66, 0.58), (0.35, 0.45, 0.40)]
_STONE = [(0.75, 0.72, 0.66), (0.60, 0.58, 0.55), (0.82, 0.78, 0.70)]
_FABRIC = [(0.30, 0.35, 0.50), (0.55, 0.25, 0.22), (0.45, 0.50, 0.42), (0.70, 0.65, 0.55), (0.25, 0.25, 0.28), (0.60, 0.55, 0.35)]

_FLOOR_KINDS = {
    "living": ("wood", "carpet", "wood"),
    "kitchen": ("tiles", "stone", "tiles"),
    "bedroom": ("carpet", "wood"),
    "bath": ("tiles",),
    "office": ("wood", "carpet"),
    "dining": ("wood", "stone"),
    "corridor": ("wood", "tiles", "stone"),
}
_KIND_ORDER = ("living", "kitchen", "bedroom", "bedroom", "office", "dining", "bedroom", "office")


@dataclass
class _Rect:
    x0: float
    y0: float
    x1: float
    y1: float

    @property
    def w(self) -> float:
        return self.x1 - self.x0

    @property
    def h(self) -> float:
        return self.y1 - self.y0


@dataclass
class _Part:
    """One box or cylinder of a furniture item, in the item's frame (x = front, y = left)."""

    name: str
    kind: str
    dx: float
    dy: float
    z: float
    sx: float
    sy: float
    sz: float
    material: str
    faces: dict[str, str] = field(default_factory=dict)


@dataclass
class _DoorPlan:
    a: int
    b: int
    vertical: bool  # wall line is x = coord (True) or y = coord (False)
    coord: float
    centre: float  # along the wall line
    width: float


@dataclass
class _Edge:
    """A room edge: the wall line, its along-wall range, and the inward normal."""

    name: str
    line: float
    lo: float
    hi: float
    normal: tuple[float, float]

    @property
    def vertical(self) -> bool:
        return self.name in ("W", "E")

    @property
    def face(self) -> float:
        """Coordinate of the lining's room-side face."""
        return self.line + (self.normal[0] + self.normal[1]) * LINING_M

    def point(self, s: float, depth: float) -> tuple[float, float]:
        """World point at along-wall s, `depth` metres into the room from the face."""
        d = self.face + (self.normal[0] + self.normal[1]) * depth
        return (d, s) if self.vertical else (s, d)

    @property
    def yaw(self) -> float:
        return math.atan2(self.normal[1], self.normal[0])


def _edges(r: _Rect) -> list[_Edge]:
    return [
        _Edge("W", r.x0, r.y0, r.y1, (1.0, 0.0)),
        _Edge("E", r.x1, r.y0, r.y1, (-1.0, 0.0)),
        _Edge("S", r.y0, r.x0, r.x1, (0.0, 1.0)),
        _Edge("N", r.y1, r.x0, r.x1, (0.0, -1.0)),
    ]


# --- layout -----------------------------------------------------------------------------------------------


def _partition(rng: np.random.Generator, total: float, k: int) -> list[float] | None:
    """Split `total` into k lengths within the room size limits, rounded to 5 cm."""
    if not (k * ROOM_MIN_M <= total <= k * ROOM_MAX_M):
        return None
    for _ in range(50):
        w = rng.dirichlet(np.full(k, 4.0)) * total
        w = np.round(w / 0.05) * 0.05
        w[-1] = round(total - w[:-1].sum(), 2)
        if np.all(w >= ROOM_MIN_M) and np.all(w <= ROOM_MAX_M):
            return [float(v) for v in w]
    return None


def _spine_layout(rng: np.random.Generator, n: int) -> tuple[list[_Rect], int] | None:
    """n - 1 rooms on both sides of a corridor along x (n rectangles in all); returns them and the corridor's index."""
    n -= 1
    top = (n + 1) // 2 if rng.random() < 0.5 else n // 2
    top = max(1, min(n - 1, top))
    bottom = n - top
    lo = max(top, bottom) * ROOM_MIN_M
    hi = min(top, bottom) * ROOM_MAX_M
    if lo > hi:
        return None
    length = round(float(rng.uniform(lo, min(hi, lo + max(top, bottom) * 2.5))) / 0.05) * 0.05
    wt, wb = _partition(rng, length, top), _partition(rng, length, bottom)
    if wt is None or wb is None:
        return None
    cw = round(float(rng.uniform(1.2, 1.6)) / 0.05) * 0.05
    db = round(float(rng.uniform(3.0, 5.5)) / 0.05) * 0.05
    dt = round(float(rng.uniform(3.0, 5.5)) / 0.05) * 0.05
    rects: list[_Rect] = []
    x = 0.0
    for w in wb:
        rects.append(_Rect(x, 0.0, x + w, db))
        x += w
    corridor = _Rect(0.0, db, length, db + cw)
    x = 0.0
    for w in wt:
        rects.append(_Rect(x, db + cw, x + w, db + cw + dt))
        x += w
    rects.append(corridor)
    return rects, len(rects) - 1


def _bsp(rng: np.random.Generator, r: _Rect, k: int) -> list[_Rect] | None:
    if k == 1:
        ok = ROOM_MIN_M <= r.w <= ROOM_MAX_M and ROOM_MIN_M <= r.h <= ROOM_MAX_M
        return [r] if ok else None
    k1 = int(rng.integers(1, k)) if k > 2 else 1
    along_x = r.w >= r.h if abs(r.w - r.h) > 1.0 else bool(rng.random() < 0.5)
    span = r.w if along_x else r.h
    cut = round(float(span * (k1 / k + rng.uniform(-0.08, 0.08))) / 0.05) * 0.05
    if along_x:
        a, b = _Rect(r.x0, r.y0, r.x0 + cut, r.y1), _Rect(r.x0 + cut, r.y0, r.x1, r.y1)
    else:
        a, b = _Rect(r.x0, r.y0, r.x1, r.y0 + cut), _Rect(r.x0, r.y0 + cut, r.x1, r.y1)
    left = _bsp(rng, a, k1)
    right = _bsp(rng, b, k - k1) if left is not None else None
    return None if right is None else left + right


def _bsp_layout(rng: np.random.Generator, n: int) -> list[_Rect] | None:
    area = n * float(rng.uniform(12.0, 26.0))
    aspect = float(rng.uniform(1.0, 1.8))
    w = round(math.sqrt(area * aspect) / 0.05) * 0.05
    h = round(area / w / 0.05) * 0.05
    return _bsp(rng, _Rect(0.0, 0.0, w, h), n)


def _shared(a: _Rect, b: _Rect) -> tuple[bool, float, float, float] | None:
    """The wall two rooms share: (vertical, line coordinate, lo, hi), or None."""
    eps = 1e-6
    for vertical, la, lb in ((True, a.x1, b.x0), (True, a.x0, b.x1), (False, a.y1, b.y0), (False, a.y0, b.y1)):
        if abs(la - lb) > eps:
            continue
        lo, hi = (max(a.y0, b.y0), min(a.y1, b.y1)) if vertical else (max(a.x0, b.x0), min(a.x1, b.x1))
        if hi - lo > eps:
            return vertical, la, lo, hi
    return None


def _plan_doors(rng: np.random.Generator, rects: list[_Rect], corridor: int | None) -> list[_DoorPlan] | None:
    need = DOOR_MAX_M + 2 * 0.45  # a doorway keeps 0.45 m of wall on both sides (frame, corner)
    cand: list[tuple[int, int, tuple[bool, float, float, float]]] = []
    for i in range(len(rects)):
        for j in range(i + 1, len(rects)):
            s = _shared(rects[i], rects[j])
            if s is not None and s[3] - s[2] >= need:
                cand.append((i, j, s))
    order = rng.permutation(len(cand))
    if corridor is not None:  # corridor doors first, so that every room opens onto the corridor
        order = sorted(order, key=lambda k: 0 if corridor in cand[k][:2] else 1)
    parent = list(range(len(rects)))

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    chosen: list[int] = []
    for k in order:
        i, j, _ = cand[k]
        if find(i) != find(j):
            parent[find(i)] = find(j)
            chosen.append(int(k))
    if len({find(i) for i in range(len(rects))}) != 1:
        return None
    extra = [int(k) for k in order if int(k) not in chosen]
    for k in extra[: int(rng.integers(0, 3))]:
        if rng.random() < 0.5:
            chosen.append(k)
    doors = []
    for k in sorted(chosen):
        i, j, (vertical, line, lo, hi) = cand[k]
        width = round(float(rng.uniform(DOOR_MIN_M, DOOR_MAX_M)) / 0.05) * 0.05
        margin = 0.45 + width / 2
        centre = round(float(rng.uniform(lo + margin, hi - margin)) / 0.05) * 0.05
        doors.append(_DoorPlan(i, j, vertical, line, centre, width))
    return doors


# --- materials ----------------------------------------------------------------------------------------------


class _Materials:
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


def _house_materials(m: _Materials) -> None:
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


# --- furniture catalogue --------------------------------------------------------------------------------------


def _box(name: str, dx: float, dy: float, z: float, sx: float, sy: float, sz: float, mat: str, **faces: str) -> _Part:
    return _Part(name, "box", dx, dy, z, sx, sy, sz, mat, dict(faces))


def _cyl(name: str, dx: float, dy: float, z: float, d: float, sz: float, mat: str) -> _Part:
    return _Part(name, "cylinder", dx, dy, z, d, d, sz, mat)


def _item(kind: str, r: np.random.Generator, style: str, mats: _Materials) -> list[_Part]:
    """Parts of one furniture item of `kind`, sized at random."""
    wood = mats.pick(f"{style}_wood", "wood")
    if kind == "sofa":
        fab, w = mats.pick(f"{style}_fabric", "fabric"), float(r.uniform(1.6, 2.3))
        return [_box("sofa", 0.05, 0, 0, 0.8, w, 0.42, fab), _box("sofa_back", -0.35, 0, 0, 0.2, w, 0.85, fab),
                _box("sofa_arm", 0.0, w / 2 - 0.08, 0, 0.9, 0.16, 0.6, fab), _box("sofa_arm", 0.0, -w / 2 + 0.08, 0, 0.9, 0.16, 0.6, fab)]
    if kind == "armchair":
        fab = mats.pick(f"{style}_fabric", "fabric")
        return [_box("armchair", 0.05, 0, 0, 0.7, 0.8, 0.42, fab), _box("armchair_back", -0.3, 0, 0, 0.16, 0.8, 0.8, fab)]
    if kind == "bed":
        w, length = float(r.choice([0.9, 1.4, 1.6, 1.8])), 2.0
        bedding = mats.pick(f"{style}_bedding", "fabric")
        return [_box("bed", 0, 0, 0, length, w, 0.3, wood), _box("mattress", 0.03, 0, 0.3, length - 0.1, w - 0.06, 0.22, bedding),
                _box("headboard", -length / 2 + 0.03, 0, 0, 0.06, w + 0.04, 1.0, wood),
                _box("pillow", -length / 2 + 0.3, 0, 0.52, 0.35, max(0.5, w - 0.3), 0.12, "ceramic")]
    if kind == "wardrobe":
        return [_box("wardrobe", 0, 0, 0, 0.6, float(r.uniform(0.9, 1.8)), 2.0, wood)]
    if kind == "bookcase":
        books = mats.pick(f"{style}_books", "books")
        return [_box("bookcase", 0, 0, 0, 0.35, float(r.uniform(0.7, 1.3)), float(r.uniform(1.6, 2.0)), wood, front=books)]
    if kind == "tv":
        w = float(r.uniform(1.2, 1.8))
        return [_box("tv_stand", 0, 0, 0, 0.45, w, 0.5, wood), _box("tv", -0.1, 0, 0.5, 0.06, min(w - 0.2, 1.3), 0.65, "screen")]
    if kind == "counter":
        top = mats.pick(f"{style}_counter", "stone")
        cab = mats.pick(f"{style}_cabinet", "wood" if r.random() < 0.5 else "paint")
        w = float(r.uniform(1.2, 2.8))
        return [_box("counter", 0, 0, 0, 0.6, w, 0.9, cab, top=top), _box("wall_cabinet", -0.125, 0, 1.55, 0.35, w, 0.7, cab)]
    if kind == "fridge":
        return [_box("fridge", 0, 0, 0, 0.7, 0.7, 1.85, "steel")]
    if kind == "dining":
        tw, td = float(r.uniform(1.2, 1.8)), 0.9
        parts = [_box("table", 0, 0, 0.72, td, tw, 0.04, wood)]
        for sx in (-1, 1):
            for sy in (-1, 1):
                parts.append(_box("table_leg", sx * (td / 2 - 0.05), sy * (tw / 2 - 0.05), 0, 0.06, 0.06, 0.72, wood))
            for cy in (-tw / 4, tw / 4):
                cx = sx * (td / 2 + 0.2)
                parts.append(_box("chair", cx, cy, 0, 0.42, 0.42, 0.45, wood))
                parts.append(_box("chair_back", cx + sx * 0.19, cy, 0.45, 0.04, 0.42, 0.45, wood))
        return parts
    if kind == "coffee_table":
        return [_box("coffee_table", 0, 0, 0, 0.55, float(r.uniform(0.8, 1.2)), 0.42, wood)]
    if kind == "desk":
        w = float(r.uniform(1.0, 1.6))
        fab = mats.pick(f"{style}_fabric", "fabric")
        return [_box("desk", 0, 0, 0.72, 0.65, w, 0.04, wood), _box("desk_side", 0, w / 2 - 0.02, 0, 0.65, 0.04, 0.72, wood),
                _box("desk_side", 0, -w / 2 + 0.02, 0, 0.65, 0.04, 0.72, wood),
                _box("chair", 0.55, 0, 0, 0.45, 0.45, 0.46, fab), _box("chair_back", 0.76, 0, 0.46, 0.05, 0.45, 0.45, fab)]
    if kind == "nightstand":
        return [_box("nightstand", 0, 0, 0, 0.4, 0.45, 0.55, wood), _cyl("lamp", 0, 0, 0.55, 0.22, 0.35, "lamp")]
    if kind == "plant":
        d = float(r.uniform(0.45, 0.8))
        return [_cyl("pot", 0, 0, 0, 0.35, 0.4, "terracotta"), _cyl("plant", 0, 0, 0.4, d, float(r.uniform(0.5, 1.1)), "leaves")]
    if kind == "tub":
        return [_box("bathtub", 0, 0, 0, 0.75, 1.6, 0.55, "ceramic")]
    if kind == "toilet":
        return [_box("toilet", 0.08, 0, 0, 0.5, 0.4, 0.4, "ceramic"), _box("toilet_tank", -0.2, 0, 0, 0.18, 0.42, 0.8, "ceramic")]
    if kind == "sink":
        return [_box("sink", 0, 0, 0, 0.5, 0.8, 0.85, "ceramic", top="steel"), _box("mirror", -0.24, 0, 1.15, 0.02, 0.6, 0.7, "steel")]
    if kind == "sideboard":
        return [_box("sideboard", 0, 0, 0, 0.45, float(r.uniform(1.2, 2.0)), 0.85, wood)]
    if kind == "console":
        return [_box("console", 0, 0, 0, 0.35, float(r.uniform(0.8, 1.2)), 0.8, wood)]
    if kind == "boxes":
        s = float(r.uniform(0.3, 0.6))
        parts = [_box("box", 0, 0, 0, s, s * float(r.uniform(0.7, 1.3)), float(r.uniform(0.25, 0.5)), "cardboard")]
        if r.random() < 0.5:
            parts.append(_box("box", 0, 0, parts[0].sz, s * 0.8, s * 0.7, float(r.uniform(0.2, 0.4)), "cardboard"))
        return parts
    raise ValueError(f"unknown furniture kind {kind!r}")


# (kind, placement, probability, max count); placement: wall, centre, corner
_RECIPES: dict[str, list[tuple[str, str, float, int]]] = {
    "living": [("sofa", "wall", 1.0, 1), ("tv", "wall", 0.8, 1), ("coffee_table", "centre", 0.8, 1), ("armchair", "wall", 0.7, 2),
               ("bookcase", "wall", 0.6, 2), ("plant", "corner", 0.8, 2), ("sideboard", "wall", 0.3, 1), ("boxes", "wall", 0.3, 1)],
    "kitchen": [("counter", "wall", 1.0, 3), ("fridge", "wall", 0.9, 1), ("dining", "centre", 0.5, 1), ("plant", "corner", 0.3, 1),
                ("boxes", "wall", 0.4, 1)],
    "bedroom": [("bed", "wall", 1.0, 1), ("nightstand", "wall", 0.8, 2), ("wardrobe", "wall", 0.8, 1), ("desk", "wall", 0.4, 1),
                ("bookcase", "wall", 0.3, 1), ("plant", "corner", 0.3, 1), ("boxes", "wall", 0.4, 2)],
    "bath": [("tub", "wall", 0.9, 1), ("toilet", "wall", 1.0, 1), ("sink", "wall", 1.0, 1), ("plant", "corner", 0.2, 1)],
    "office": [("desk", "wall", 1.0, 2), ("bookcase", "wall", 0.9, 3), ("plant", "corner", 0.5, 1), ("boxes", "wall", 0.6, 3),
               ("console", "wall", 0.3, 1)],
    "dining": [("dining", "centre", 1.0, 1), ("sideboard", "wall", 0.8, 1), ("bookcase", "wall", 0.3, 1), ("plant", "corner", 0.7, 2)],
    "corridor": [("plant", "corner", 0.5, 1), ("console", "wall", 0.4, 1), ("boxes", "wall", 0.2, 1)],
}


# --- placement ----------------------------------------------------------------------------------------------------


@dataclass
class _Placed:
    obj: HouseObject
    aabb: tuple[float, float, float, float, float, float]  # x0, y0, z0, x1, y1, z1


def _aabb(o: HouseObject) -> tuple[float, float, float, float, float, float]:
    fp = o.footprint()
    return (float(fp[:, 0].min()), float(fp[:, 1].min()), o.position[2],
            float(fp[:, 0].max()), float(fp[:, 1].max()), o.position[2] + o.size[2])


def _overlap(a: tuple[float, ...], b: tuple[float, ...], margin: float) -> bool:
    return all(a[k] < b[k + 3] + margin and b[k] < a[k + 3] + margin for k in range(3))


class _RoomFurnisher:
    """Places items in one room, keeping doorways clear and the free floor connected."""

    def __init__(self, name: str, rect: _Rect, doors: list[tuple[_Edge, float, float]]) -> None:
        self.name = name
        self.rect = rect
        self.inner = _Rect(rect.x0 + LINING_M, rect.y0 + LINING_M, rect.x1 - LINING_M, rect.y1 - LINING_M)
        self.doors = doors  # (edge, centre, width)
        self.placed: list[_Placed] = []
        self.clear: list[tuple[float, ...]] = []
        self.door_points: list[tuple[float, float]] = []
        for e, c, w in doors:
            a = e.point(c - w / 2 - 0.15, 0.0)
            b = e.point(c + w / 2 + 0.15, DOOR_CLEAR_DEPTH_M)
            self.clear.append((min(a[0], b[0]), min(a[1], b[1]), 0.0, max(a[0], b[0]), max(a[1], b[1]), 2.0))
            self.door_points.append(e.point(c, 0.3))
        self.nx = int(math.ceil(self.inner.w / GRID_M))
        self.ny = int(math.ceil(self.inner.h / GRID_M))

    def _free_ok(self, extra: list[_Placed]) -> bool:
        occ = np.zeros((self.ny, self.nx), dtype=bool)
        for p in self.placed + extra:
            if not p.obj.blocks_motion:
                continue
            x0, y0, _, x1, y1, _ = p.aabb
            i0 = max(0, int(math.floor((y0 - self.inner.y0) / GRID_M)))
            i1 = min(self.ny, int(math.ceil((y1 - self.inner.y0) / GRID_M)))
            j0 = max(0, int(math.floor((x0 - self.inner.x0) / GRID_M)))
            j1 = min(self.nx, int(math.ceil((x1 - self.inner.x0) / GRID_M)))
            occ[i0:i1, j0:j1] = True
        padded = np.pad(occ, 1, constant_values=True)
        clearance = ndimage.distance_transform_edt(~padded)[1:-1, 1:-1] * GRID_M - GRID_M / 2
        free = clearance >= BODY_RADIUS_M + CLEARANCE_MARGIN_M
        labels, count = ndimage.label(free)
        door_labels = set()
        for x, y in self.door_points:
            i = min(self.ny - 1, int((y - self.inner.y0) / GRID_M))
            j = min(self.nx - 1, int((x - self.inner.x0) / GRID_M))
            door_labels.add(int(labels[i, j]))
        if 0 in door_labels or len(door_labels) != 1:
            return False
        sizes = np.bincount(labels.ravel(), minlength=count + 1)
        main = door_labels.pop()
        others = [s for k, s in enumerate(sizes) if k not in (0, main)]
        pocket_cells = int(0.3 / GRID_M**2)  # unreachable pockets of up to 0.3 m2 behind furniture are tolerated
        return all(s <= pocket_cells for s in others) and sizes[main] * GRID_M**2 >= 0.35 * self.inner.w * self.inner.h

    def try_add(self, objs: list[HouseObject], check_free: bool = True, check_clear: bool = True) -> bool:
        cand = [_Placed(o, _aabb(o)) for o in objs]
        for p in cand:
            x0, y0, _, x1, y1, _ = p.aabb
            if x0 < self.inner.x0 - 1e-6 or y0 < self.inner.y0 - 1e-6 or x1 > self.inner.x1 + 1e-6 or y1 > self.inner.y1 + 1e-6:
                return False
            if any(_overlap(p.aabb, q.aabb, 0.02) for q in self.placed):
                return False
            if check_clear and p.obj.blocks_motion and any(_overlap(p.aabb, c, 0.0) for c in self.clear):
                return False
        if check_free and any(p.obj.blocks_motion for p in cand) and not self._free_ok(cand):
            return False
        self.placed.extend(cand)
        return True

    def add_fixed(self, objs: list[HouseObject]) -> None:
        """Door frames and leaves: part of the building, placed before any furniture."""
        self.placed.extend(_Placed(o, _aabb(o)) for o in objs)


def _instantiate(parts: list[_Part], x: float, y: float, yaw: float) -> list[HouseObject]:
    c, s = math.cos(yaw), math.sin(yaw)
    out = []
    for p in parts:
        px, py = x + c * p.dx - s * p.dy, y + s * p.dx + c * p.dy
        out.append(HouseObject(name=p.name, kind=p.kind, position=[round(px, 4), round(py, 4), round(p.z, 4)],
                               size=[round(p.sx, 4), round(p.sy, 4), round(p.sz, 4)], yaw=round(yaw, 6) if p.kind == "box" else 0.0,
                               material=p.material, faces_material=dict(p.faces)))
    return out


def _normalise(parts: list[_Part]) -> tuple[list[_Part], float, float]:
    """Shift parts so the item's footprint is centred on its origin; returns (parts, depth, width)."""
    xs0 = min(p.dx - p.sx / 2 for p in parts)
    xs1 = max(p.dx + p.sx / 2 for p in parts)
    ys0 = min(p.dy - p.sy / 2 for p in parts)
    ys1 = max(p.dy + p.sy / 2 for p in parts)
    cx, cy = (xs0 + xs1) / 2, (ys0 + ys1) / 2
    for p in parts:
        p.dx -= cx
        p.dy -= cy
    return parts, xs1 - xs0, ys1 - ys0


def _furnish(f: _RoomFurnisher, kind: str, rng: np.random.Generator, style: str, mats: _Materials) -> None:
    edges = _edges(f.rect)
    for item_kind, placement, prob, count in _RECIPES[kind]:
        for _ in range(count):
            if rng.random() > prob:
                continue
            parts, depth, width = _normalise(_item(item_kind, rng, style, mats))
            for _attempt in range(12):
                if placement == "wall":
                    e = edges[int(rng.integers(4))]
                    lo, hi = e.lo + LINING_M + width / 2, e.hi - LINING_M - width / 2
                    if hi <= lo:
                        continue
                    s = float(rng.uniform(lo, hi))
                    x, y = e.point(s, depth / 2 + 0.01)
                    yaw = e.yaw
                    if item_kind == "boxes":
                        yaw += float(rng.uniform(-0.5, 0.5))
                        x, y = e.point(s, depth / 2 + 0.15)
                elif placement == "corner":
                    e = edges[int(rng.integers(4))]
                    end = e.lo + LINING_M + width / 2 + 0.05 if rng.random() < 0.5 else e.hi - LINING_M - width / 2 - 0.05
                    x, y = e.point(end, depth / 2 + 0.05)
                    yaw = 0.0
                else:
                    yaw = float(rng.choice([0.0, math.pi / 2]))
                    ext_x, ext_y = (depth, width) if yaw == 0.0 else (width, depth)
                    mx, my = ext_x / 2 + 0.7, ext_y / 2 + 0.7
                    if f.inner.w < 2 * mx or f.inner.h < 2 * my:
                        break
                    cx, cy = (f.inner.x0 + f.inner.x1) / 2, (f.inner.y0 + f.inner.y1) / 2
                    x = float(np.clip(cx + rng.normal(0, 0.4), f.inner.x0 + mx, f.inner.x1 - mx))
                    y = float(np.clip(cy + rng.normal(0, 0.4), f.inner.y0 + my, f.inner.y1 - my))
                if f.try_add(_instantiate(parts, x, y, yaw)):
                    break


def _decorate(f: _RoomFurnisher, rng: np.random.Generator, style: str, mats: _Materials, exterior: set[str],
              wall_height: float, pic_counter: list[int]) -> None:
    """Pictures, wall shelves and windows; some walls stay bare, as in real homes."""
    for e in _edges(f.rect):
        if e.name in exterior and rng.random() < 0.6:
            w, h = float(rng.uniform(0.8, 1.5)), float(rng.uniform(1.0, 1.3))
            lo, hi = e.lo + 0.3 + w / 2, e.hi - 0.3 - w / 2
            if hi > lo:
                s = float(rng.uniform(lo, hi))
                x0, y0 = e.point(s, 0.015)
                x1, y1 = e.point(s, 0.035)
                ok = f.try_add([
                    HouseObject(name="window_frame", position=[round(x0, 4), round(y0, 4), 0.9], size=[0.03, round(w, 3), round(h, 3)],
                                yaw=round(e.yaw, 6), material="window_frame"),
                    HouseObject(name="window", position=[round(x1, 4), round(y1, 4), 0.96], size=[0.01, round(w - 0.12, 3), round(h - 0.12, 3)],
                                yaw=round(e.yaw, 6), material="glass"),
                ], check_free=False)
                if ok:
                    continue
        roll = rng.random()
        if roll < 0.55:
            w, h = float(rng.uniform(0.35, 1.1)), float(rng.uniform(0.3, 0.75))
            lo, hi = e.lo + 0.2 + w / 2, e.hi - 0.2 - w / 2
            if hi <= lo:
                continue
            name = mats.pick(f"{style}_picture_{pic_counter[0]}", "picture")
            pic_counter[0] += 1
            for _ in range(6):
                s = float(rng.uniform(lo, hi))
                z = float(rng.uniform(1.0, 1.8 - h))
                x, y = e.point(s, 0.0125)
                obj = HouseObject(name="picture", position=[round(x, 4), round(y, 4), round(z, 4)], size=[0.025, round(w, 3), round(h, 3)],
                                  yaw=round(e.yaw, 6), material="door_frame", faces_material={"front": name})
                if f.try_add([obj], check_free=False):
                    break
        elif roll < 0.7:
            w = float(rng.uniform(0.6, 1.2))
            lo, hi = e.lo + 0.2 + w / 2, e.hi - 0.2 - w / 2
            if hi <= lo:
                continue
            wood = mats.pick(f"{style}_wood", "wood")
            s = float(rng.uniform(lo, hi))
            x, y = e.point(s, 0.11)
            shelf = [_box("wall_shelf", 0, 0, 1.55, 0.22, w, 0.03, wood)]
            k = int(rng.integers(2, 5))
            for i in range(k):
                dy = -w / 2 + (i + 0.5) * w / k + float(rng.uniform(-0.04, 0.04))
                shelf.append(_box("ornament", float(rng.uniform(-0.03, 0.03)), dy, 1.58, 0.1, 0.08, float(rng.uniform(0.08, 0.25)),
                                  ["ceramic", "terracotta", "steel", "cardboard"][int(rng.integers(4))]))
            f.try_add(_instantiate(shelf, x, y, e.yaw), check_free=False)
    # a ceiling lamp near the middle: something to see when looking up at a bare ceiling
    cx, cy = (f.inner.x0 + f.inner.x1) / 2, (f.inner.y0 + f.inner.y1) / 2
    f.try_add([HouseObject(name="ceiling_lamp", kind="cylinder", position=[round(cx, 4), round(cy, 4), round(wall_height - 0.05, 4)],
                           size=[0.4, 0.4, 0.05], material="lamp")], check_free=False)


# --- the house -----------------------------------------------------------------------------------------------------------


def _rng_for(name: str, seed: int, split: str) -> np.random.Generator:
    return np.random.default_rng([int(seed), zlib.crc32(name.encode()), SPLITS.index(split)])


def generate_house(name: str, seed: int, split: str = "custom") -> House:
    """A house drawn from (name, seed, split); the same arguments always give the same house."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {list(SPLITS)}, got {split!r}")
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    if not name:
        raise ValueError("house name must not be empty")
    rng = _rng_for(name, int(seed), split)
    for _ in range(500):
        n = int(rng.integers(ROOMS_MIN, ROOMS_MAX + 1))
        corridor: int | None = None
        if n >= 4 and rng.random() < 0.5:
            spine = _spine_layout(rng, n)
            if spine is None:
                continue
            rects, corridor = spine
        else:
            rects = _bsp_layout(rng, n)
            if rects is None:
                continue
        doors = _plan_doors(rng, rects, corridor)
        if doors is not None:
            break
    else:  # pragma: no cover - the layouts above succeed within a few tries
        raise RuntimeError(f"could not lay out house {name!r} (seed {seed})")
    return _build(name, int(seed), split, rng, rects, corridor, doors)


def _room_kinds(rects: list[_Rect], corridor: int | None) -> list[str]:
    kinds = ["corridor" if i == corridor else "" for i in range(len(rects))]
    rooms = sorted((i for i in range(len(rects)) if i != corridor), key=lambda i: (-rects[i].w * rects[i].h, i))
    if len(rooms) >= 4:
        kinds[rooms[-1]] = "bath"
        rooms = rooms[:-1]
    for k, i in enumerate(rooms):
        kinds[i] = _KIND_ORDER[k % len(_KIND_ORDER)]
    return kinds


def _build(name: str, seed: int, split: str, rng: np.random.Generator, rects: list[_Rect], corridor: int | None,
           doors: list[_DoorPlan]) -> House:
    mats = _Materials(rng)
    _house_materials(mats)
    wall_height = round(float(rng.uniform(2.5, 2.9)), 2)
    kinds = _room_kinds(rects, corridor)
    # Look-alike rooms: one room copies another's style (kind, materials, furnishing seed, pictures).
    twin: dict[int, int] = {}
    normal = [i for i in range(len(rects)) if i != corridor and kinds[i] != "bath"]
    if len(normal) >= 3 and rng.random() < 0.35:
        pairs = [(abs(rects[i].w - rects[j].w) + abs(rects[i].h - rects[j].h), i, j) for i in normal for j in normal if i < j]
        _, i, j = min(pairs)
        kinds[j] = kinds[i]
        twin[j] = i
    counts: dict[str, int] = {}
    names = []
    for k in kinds:
        names.append(f"{k}_{counts.get(k, 0)}")
        counts[k] = counts.get(k, 0) + 1
    style = [names[twin.get(i, i)] for i in range(len(rects))]
    style_seed = {s: int(rng.integers(0, 2**31 - 1)) for s in dict.fromkeys(style)}

    floors, walls_m = [], []
    for i, k in enumerate(kinds):
        options = _FLOOR_KINDS[k]
        floors.append(mats.pick(f"{style[i]}_floor", options[int(rng.integers(len(options)))]))
        wall_kind = "tiles" if k == "bath" else ("paint" if rng.random() < 0.55 else "wallpaper")
        walls_m.append(mats.pick(f"{style[i]}_walls", wall_kind))

    rooms = [Room(name=names[i], kind=kinds[i], min=[rects[i].x0, rects[i].y0], max=[rects[i].x1, rects[i].y1], floor=floors[i],
                  ceiling="ceiling") for i in range(len(rects))]

    # Doorways per room edge, then the walls as linings with gaps.
    room_doors: list[list[tuple[_Edge, float, float]]] = [[] for _ in rects]
    door_models: list[Door] = []
    for d in doors:
        for i in (d.a, d.b):
            for e in _edges(rects[i]):
                if e.vertical == d.vertical and abs(e.line - d.coord) < 1e-6 and e.lo < d.centre < e.hi:
                    room_doors[i].append((e, d.centre, d.width))
        pos = [d.coord, d.centre] if d.vertical else [d.centre, d.coord]
        door_models.append(Door(position=[round(pos[0], 4), round(pos[1], 4)], width=round(d.width, 4),
                                yaw=round(math.pi / 2 if d.vertical else 0.0, 6), rooms=[names[d.a], names[d.b]],
                                frame_material="door_frame"))

    walls: list[Wall] = []
    for i, r in enumerate(rects):
        for e in _edges(r):
            lo, hi = (e.lo, e.hi) if e.vertical else (e.lo + LINING_M, e.hi - LINING_M)
            gaps = sorted((c - w / 2, c + w / 2) for ed, c, w in room_doors[i] if ed.name == e.name)
            pieces, cur = [], lo
            for g0, g1 in gaps:
                pieces.append((cur, g0))
                cur = g1
            pieces.append((cur, hi))
            centre = e.line + (e.normal[0] + e.normal[1]) * LINING_M / 2
            for a, b in pieces:
                if b - a < 0.02:
                    continue
                start, end = ([centre, a], [centre, b]) if e.vertical else ([a, centre], [b, centre])
                walls.append(Wall(start=[round(v, 4) for v in start], end=[round(v, 4) for v in end], thickness=LINING_M,
                                  material=walls_m[i]))

    furnishers = [_RoomFurnisher(names[i], rects[i], room_doors[i]) for i in range(len(rects))]
    objects: list[HouseObject] = []
    leaf_rng = np.random.default_rng(rng.integers(0, 2**31 - 1))
    for d in doors:
        objects += _door_parts(d, rects, walls_m, furnishers, leaf_rng, wall_height)

    xmin, ymin = min(r.x0 for r in rects), min(r.y0 for r in rects)
    xmax, ymax = max(r.x1 for r in rects), max(r.y1 for r in rects)
    pic_counter: dict[str, list[int]] = {}
    for i, f in enumerate(furnishers):
        # the style's own generator: look-alike rooms draw the same furniture and pictures
        room_rng = np.random.default_rng([style_seed[style[i]], 1])
        _furnish(f, kinds[i], room_rng, style[i], mats)
        exterior = {e.name for e in _edges(rects[i]) if abs(e.line - {"W": xmin, "E": xmax, "S": ymin, "N": ymax}[e.name]) < 1e-6}
        bare = room_rng.random() < 0.2
        if not bare:
            _decorate(f, room_rng, style[i], mats, exterior, wall_height, pic_counter.setdefault(style[i], [0]))
        objects += [p.obj for p in f.placed if p.obj.name not in _DOOR_PART_NAMES]

    return House(name=name, split=split, seed=seed, wall_height=wall_height, materials=dict(mats.table), rooms=rooms,
                 walls=walls, doors=door_models, objects=objects)


_DOOR_PART_NAMES = {"door_jamb", "door_head", "lintel", "door_leaf"}


def _door_parts(d: _DoorPlan, rects: list[_Rect], walls_m: list[str], furnishers: list[_RoomFurnisher], rng: np.random.Generator,
                wall_height: float) -> list[HouseObject]:
    """Frame (identical for every door), the wall above the opening, and sometimes an open door leaf."""
    yaw = math.pi / 2 if d.vertical else 0.0

    def at(s: float, off: float) -> tuple[float, float]:
        return (d.coord + off, s) if d.vertical else (s, d.coord + off)

    parts: list[HouseObject] = []
    frame_t = 2 * LINING_M + 0.04
    for s in (d.centre - d.width / 2 - 0.025, d.centre + d.width / 2 + 0.025):
        x, y = at(s, 0.0)
        parts.append(HouseObject(name="door_jamb", position=[round(x, 4), round(y, 4), 0.0], size=[0.05, frame_t, DOOR_HEIGHT_M],
                                 yaw=yaw, material="door_frame"))
    x, y = at(d.centre, 0.0)
    parts.append(HouseObject(name="door_head", position=[round(x, 4), round(y, 4), DOOR_HEIGHT_M], size=[d.width + 0.1, frame_t, 0.06],
                             yaw=yaw, material="door_frame"))
    for i in (d.a, d.b):
        side = 1.0 if (rects[i].x0 if d.vertical else rects[i].y0) >= d.coord - 1e-6 else -1.0
        x, y = at(d.centre, side * LINING_M / 2)
        parts.append(HouseObject(name="lintel", position=[round(x, 4), round(y, 4), DOOR_HEIGHT_M],
                                 size=[d.width, LINING_M, round(wall_height - DOOR_HEIGHT_M, 4)], yaw=yaw, material=walls_m[i]))
    # frame parts belong to both rooms for overlap checks
    for i in (d.a, d.b):
        furnishers[i].add_fixed(parts)
    if rng.random() < 0.7:
        options = [(i, h) for i in (d.a, d.b) for h in (-1.0, 1.0)]
        rng.shuffle(options)
        for i, hinge in options:
            side = 1.0 if (rects[i].x0 if d.vertical else rects[i].y0) >= d.coord - 1e-6 else -1.0
            length = d.width - 0.02
            s = d.centre + hinge * (d.width / 2 + 0.08 + length / 2)
            x, y = at(s, side * (LINING_M + 0.045))
            leaf = HouseObject(name="door_leaf", position=[round(x, 4), round(y, 4), 0.0], size=[length, 0.04, 2.0], yaw=yaw,
                               material="door_leaf")
            if furnishers[i].try_add([leaf], check_clear=False):
                parts.append(leaf)
                break
    return parts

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

The steps are modules of their own: layout.py (rooms and doorways), materials.py (palettes), furniture.py (the
catalogue and recipes), placement.py (furnishing and decorating a room); this one builds the house from them.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass

import numpy as np

from sim_worker.house.layout import (  # noqa: F401  (ROOM_*, DOOR_*_M: the generator's documented limits)
    DOOR_MAX_M,
    DOOR_MIN_M,
    LINING_M,
    ROOM_MAX_M,
    ROOM_MIN_M,
    ROOMS_MAX,
    ROOMS_MIN,
    DoorPlan,
    Edge,
    Rect,
    bsp_layout,
    plan_doors,
    room_edges,
    spine_layout,
)
from services.episodes import HOUSE_SPLITS
from sim_worker.house.materials import FLOOR_KINDS, Materials, house_materials
from sim_worker.house.placement import (  # noqa: F401  (the clearances the generator keeps)
    BODY_RADIUS_M,
    CLEARANCE_MARGIN_M,
    DOOR_CLEAR_DEPTH_M,
    GRID_M,
    RoomFurnisher,
    decorate,
    furnish,
)
from sim_worker.house.schema import Door, House, HouseObject, Room, Wall

DOOR_HEIGHT_M = 2.1
SPLITS = HOUSE_SPLITS  # the index of a house's split is mixed into its random stream: never reorder them
_KIND_ORDER = ("living", "kitchen", "bedroom", "bedroom", "office", "dining", "bedroom", "office")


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
            spine = spine_layout(rng, n)
            if spine is None:
                continue
            rects, corridor = spine
        else:
            rects = bsp_layout(rng, n)
            if rects is None:
                continue
        doors = plan_doors(rng, rects, corridor)
        if doors is not None:
            break
    else:  # pragma: no cover - the layouts above succeed within a few tries
        raise RuntimeError(f"could not lay out house {name!r} (seed {seed})")
    return _build(name, int(seed), split, rng, rects, corridor, doors)


def _room_kinds(rects: list[Rect], corridor: int | None) -> list[str]:
    kinds = ["corridor" if i == corridor else "" for i in range(len(rects))]
    rooms = sorted((i for i in range(len(rects)) if i != corridor), key=lambda i: (-rects[i].w * rects[i].h, i))
    if len(rooms) >= 4:
        kinds[rooms[-1]] = "bath"
        rooms = rooms[:-1]
    for k, i in enumerate(rooms):
        kinds[i] = _KIND_ORDER[k % len(_KIND_ORDER)]
    return kinds


@dataclass
class _Styles:
    """Room kinds, names and styles: look-alike rooms share a style (materials, furnishing seed, pictures)."""

    kinds: list[str]
    names: list[str]
    style: list[str]  # per room: the name of the room whose style it has
    style_seed: dict[str, int]


def _room_styles(rng: np.random.Generator, rects: list[Rect], corridor: int | None) -> _Styles:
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
    return _Styles(kinds, names, style, style_seed)


def _surfaces(rng: np.random.Generator, mats: Materials, styles: _Styles) -> tuple[list[str], list[str]]:
    """Each room's floor and wall material."""
    floors, walls_m = [], []
    for i, k in enumerate(styles.kinds):
        options = FLOOR_KINDS[k]
        floors.append(mats.pick(f"{styles.style[i]}_floor", options[int(rng.integers(len(options)))]))
        wall_kind = "tiles" if k == "bath" else ("paint" if rng.random() < 0.55 else "wallpaper")
        walls_m.append(mats.pick(f"{styles.style[i]}_walls", wall_kind))
    return floors, walls_m


def _doorways(rects: list[Rect], doors: list[DoorPlan], names: list[str]
              ) -> tuple[list[list[tuple[Edge, float, float]]], list[Door]]:
    """Per room, its doorways as (edge, centre, width); and the house file's door records."""
    room_doors: list[list[tuple[Edge, float, float]]] = [[] for _ in rects]
    door_models: list[Door] = []
    for d in doors:
        for i in (d.a, d.b):
            for e in room_edges(rects[i]):
                if e.vertical == d.vertical and abs(e.line - d.coord) < 1e-6 and e.lo < d.centre < e.hi:
                    room_doors[i].append((e, d.centre, d.width))
        pos = [d.coord, d.centre] if d.vertical else [d.centre, d.coord]
        door_models.append(Door(position=[round(pos[0], 4), round(pos[1], 4)], width=round(d.width, 4),
                                yaw=round(math.pi / 2 if d.vertical else 0.0, 6), rooms=[names[d.a], names[d.b]],
                                frame_material="door_frame"))
    return room_doors, door_models


def _walls(rects: list[Rect], room_doors: list[list[tuple[Edge, float, float]]], walls_m: list[str]) -> list[Wall]:
    """Each room's walls as linings on its side of the wall line, with gaps for its doorways."""
    walls: list[Wall] = []
    for i, r in enumerate(rects):
        for e in room_edges(r):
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
    return walls


def _furnished(rects: list[Rect], furnishers: list[RoomFurnisher], styles: _Styles, mats: Materials,
               wall_height: float) -> list[HouseObject]:
    """Furniture and decoration of every room (door frames and leaves excluded: they are the doors')."""
    xmin, ymin = min(r.x0 for r in rects), min(r.y0 for r in rects)
    xmax, ymax = max(r.x1 for r in rects), max(r.y1 for r in rects)
    pic_counter: dict[str, list[int]] = {}
    objects: list[HouseObject] = []
    for i, f in enumerate(furnishers):
        style = styles.style[i]
        # the style's own generator: look-alike rooms draw the same furniture and pictures
        room_rng = np.random.default_rng([styles.style_seed[style], 1])
        furnish(f, styles.kinds[i], room_rng, style, mats)
        exterior = {e.name for e in room_edges(rects[i]) if abs(e.line - {"W": xmin, "E": xmax, "S": ymin, "N": ymax}[e.name]) < 1e-6}
        bare = room_rng.random() < 0.2
        if not bare:
            decorate(f, room_rng, style, mats, exterior, wall_height, pic_counter.setdefault(style, [0]))
        objects += [p.obj for p in f.placed if p.obj.name not in _DOOR_PART_NAMES]
    return objects


def _build(name: str, seed: int, split: str, rng: np.random.Generator, rects: list[Rect], corridor: int | None,
           doors: list[DoorPlan]) -> House:
    mats = Materials(rng)
    house_materials(mats)
    wall_height = round(float(rng.uniform(2.5, 2.9)), 2)
    styles = _room_styles(rng, rects, corridor)
    floors, walls_m = _surfaces(rng, mats, styles)
    rooms = [Room(name=styles.names[i], kind=styles.kinds[i], min=[rects[i].x0, rects[i].y0], max=[rects[i].x1, rects[i].y1],
                  floor=floors[i], ceiling="ceiling") for i in range(len(rects))]
    room_doors, door_models = _doorways(rects, doors, styles.names)
    walls = _walls(rects, room_doors, walls_m)
    furnishers = [RoomFurnisher(styles.names[i], rects[i], room_doors[i]) for i in range(len(rects))]
    objects: list[HouseObject] = []
    leaf_rng = np.random.default_rng(rng.integers(0, 2**31 - 1))
    for d in doors:
        objects += _door_parts(d, rects, walls_m, furnishers, leaf_rng, wall_height)
    objects += _furnished(rects, furnishers, styles, mats, wall_height)
    return House(name=name, split=split, seed=seed, wall_height=wall_height, materials=dict(mats.table), rooms=rooms,
                 walls=walls, doors=door_models, objects=objects)


_DOOR_PART_NAMES = {"door_jamb", "door_head", "lintel", "door_leaf"}


def _door_parts(d: DoorPlan, rects: list[Rect], walls_m: list[str], furnishers: list[RoomFurnisher], rng: np.random.Generator,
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

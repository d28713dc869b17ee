"""HouseExpo floor plans (a public set of 35K real apartment plans) converted into house files.

A HouseExpo plan is a JSON object with `id`, `verts` (the apartment's outline, [x, y] metres, a closed polygon
given once round) and `room_category` (room kind -> list of room boxes [x_min, y_min, x_max, y_max], metres).
The house gets a room per box, walls along the outline and around every room, a doorway where two rooms touch
along at least DOOR_MIN_SPAN_M, materials and a few objects chosen by a seed drawn from the plan's id, so that a
plan always converts to the same file. Rooms that no doorway joins to the largest group of rooms are left out
(the report says which). A plan it cannot convert gets a HouseExpoError that says why: an outline that is open or
not a simple polygon, no room, rooms too small to walk in.
"""

from __future__ import annotations

import hashlib
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sim_worker.house.schema import Door, House, HouseObject, Material, Room, Wall

SNAP_M = 0.3  # room edges this close (or overlapping this deep) are one shared wall line
DOOR_MIN_SPAN_M = 1.0  # two rooms sharing less wall than this get no doorway
DOOR_WIDTH_M = 0.9
MIN_ROOM_SIDE_M = 0.8  # narrower boxes are left out: the agent (0.1 m radius) could not turn in them
MIN_FLOOR_M2 = 6.0  # less walkable floor than this in all: too small for any episode (starts >= 1 m from goals)
WALL_THICKNESS_M = 0.1

FLOORS = {"kitchen": "tiles", "bathroom": "tiles", "toilet": "tiles", "bedroom": "carpet", "balcony": "stone"}
WALL_COLOURS = [(0.92, 0.9, 0.84), (0.86, 0.9, 0.92), (0.93, 0.88, 0.82), (0.88, 0.92, 0.86), (0.95, 0.95, 0.93)]
FLOOR_COLOURS = {"wood": (0.55, 0.38, 0.22), "tiles": (0.82, 0.82, 0.8), "carpet": (0.45, 0.42, 0.5), "stone": (0.6, 0.6, 0.58)}


class HouseExpoError(ValueError):
    """A plan that cannot be converted; the text says why."""


@dataclass
class ConversionReport:
    name: str
    rooms: int = 0
    doors: int = 0
    dropped: list[str] = field(default_factory=list)  # rooms left out, and why


@dataclass
class _Box:
    name: str
    kind: str
    x0: float
    y0: float
    x1: float
    y1: float

    @property
    def area(self) -> float:
        return (self.x1 - self.x0) * (self.y1 - self.y0)


def _number(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise HouseExpoError(f"{where}: expected a finite number, got {value!r}")
    return float(value)


def _outline(data: Mapping[str, Any]) -> list[tuple[float, float]]:
    verts = data.get("verts")
    if not isinstance(verts, list):
        raise HouseExpoError("no outline: `verts` must be a list of [x, y] points")
    points = []
    for i, v in enumerate(verts):
        if not isinstance(v, (list, tuple)) or len(v) != 2:
            raise HouseExpoError(f"verts[{i}]: expected [x, y], got {v!r}")
        points.append((_number(v[0], f"verts[{i}][0]"), _number(v[1], f"verts[{i}][1]")))
    if len(points) > 1 and points[0] == points[-1]:
        points.pop()
    distinct = list(dict.fromkeys(points))
    if len(distinct) >= 3 and not _simple(points):
        raise HouseExpoError("open outline: `verts` crosses itself (not a simple polygon)")
    if len(distinct) < 3 or abs(_area(points)) < 1e-6:
        raise HouseExpoError(f"open outline: `verts` has {len(distinct)} distinct points and no area; it must go round the apartment")
    return points


def _area(points: Sequence[tuple[float, float]]) -> float:
    return 0.5 * sum(x0 * y1 - x1 * y0 for (x0, y0), (x1, y1) in zip(points, [*points[1:], points[0]]))


def _simple(points: Sequence[tuple[float, float]]) -> bool:
    """No two non-adjacent edges of the polygon cross."""
    edges = list(zip(points, [*points[1:], points[0]]))
    n = len(edges)

    def cross(o: tuple[float, float], a: tuple[float, float], b: tuple[float, float]) -> float:
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    for i in range(n):
        for j in range(i + 2, n):
            if i == 0 and j == n - 1:
                continue
            (p1, p2), (q1, q2) = edges[i], edges[j]
            d1, d2, d3, d4 = cross(q1, q2, p1), cross(q1, q2, p2), cross(p1, p2, q1), cross(p1, p2, q2)
            if d1 * d2 < 0 and d3 * d4 < 0:
                return False
    return True


def _boxes(data: Mapping[str, Any], report: ConversionReport) -> list[_Box]:
    rooms = data.get("room_category")
    if not isinstance(rooms, Mapping) or not rooms:
        raise HouseExpoError("no room: `room_category` must map room kinds to lists of [x_min, y_min, x_max, y_max] boxes")
    boxes: list[_Box] = []
    for kind in sorted(rooms):
        entries = rooms[kind]
        if not isinstance(entries, list):
            raise HouseExpoError(f"room_category.{kind}: expected a list of boxes, got {entries!r}")
        clean = re.sub(r"[^a-z0-9]+", "_", str(kind).lower()).strip("_") or "room"
        for i, box in enumerate(entries):
            if not isinstance(box, (list, tuple)) or len(box) != 4:
                raise HouseExpoError(f"room_category.{kind}[{i}]: expected [x_min, y_min, x_max, y_max], got {box!r}")
            x0, y0, x1, y1 = (_number(v, f"room_category.{kind}[{i}]") for v in box)
            name = f"{clean}_{i}"
            if min(x1 - x0, y1 - y0) < MIN_ROOM_SIDE_M:
                report.dropped.append(f"{name} (narrower than {MIN_ROOM_SIDE_M} m)")
                continue
            boxes.append(_Box(name, clean, min(x0, x1), min(y0, y1), max(x0, x1), max(y0, y1)))
    if not boxes:
        raise HouseExpoError("no room: every room box is narrower than "
                             f"{MIN_ROOM_SIDE_M} m" if report.dropped else "no room: `room_category` lists no box")
    return boxes


def _snap(boxes: list[_Box]) -> None:
    """Edge coordinates within SNAP_M of each other (two rooms' facing edges, a little apart or overlapping) become
    one: their mean, per axis, so that the rooms share one wall line."""
    for lo, hi in (("x0", "x1"), ("y0", "y1")):
        values = sorted({getattr(b, k) for b in boxes for k in (lo, hi)})
        clusters: list[list[float]] = []
        for v in values:
            if clusters and v - clusters[-1][-1] <= SNAP_M:
                clusters[-1].append(v)
            else:
                clusters.append([v])
        mean = {v: sum(c) / len(c) for c in clusters for v in c}
        for box in boxes:
            setattr(box, lo, mean[getattr(box, lo)])
            setattr(box, hi, mean[getattr(box, hi)])


def _shared(a: _Box, b: _Box) -> tuple[str, float, float, float] | None:
    """Where a's edge meets b's: (axis of the wall line, its coordinate, span start, span end), or None."""
    for axis, line_a, line_b, lo, hi in (
        ("x", a.x1, b.x0, max(a.y0, b.y0), min(a.y1, b.y1)),
        ("x", a.x0, b.x1, max(a.y0, b.y0), min(a.y1, b.y1)),
        ("y", a.y1, b.y0, max(a.x0, b.x0), min(a.x1, b.x1)),
        ("y", a.y0, b.y1, max(a.x0, b.x0), min(a.x1, b.x1)),
    ):
        if abs(line_a - line_b) < 1e-6 and hi - lo >= DOOR_MIN_SPAN_M:
            return axis, line_a, lo, hi
    return None


def _components(boxes: list[_Box], doors: list[tuple[int, int, str, float, float, float]]) -> list[set[int]]:
    parent = list(range(len(boxes)))

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for i, j, *_ in doors:
        parent[find(i)] = find(j)
    groups: dict[int, set[int]] = {}
    for i in range(len(boxes)):
        groups.setdefault(find(i), set()).add(i)
    return sorted(groups.values(), key=lambda g: -sum(boxes[i].area for i in g))


def _edge_walls(box: _Box, gaps: list[tuple[str, float, float, float]], material: str) -> list[Wall]:
    """The room's four edges as wall segments, less the door gaps on them."""
    walls = []
    for axis, coord, lo, hi in (("y", box.y0, box.x0, box.x1), ("x", box.x1, box.y0, box.y1),
                                ("y", box.y1, box.x0, box.x1), ("x", box.x0, box.y0, box.y1)):
        cuts = sorted((c - w / 2, c + w / 2) for ax, line, c, w in gaps if ax == axis and abs(line - coord) < 1e-6 and lo < c < hi)
        start = lo
        for c0, c1 in [*cuts, (hi, hi)]:
            if c0 - start > 1e-3:
                a, b = ((start, coord), (c0, coord)) if axis == "y" else ((coord, start), (coord, c0))
                walls.append(Wall(start=list(a), end=list(b), thickness=WALL_THICKNESS_M, material=material))
            start = max(start, c1)
    return walls


def convert_houseexpo(data: Mapping[str, Any], name: str | None = None) -> tuple[House, ConversionReport]:
    """The house of a HouseExpo plan and what the conversion left out; HouseExpoError for a plan it cannot convert."""
    if not isinstance(data, Mapping):
        raise HouseExpoError(f"a HouseExpo plan is a JSON object, got {type(data).__name__}")
    plan_id = str(data.get("id") or "plan")
    name = name or "hx_" + re.sub(r"[^A-Za-z0-9]+", "", plan_id)[:16]
    report = ConversionReport(name)
    outline = _outline(data)
    boxes = _boxes(data, report)
    _snap(boxes)
    pairs = []
    for i in range(len(boxes)):
        for j in range(i + 1, len(boxes)):
            where = _shared(boxes[i], boxes[j])
            if where is not None:
                pairs.append((i, j, *where))
    groups = _components(boxes, pairs)
    kept = groups[0]
    for group in groups[1:]:
        report.dropped += [f"{boxes[i].name} (no doorway to the other rooms)" for i in sorted(group)]
    boxes_kept = [boxes[i] for i in sorted(kept)]
    if sum(b.area for b in boxes_kept) < MIN_FLOOR_M2:
        raise HouseExpoError(f"too small: {sum(b.area for b in boxes_kept):.1f} m2 of rooms joined by doorways, "
                             f"at least {MIN_FLOOR_M2:g} m2 needed for an episode")
    rng = np.random.default_rng(int.from_bytes(hashlib.sha256(plan_id.encode()).digest()[:8], "little"))
    materials = _materials(rng, {b.kind for b in boxes_kept})
    doors, gaps = [], []
    for i, j, axis, coord, lo, hi in pairs:
        if i not in kept:
            continue
        centre = 0.5 * (lo + hi)
        width = min(DOOR_WIDTH_M, hi - lo - 0.2)
        gaps.append((axis, coord, centre, width))
        position = [coord, centre] if axis == "x" else [centre, coord]
        doors.append(Door(position=position, width=width, yaw=math.pi / 2 if axis == "x" else 0.0,
                          rooms=[boxes[i].name, boxes[j].name], frame_material="frame"))
    walls = [w for b in boxes_kept for w in _edge_walls(b, gaps, f"wall_{b.kind}")]
    walls += [Wall(start=list(p), end=list(q), thickness=WALL_THICKNESS_M, material="wall_outline")
              for p, q in zip(outline, [*outline[1:], outline[0]]) if math.dist(p, q) > 1e-3]
    rooms = [Room(name=b.name, kind=b.kind, min=[b.x0, b.y0], max=[b.x1, b.y1], floor=f"floor_{b.kind}", ceiling="ceiling")
             for b in boxes_kept]
    house = House(name=name, split="custom", seed=None, materials=materials, rooms=rooms, walls=walls, doors=doors,
                  objects=_objects(rng, boxes_kept, gaps))
    report.rooms, report.doors = len(rooms), len(doors)
    return house, report


def _materials(rng: np.random.Generator, kinds: set[str]) -> dict[str, Material]:
    out = {"ceiling": Material(kind="paint", color=[0.96, 0.96, 0.95]),
           "wall_outline": Material(kind="paint", color=list(WALL_COLOURS[int(rng.integers(len(WALL_COLOURS)))])),
           "frame": Material(kind="wood", color=[0.45, 0.3, 0.18], seed=int(rng.integers(1000))),
           "furniture": Material(kind="wood", color=[0.5, 0.35, 0.25], seed=int(rng.integers(1000)))}
    for kind in sorted(kinds):
        floor = FLOORS.get(kind, "wood")
        out[f"floor_{kind}"] = Material(kind=floor, color=list(FLOOR_COLOURS[floor]), seed=int(rng.integers(1000)))
        out[f"wall_{kind}"] = Material(kind="paint", color=list(WALL_COLOURS[int(rng.integers(len(WALL_COLOURS)))]))
    return out


def _objects(rng: np.random.Generator, boxes: list[_Box], gaps: list[tuple[str, float, float, float]]) -> list[HouseObject]:
    """A cabinet against a doorless wall of each room of 6 m2 or more: something to see, nothing in the way."""
    out = []
    for b in boxes:
        if b.area < 6.0:
            continue
        sides = [("y", b.y0, 0.0), ("y", b.y1, math.pi), ("x", b.x0, -math.pi / 2), ("x", b.x1, math.pi / 2)]
        free = [s for s in sides if not any(ax == s[0] and abs(line - s[1]) < 1e-6 for ax, line, _, _ in gaps)]
        if not free:
            continue
        axis, coord, _ = free[int(rng.integers(len(free)))]
        depth, length, height = 0.45, float(rng.uniform(0.8, 1.4)), float(rng.uniform(0.6, 1.0))
        inward = 1.0 if coord in (b.x0, b.y0) else -1.0
        offset = coord + inward * (WALL_THICKNESS_M / 2 + depth / 2 + 0.02)
        if axis == "y":
            position, size = [0.5 * (b.x0 + b.x1), offset, 0.0], [length, depth, height]
        else:
            position, size = [offset, 0.5 * (b.y0 + b.y1), 0.0], [depth, length, height]
        out.append(HouseObject(name=f"cabinet_{b.name}", position=position, size=size, material="furniture"))
    return out

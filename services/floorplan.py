"""A house's floor plan as plain data: rooms, walls, doors and furniture outlines in the floor plane.

The geometry of the house file format (docs/house-format.md) that every room can use: the sim side's house
model (`sim_worker.house.schema`) computes its wall outlines, object footprints and the blocking rule with these
functions, and `feudalnav map` draws exactly those; the api reads a house file with `floor_plan_from_file` to
draw the same map in the browser without pybullet. Coordinates are metres, x right, y up (the world's floor plane).
"""

from __future__ import annotations

import gzip
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

AGENT_HEIGHT_M = 1.5  # anything whose bottom is below this height blocks the agent's body
MIN_BLOCKING_TOP_M = 0.02  # objects whose top is at or below this (rugs) do not block
RUG_MAX_BOTTOM_M = 0.05  # non-blocking objects drawn on the map: those lying on the floor
MAP_MARGIN_M = 0.5  # the map shows this much around the house's bounds
WALL_THICKNESS_M = 0.1  # the format's default


def wall_outline(start: Sequence[float], end: Sequence[float], thickness: float) -> np.ndarray:
    """The floor-plane outline (4, 2) of a wall segment with its thickness, centred on the segment."""
    p0, p1 = np.asarray(start, float), np.asarray(end, float)
    d = (p1 - p0) / np.linalg.norm(p1 - p0)
    n = np.array([-d[1], d[0]]) * thickness / 2
    return np.array([p0 - n, p1 - n, p1 + n, p0 + n])


def object_footprint(kind: str, position: Sequence[float], size: Sequence[float], yaw: float) -> np.ndarray:
    """Floor-plane outline (N, 2) of a house object: boxes 4 corners (rotated by yaw), cylinders a 16-gon."""
    cx, cy = float(position[0]), float(position[1])
    if kind == "cylinder":
        r = float(size[0]) / 2
        a = np.linspace(0, 2 * np.pi, 16, endpoint=False)
        return np.stack([cx + r * np.cos(a), cy + r * np.sin(a)], axis=1)
    hx, hy = float(size[0]) / 2, float(size[1]) / 2
    c, s = math.cos(yaw), math.sin(yaw)
    local = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
    rot = np.array([[c, -s], [s, c]])
    return local @ rot.T + np.array([cx, cy])


def blocks_motion(position: Sequence[float], size: Sequence[float]) -> bool:
    """Whether an object stops the agent's body: its bottom below the agent's height, its top above 2 cm."""
    return float(position[2]) < AGENT_HEIGHT_M and float(position[2]) + float(size[2]) > MIN_BLOCKING_TOP_M


def on_map(position: Sequence[float], size: Sequence[float]) -> bool:
    """Whether `feudalnav map` draws an object: blocking ones, and floor-level ones that do not block (rugs)."""
    return blocks_motion(position, size) or float(position[2]) < RUG_MAX_BOTTOM_M


def map_floor_colour(rgb: Sequence[float]) -> tuple[int, int, int]:
    """A floor material's colour on the map, lightened toward white so that overlays stay readable."""
    return tuple(int(round(c * 255)) for c in np.asarray(rgb, float) * 0.55 + 0.45)  # type: ignore[return-value]


def door_segment(position: Sequence[float], width: float, yaw: float) -> tuple[tuple[float, float], tuple[float, float]]:
    """The doorway's two ends along the wall it is in."""
    c, s, half = math.cos(yaw), math.sin(yaw), width / 2
    return ((position[0] - c * half, position[1] - s * half), (position[0] + c * half, position[1] + s * half))


@dataclass(frozen=True)
class PlanRoom:
    name: str
    kind: str
    min: tuple[float, float]
    max: tuple[float, float]
    colour: tuple[int, int, int]  # the floor's map colour, RGB 0-255

    @property
    def hex_colour(self) -> str:
        return "#%02x%02x%02x" % self.colour


@dataclass(frozen=True)
class PlanObject:
    name: str
    outline: tuple[tuple[float, float], ...]
    blocks: bool  # False: a floor-level object the agent crosses (a rug)


@dataclass(frozen=True)
class FloorPlan:
    """What `feudalnav map` draws of a house, as polygons in metres."""

    name: str
    bounds: tuple[float, float, float, float]  # (xmin, ymin, xmax, ymax) of the map, margin included
    rooms: tuple[PlanRoom, ...]
    walls: tuple[tuple[tuple[float, float], ...], ...]  # one 4-point outline per wall segment
    doors: tuple[tuple[tuple[float, float], tuple[float, float]], ...]
    objects: tuple[PlanObject, ...]  # drawing order: non-blocking first, as the map does


def _points(a: np.ndarray) -> tuple[tuple[float, float], ...]:
    return tuple((float(x), float(y)) for x, y in a)


def _need(data: Mapping[str, Any], key: str, where: str) -> Any:
    if key not in data:
        raise ValueError(f"{where}: missing {key!r}")
    return data[key]


def floor_plan(data: Mapping[str, Any]) -> FloorPlan:
    """The floor plan of a decoded house file; ValueError names what is missing."""
    if not isinstance(data, Mapping) or data.get("format", "feudalnav-house") != "feudalnav-house":
        raise ValueError("not a feudalnav-house file")
    materials = data.get("materials") or {}
    rooms = []
    for i, r in enumerate(_need(data, "rooms", "house")):
        floor = materials.get(r.get("floor"), {})
        rooms.append(PlanRoom(str(r.get("name", f"room_{i}")), str(r.get("kind", "room")),
                              (float(r["min"][0]), float(r["min"][1])), (float(r["max"][0]), float(r["max"][1])),
                              map_floor_colour(floor.get("color", (1.0, 1.0, 1.0)))))
    walls = []
    xs = [v for r in rooms for v in (r.min[0], r.max[0])]
    ys = [v for r in rooms for v in (r.min[1], r.max[1])]
    for w in data.get("walls", []):
        t = float(w.get("thickness", WALL_THICKNESS_M))
        walls.append(_points(wall_outline(w["start"], w["end"], t)))
        for p in (w["start"], w["end"]):  # the house model's bounds: each end point +- the thickness
            xs += [p[0] - t, p[0] + t]
            ys += [p[1] - t, p[1] + t]
    objects = []
    for o in data.get("objects", []):
        position, size = o["position"], o["size"]
        if on_map(position, size):
            outline = object_footprint(o.get("kind", "box"), position, size, float(o.get("yaw", 0.0)))
            objects.append(PlanObject(str(o.get("name", "object")), _points(outline), blocks_motion(position, size)))
    objects.sort(key=lambda o: o.blocks)
    doors = tuple(door_segment(d["position"], float(d["width"]), float(d["yaw"])) for d in data.get("doors", []))
    m = MAP_MARGIN_M
    return FloorPlan(str(data.get("name", "")), (min(xs) - m, min(ys) - m, max(xs) + m, max(ys) + m), tuple(rooms),
                     tuple(walls), doors, tuple(objects))


def house_file(houses_dir: Path, scene_id: str) -> Path | None:
    """The house file of a scene: <houses_dir>/<split>/<scene>.json[.gz] or <houses_dir>/<scene>.json[.gz]."""
    if not scene_id or "/" in scene_id or "\\" in scene_id or scene_id.startswith("."):
        return None
    for pattern in (f"*/{scene_id}.json", f"{scene_id}.json", f"*/{scene_id}.json.gz", f"{scene_id}.json.gz"):
        matches = sorted(Path(houses_dir).glob(pattern))
        if matches:
            return matches[0]
    return None


def floor_plan_from_file(path: Path) -> FloorPlan:
    raw = path.read_bytes()
    return floor_plan(json.loads(gzip.decompress(raw) if path.suffix == ".gz" else raw))

"""An episode's map as plain data for the episode template: the house's floor plan, the path, start and goal.

The floor plan is the one `feudalnav map` draws (services.floorplan, read from the house file in
DATA_DIR/houses), in SVG pixels: x to the right, +y up the page. Without a house file (a database copied without
its data folder) the map falls back to the path and the goal on a blank square, and says why.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from services.episodes import Episode, EpisodeFormatError
from services.floorplan import FloorPlan, floor_plan_from_file, house_file
from services.nav_types import Action, SUCCESS_DISTANCE_M

MAX_WIDTH_PX, MAX_HEIGHT_PX = 760, 620
BODY_RADIUS_M = 0.1


@dataclass(frozen=True)
class Poly:
    points: str  # the SVG points attribute
    name: str = ""


@dataclass(frozen=True)
class LandmarkMark:
    """A landmark node on the map, and the interventions on it ("toward"/"away", by source)."""

    u: float
    v: float
    node_id: int
    step: int
    interventions: tuple[str, ...] = ()

    @property
    def kinds(self) -> str:
        return " ".join(sorted({i.split(" ")[0] for i in self.interventions}))


@dataclass
class EpisodeMap:
    width: int
    height: int
    px_per_m: float
    rooms: list[tuple[float, float, float, float, str, str]] = field(default_factory=list)  # x, y, w, h, fill, name
    walls: list[Poly] = field(default_factory=list)
    doors: list[tuple[float, float, float, float]] = field(default_factory=list)
    furniture: list[Poly] = field(default_factory=list)  # blocking objects
    rugs: list[Poly] = field(default_factory=list)  # floor-level objects that do not block
    path: str = ""  # polyline points, one per trajectory row
    steps: list[list[float]] = field(default_factory=list)  # [u, v, heading degrees (SVG, clockwise), action, collided]
    collisions: list[tuple[float, float, int]] = field(default_factory=list)  # u, v, step
    start: tuple[float, float] | None = None
    goal: tuple[float, float] | None = None
    goal_heading: float | None = None
    landmarks: list[LandmarkMark] = field(default_factory=list)  # the agent's landmark-graph nodes (world frame)
    unplaced_interventions: int = 0  # interventions on nodes the result has no position for
    goal_radius_px: float = 0.0
    robot_radius_px: float = 0.0
    plan_name: str | None = None
    note: str = ""  # why there is no floor plan

    @property
    def action_names(self) -> list[str]:
        return [a.name.lower() for a in Action]


@functools.lru_cache(maxsize=64)
def _plan(path: str, mtime_ns: int) -> FloorPlan:
    return floor_plan_from_file(Path(path))


def load_plan(houses_dir: Path, scene_id: str) -> tuple[FloorPlan | None, str]:
    """The floor plan of a scene (cached per file and modification time), or None and the reason."""
    path = house_file(houses_dir, scene_id)
    if path is None:
        return None, f"no house file for scene {scene_id!r} under {houses_dir}: the path is drawn without the floor plan"
    try:
        return _plan(str(path), path.stat().st_mtime_ns), ""
    except (OSError, ValueError, KeyError, TypeError) as err:
        return None, f"the house file {path} could not be read ({err}): the path is drawn without the floor plan"


def _pts(poly: Sequence[Sequence[float]], px: Any) -> str:
    return " ".join("%.1f,%.1f" % px(x, y) for x, y in poly)


def episode_map(record: dict[str, Any], trajectory: Sequence[Sequence[float]] | None, houses_dir: Path,
                landmarks: Sequence[Sequence[float]] | None = None, interventions: Sequence[Any] = ()) -> EpisodeMap:
    """The map of one episode: its floor plan, start, goal and 1 m circle, the path with its collisions, and the
    landmark nodes ([node_id, step, x_m, y_m]) with the interventions (node_id, kind, source) made on them."""
    start = goal = None
    try:
        episode = Episode.from_record(record)
        start, goal = episode.start, episode.goal
    except (EpisodeFormatError, KeyError, TypeError, ValueError):
        pass
    plan, note = load_plan(houses_dir, str(record.get("scene_id", "")))
    rows = [r for r in (trajectory or []) if len(r) >= 2]
    if plan is not None:
        x0, y0, x1, y1 = plan.bounds
    else:
        xs = [float(r[0]) for r in rows] + ([start.x] if start else []) + ([goal.x - 1.2, goal.x + 1.2] if goal else [])
        ys = [float(r[1]) for r in rows] + ([start.y] if start else []) + ([goal.y - 1.2, goal.y + 1.2] if goal else [])
        if not xs:
            xs, ys = [0.0, 1.0], [0.0, 1.0]
        cx, cy = (max(xs) + min(xs)) / 2, (max(ys) + min(ys)) / 2
        half = max(max(xs) - min(xs), max(ys) - min(ys), 2.0) * 0.55
        x0, y0, x1, y1 = cx - half, cy - half, cx + half, cy + half
    s = min(MAX_WIDTH_PX / (x1 - x0), MAX_HEIGHT_PX / (y1 - y0))

    def px(x: float, y: float) -> tuple[float, float]:
        return (x - x0) * s, (y1 - y) * s

    m = EpisodeMap(width=int(math.ceil((x1 - x0) * s)), height=int(math.ceil((y1 - y0) * s)), px_per_m=s, note=note,
                   goal_radius_px=SUCCESS_DISTANCE_M * s, robot_radius_px=BODY_RADIUS_M * s)
    if plan is not None:
        m.plan_name = plan.name
        for r in plan.rooms:
            u, v = px(r.min[0], r.max[1])
            m.rooms.append((u, v, (r.max[0] - r.min[0]) * s, (r.max[1] - r.min[1]) * s, r.hex_colour, f"{r.name} ({r.kind})"))
        for o in plan.objects:
            (m.furniture if o.blocks else m.rugs).append(Poly(_pts(o.outline, px), o.name))
        m.walls = [Poly(_pts(w, px)) for w in plan.walls]
        m.doors = [(*px(*a), *px(*b)) for a, b in plan.doors]
    if start is not None:
        m.start = px(start.x, start.y)
    if goal is not None:
        m.goal = px(goal.x, goal.y)
        m.goal_heading = -math.degrees(goal.yaw)
    for i, r in enumerate(rows):
        u, v = px(float(r[0]), float(r[1]))
        yaw = float(r[2]) if len(r) > 2 else 0.0
        action = int(r[3]) if len(r) > 3 else -1
        collided = int(bool(r[4])) if len(r) > 4 else 0
        m.steps.append([round(u, 1), round(v, 1), round(-math.degrees(yaw), 1), action, collided])
        if collided:
            m.collisions.append((u, v, i))
    m.path = " ".join(f"{st[0]:.1f},{st[1]:.1f}" for st in m.steps)
    _place_landmarks(m, landmarks or [], interventions, px)
    return m


def _place_landmarks(m: EpisodeMap, landmarks: Sequence[Sequence[float]], interventions: Sequence[Any], px: Any) -> None:
    on: dict[int, list[str]] = {}
    for note in interventions:
        on.setdefault(int(note.node_id), []).append(f"{note.kind} ({note.source})")
    placed = set()
    for row in landmarks:
        node = int(row[0])
        u, v = px(float(row[2]), float(row[3]))
        m.landmarks.append(LandmarkMark(round(u, 1), round(v, 1), node, int(row[1]), tuple(on.get(node, ()))))
        placed.add(node)
    m.unplaced_interventions = sum(len(v) for k, v in on.items() if k not in placed)

"""Top-down map pictures of a house: floors tinted by room material, walls, furniture, doors, overlays.

The picture's rows run from +y (top) to -y (bottom) so that the map reads like a floor plan with x to
the right. `MapFrame.world_to_pixel` gives the transform so that other code can draw on the same image.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from PIL import Image

from services.floorplan import MAP_MARGIN_M, door_segment, map_floor_colour, on_map
from services.nav_types import Pose
from sim_worker.house.schema import House

MARGIN_M = MAP_MARGIN_M
_WALL = (40, 40, 45)
_OBJECT = (120, 110, 100)
_DECOR = (170, 160, 150)  # floor-level objects that do not block (rugs)
_DOOR = (230, 150, 40)
_TRAJ = (30, 110, 230)
_PATH = (40, 170, 60)
_START = (20, 60, 200)
_GOAL = (210, 30, 30)
_UNREACHABLE = (255, 255, 255)


@dataclass(frozen=True)
class MapFrame:
    """Pixel frame of a map: world (x, y) -> pixel (column u, row v), both as floats."""

    xmin: float
    ymax: float
    px_per_m: float
    width: int
    height: int

    def world_to_pixel(self, x: float | np.ndarray, y: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        u = (np.asarray(x, float) - self.xmin) * self.px_per_m
        v = (self.ymax - np.asarray(y, float)) * self.px_per_m
        return u, v

    def pixel_to_world(self, u: float | np.ndarray, v: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return np.asarray(u, float) / self.px_per_m + self.xmin, self.ymax - np.asarray(v, float) / self.px_per_m


def map_frame(house: House, px_per_m: float = 40.0) -> MapFrame:
    if not (1.0 <= px_per_m <= 400.0):
        raise ValueError(f"px_per_m must be within [1, 400], got {px_per_m}")
    x0, y0, x1, y1 = house.bounds
    x0, y0, x1, y1 = x0 - MARGIN_M, y0 - MARGIN_M, x1 + MARGIN_M, y1 + MARGIN_M
    return MapFrame(x0, y1, px_per_m, int(math.ceil((x1 - x0) * px_per_m)), int(math.ceil((y1 - y0) * px_per_m)))


def world_to_pixel(house: House, x: float, y: float, px_per_m: float = 40.0) -> tuple[int, int]:
    """Integer pixel (u, v) of a world point on `draw_map(house, px_per_m=...)`'s image."""
    u, v = map_frame(house, px_per_m).world_to_pixel(x, y)
    return int(round(float(u))), int(round(float(v)))


def _floor_colour(house: House, material: str) -> tuple[int, int, int]:
    return map_floor_colour(house.materials[material].color)


def _poly(img: np.ndarray, frame: MapFrame, pts: np.ndarray, colour: tuple[int, int, int]) -> None:
    u, v = frame.world_to_pixel(pts[:, 0], pts[:, 1])
    cv2.fillPoly(img, [np.round(np.stack([u, v], 1) * 16).astype(np.int32)], colour, lineType=cv2.LINE_AA, shift=4)


def _polyline(img: np.ndarray, frame: MapFrame, xy: Sequence[Sequence[float]], colour: tuple[int, int, int], thick: int) -> None:
    pts = np.asarray(xy, float).reshape(-1, 2)
    if len(pts) < 2:
        return
    u, v = frame.world_to_pixel(pts[:, 0], pts[:, 1])
    cv2.polylines(img, [np.round(np.stack([u, v], 1) * 16).astype(np.int32)], False, colour, thick, cv2.LINE_AA, shift=4)


def _arrow(img: np.ndarray, frame: MapFrame, pose: Pose, colour: tuple[int, int, int], star: bool) -> None:
    u, v = frame.world_to_pixel(pose.x, pose.y)
    p = (int(round(float(u))), int(round(float(v))))
    length = max(8, int(0.6 * frame.px_per_m))
    tip = (int(round(float(u) + length * math.cos(pose.yaw))), int(round(float(v) - length * math.sin(pose.yaw))))
    if star:
        cv2.drawMarker(img, p, colour, cv2.MARKER_STAR, max(10, int(0.5 * frame.px_per_m)), 2, cv2.LINE_AA)
    else:
        cv2.circle(img, p, max(3, int(0.12 * frame.px_per_m)), colour, -1, cv2.LINE_AA)
    cv2.arrowedLine(img, p, tip, colour, 2, cv2.LINE_AA, tipLength=0.35)


def draw_map(
    house: House,
    *,
    px_per_m: float = 40.0,
    trajectory: Sequence[Sequence[float]] | None = None,
    path: Sequence[Sequence[float]] | None = None,
    start: Pose | None = None,
    goal: Pose | None = None,
    free_mask: tuple[np.ndarray, tuple[float, float], float] | None = None,
) -> np.ndarray:
    """An (H, W, 3) uint8 floor plan.

    trajectory / path: sequences of (x, y) in metres; start / goal: poses drawn as arrows (goal with a star);
    free_mask: (boolean grid [row i = y, column j = x], world origin (x, y) of cell (0, 0)'s corner, cell size)
    from the navigation grid; floor cells that are not free are drawn hatched so the reachable area shows.
    """
    frame = map_frame(house, px_per_m)
    img = np.full((frame.height, frame.width, 3), 255, np.uint8)
    for r in house.rooms:
        corners = np.array([[r.min[0], r.min[1]], [r.max[0], r.min[1]], [r.max[0], r.max[1]], [r.min[0], r.max[1]]])
        _poly(img, frame, corners, _floor_colour(house, r.floor))
    if free_mask is not None:
        mask, origin, cell = free_mask
        mask = np.asarray(mask, bool)
        us, vs = np.meshgrid(np.arange(frame.width), np.arange(frame.height))
        wx, wy = frame.pixel_to_world(us + 0.5, vs + 0.5)
        j = np.floor((wx - origin[0]) / cell).astype(int)
        i = np.floor((wy - origin[1]) / cell).astype(int)
        inside = (i >= 0) & (i < mask.shape[0]) & (j >= 0) & (j < mask.shape[1])
        free = np.zeros(img.shape[:2], bool)
        free[inside] = mask[i[inside], j[inside]]
        hatch = ((us + vs) % 6 < 2) & ~free
        img[hatch] = (img[hatch] * 0.6).astype(np.uint8)
    # blocking objects, plus floor-level non-blocking ones (rugs); lamps and shelves overhead are left out
    for o in sorted(house.objects, key=lambda o: o.blocks_motion):
        if on_map(o.position, o.size):
            _poly(img, frame, o.footprint(), _OBJECT if o.blocks_motion else _DECOR)
    for i in range(len(house.walls)):
        _poly(img, frame, house.wall_polygon(i), _WALL)
    for d in house.doors:
        _polyline(img, frame, door_segment(d.position, d.width, d.yaw), _DOOR, max(2, int(0.08 * px_per_m)))
    if path is not None:
        _polyline(img, frame, path, _PATH, 2)
    if trajectory is not None:
        _polyline(img, frame, trajectory, _TRAJ, 2)
    if start is not None:
        _arrow(img, frame, start, _START, star=False)
    if goal is not None:
        _arrow(img, frame, goal, _GOAL, star=True)
    return img


def save_map_png(house: House, out: str | Path, **kwargs: object) -> Path:
    """draw_map(house, **kwargs) written as a PNG; returns the path."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(draw_map(house, **kwargs)).save(out)  # type: ignore[arg-type]
    return out

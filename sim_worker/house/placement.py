"""Placing furniture and decoration in a room: an item is accepted only if it overlaps nothing, keeps a clear zone
in front of every doorway, and leaves the room's free floor (inflated by the body radius plus a margin) one
connected piece."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from sim_worker.house.furniture import RECIPES, Part, box, furniture_item
from sim_worker.house.layout import LINING_M, Edge, Rect, room_edges
from sim_worker.house.materials import Materials
from sim_worker.house.schema import HouseObject

DOOR_CLEAR_DEPTH_M = 1.0  # nothing that blocks motion stands this close in front of a doorway
BODY_RADIUS_M = 0.1
CLEARANCE_MARGIN_M = 0.05  # the generator's connectivity check inflates obstacles by radius + margin
GRID_M = 0.05


@dataclass
class Placed:
    obj: HouseObject
    aabb: tuple[float, float, float, float, float, float]  # x0, y0, z0, x1, y1, z1


def aabb(o: HouseObject) -> tuple[float, float, float, float, float, float]:
    fp = o.footprint()
    return (float(fp[:, 0].min()), float(fp[:, 1].min()), o.position[2],
            float(fp[:, 0].max()), float(fp[:, 1].max()), o.position[2] + o.size[2])


def overlap(a: tuple[float, ...], b: tuple[float, ...], margin: float) -> bool:
    return all(a[k] < b[k + 3] + margin and b[k] < a[k + 3] + margin for k in range(3))


class RoomFurnisher:
    """Places items in one room, keeping doorways clear and the free floor connected."""

    def __init__(self, name: str, rect: Rect, doors: list[tuple[Edge, float, float]]) -> None:
        self.name = name
        self.rect = rect
        self.inner = Rect(rect.x0 + LINING_M, rect.y0 + LINING_M, rect.x1 - LINING_M, rect.y1 - LINING_M)
        self.doors = doors  # (edge, centre, width)
        self.placed: list[Placed] = []
        self.clear: list[tuple[float, ...]] = []
        self.door_points: list[tuple[float, float]] = []
        for e, c, w in doors:
            a = e.point(c - w / 2 - 0.15, 0.0)
            b = e.point(c + w / 2 + 0.15, DOOR_CLEAR_DEPTH_M)
            self.clear.append((min(a[0], b[0]), min(a[1], b[1]), 0.0, max(a[0], b[0]), max(a[1], b[1]), 2.0))
            self.door_points.append(e.point(c, 0.3))
        self.nx = int(math.ceil(self.inner.w / GRID_M))
        self.ny = int(math.ceil(self.inner.h / GRID_M))

    def _free_ok(self, extra: list[Placed]) -> bool:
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
        cand = [Placed(o, aabb(o)) for o in objs]
        for p in cand:
            x0, y0, _, x1, y1, _ = p.aabb
            if x0 < self.inner.x0 - 1e-6 or y0 < self.inner.y0 - 1e-6 or x1 > self.inner.x1 + 1e-6 or y1 > self.inner.y1 + 1e-6:
                return False
            if any(overlap(p.aabb, q.aabb, 0.02) for q in self.placed):
                return False
            if check_clear and p.obj.blocks_motion and any(overlap(p.aabb, c, 0.0) for c in self.clear):
                return False
        if check_free and any(p.obj.blocks_motion for p in cand) and not self._free_ok(cand):
            return False
        self.placed.extend(cand)
        return True

    def add_fixed(self, objs: list[HouseObject]) -> None:
        """Door frames and leaves: part of the building, placed before any furniture."""
        self.placed.extend(Placed(o, aabb(o)) for o in objs)


def instantiate(parts: list[Part], x: float, y: float, yaw: float) -> list[HouseObject]:
    c, s = math.cos(yaw), math.sin(yaw)
    out = []
    for p in parts:
        px, py = x + c * p.dx - s * p.dy, y + s * p.dx + c * p.dy
        out.append(HouseObject(name=p.name, kind=p.kind, position=[round(px, 4), round(py, 4), round(p.z, 4)],
                               size=[round(p.sx, 4), round(p.sy, 4), round(p.sz, 4)], yaw=round(yaw, 6) if p.kind == "box" else 0.0,
                               material=p.material, faces_material=dict(p.faces)))
    return out


def normalise(parts: list[Part]) -> tuple[list[Part], float, float]:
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


def furnish(f: RoomFurnisher, kind: str, rng: np.random.Generator, style: str, mats: Materials) -> None:
    edges = room_edges(f.rect)
    for item_kind, placement, prob, count in RECIPES[kind]:
        for _ in range(count):
            if rng.random() > prob:
                continue
            parts, depth, width = normalise(furniture_item(item_kind, rng, style, mats))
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
                if f.try_add(instantiate(parts, x, y, yaw)):
                    break


def decorate(f: RoomFurnisher, rng: np.random.Generator, style: str, mats: Materials, exterior: set[str],
              wall_height: float, pic_counter: list[int]) -> None:
    """Pictures, wall shelves and windows; some walls stay bare, as in real homes."""
    for e in room_edges(f.rect):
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
            shelf = [box("wall_shelf", 0, 0, 1.55, 0.22, w, 0.03, wood)]
            k = int(rng.integers(2, 5))
            for i in range(k):
                dy = -w / 2 + (i + 0.5) * w / k + float(rng.uniform(-0.04, 0.04))
                shelf.append(box("ornament", float(rng.uniform(-0.03, 0.03)), dy, 1.58, 0.1, 0.08, float(rng.uniform(0.08, 0.25)),
                                  ["ceramic", "terracotta", "steel", "cardboard"][int(rng.integers(4))]))
            f.try_add(instantiate(shelf, x, y, e.yaw), check_free=False)
    # a ceiling lamp near the middle: something to see when looking up at a bare ceiling
    cx, cy = (f.inner.x0 + f.inner.x1) / 2, (f.inner.y0 + f.inner.y1) / 2
    f.try_add([HouseObject(name="ceiling_lamp", kind="cylinder", position=[round(cx, 4), round(cy, 4), round(wall_height - 0.05, 4)],
                           size=[0.4, 0.4, 0.05], material="lamp")], check_free=False)

"""House layouts: rectangular rooms along a corridor ("spine") or by recursive subdivision ("bsp"), and the doorways
that join rooms sharing a wall (a random spanning tree plus a few loops, so that every room is reachable)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

ROOM_MIN_M = 2.5
ROOM_MAX_M = 7.0
ROOMS_MIN = 3
ROOMS_MAX = 8
DOOR_MIN_M = 0.8
DOOR_MAX_M = 1.0
LINING_M = 0.06  # each room's half of a wall; interior walls are 2 x LINING_M thick


@dataclass
class Rect:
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
class DoorPlan:
    a: int
    b: int
    vertical: bool  # wall line is x = coord (True) or y = coord (False)
    coord: float
    centre: float  # along the wall line
    width: float


@dataclass
class Edge:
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


def room_edges(r: Rect) -> list[Edge]:
    return [
        Edge("W", r.x0, r.y0, r.y1, (1.0, 0.0)),
        Edge("E", r.x1, r.y0, r.y1, (-1.0, 0.0)),
        Edge("S", r.y0, r.x0, r.x1, (0.0, 1.0)),
        Edge("N", r.y1, r.x0, r.x1, (0.0, -1.0)),
    ]


def partition(rng: np.random.Generator, total: float, k: int) -> list[float] | None:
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


def spine_layout(rng: np.random.Generator, n: int) -> tuple[list[Rect], int] | None:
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
    wt, wb = partition(rng, length, top), partition(rng, length, bottom)
    if wt is None or wb is None:
        return None
    cw = round(float(rng.uniform(1.2, 1.6)) / 0.05) * 0.05
    db = round(float(rng.uniform(3.0, 5.5)) / 0.05) * 0.05
    dt = round(float(rng.uniform(3.0, 5.5)) / 0.05) * 0.05
    rects: list[Rect] = []
    x = 0.0
    for w in wb:
        rects.append(Rect(x, 0.0, x + w, db))
        x += w
    corridor = Rect(0.0, db, length, db + cw)
    x = 0.0
    for w in wt:
        rects.append(Rect(x, db + cw, x + w, db + cw + dt))
        x += w
    rects.append(corridor)
    return rects, len(rects) - 1


def bsp(rng: np.random.Generator, r: Rect, k: int) -> list[Rect] | None:
    if k == 1:
        ok = ROOM_MIN_M <= r.w <= ROOM_MAX_M and ROOM_MIN_M <= r.h <= ROOM_MAX_M
        return [r] if ok else None
    k1 = int(rng.integers(1, k)) if k > 2 else 1
    along_x = r.w >= r.h if abs(r.w - r.h) > 1.0 else bool(rng.random() < 0.5)
    span = r.w if along_x else r.h
    cut = round(float(span * (k1 / k + rng.uniform(-0.08, 0.08))) / 0.05) * 0.05
    if along_x:
        a, b = Rect(r.x0, r.y0, r.x0 + cut, r.y1), Rect(r.x0 + cut, r.y0, r.x1, r.y1)
    else:
        a, b = Rect(r.x0, r.y0, r.x1, r.y0 + cut), Rect(r.x0, r.y0 + cut, r.x1, r.y1)
    left = bsp(rng, a, k1)
    right = bsp(rng, b, k - k1) if left is not None else None
    return None if right is None else left + right


def bsp_layout(rng: np.random.Generator, n: int) -> list[Rect] | None:
    area = n * float(rng.uniform(12.0, 26.0))
    aspect = float(rng.uniform(1.0, 1.8))
    w = round(math.sqrt(area * aspect) / 0.05) * 0.05
    h = round(area / w / 0.05) * 0.05
    return bsp(rng, Rect(0.0, 0.0, w, h), n)


def shared_wall(a: Rect, b: Rect) -> tuple[bool, float, float, float] | None:
    """The wall two rooms share: (vertical, line coordinate, lo, hi), or None."""
    eps = 1e-6
    for vertical, la, lb in ((True, a.x1, b.x0), (True, a.x0, b.x1), (False, a.y1, b.y0), (False, a.y0, b.y1)):
        if abs(la - lb) > eps:
            continue
        lo, hi = (max(a.y0, b.y0), min(a.y1, b.y1)) if vertical else (max(a.x0, b.x0), min(a.x1, b.x1))
        if hi - lo > eps:
            return vertical, la, lo, hi
    return None


def plan_doors(rng: np.random.Generator, rects: list[Rect], corridor: int | None) -> list[DoorPlan] | None:
    need = DOOR_MAX_M + 2 * 0.45  # a doorway keeps 0.45 m of wall on both sides (frame, corner)
    cand: list[tuple[int, int, tuple[bool, float, float, float]]] = []
    for i in range(len(rects)):
        for j in range(i + 1, len(rects)):
            s = shared_wall(rects[i], rects[j])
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
        doors.append(DoorPlan(i, j, vertical, line, centre, width))
    return doors

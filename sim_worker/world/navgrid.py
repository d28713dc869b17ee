"""The navigable floor of a house as an occupancy grid, obstacles inflated by the agent's body radius.

Cell (i, j) covers x in [ox + j*cell, ox + (j+1)*cell) and y in [oy + i*cell, oy + (i+1)*cell): rows run
along +y, columns along +x. A cell is free when the agent's centre may stand at the cell's centre: it is on
the floor (union of the rooms and door gaps) and at least `radius` from every blocking polygon and from the
edge of the floor. Only the largest connected free region is kept, so every free cell is reachable from
every other one and a random free start never lands in a closed-off pocket (inside a wardrobe ring, say).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from sim_worker.house.schema import House

DEFAULT_CELL_M = 0.05
BODY_RADIUS_M = 0.1
# Door gaps join rooms whose rectangles stop at the wall faces; the gap is added to the floor this deep
# across the wall. Deeper than a wall, shallower than wall + inflation, so no sliver outdoors survives.
_DOOR_DEPTH_M = 0.3


@dataclass(frozen=True)
class NavGrid:
    """Free-space grid of one house; `free[i, j]` is True where the agent's centre may be."""

    free: np.ndarray  # bool (ny, nx)
    origin: tuple[float, float]  # world (x, y) of the lower-left corner of cell (0, 0)
    cell: float  # metres per cell
    radius: float  # body radius the obstacles were inflated by
    house_name: str = ""

    @property
    def shape(self) -> tuple[int, int]:
        return int(self.free.shape[0]), int(self.free.shape[1])

    @property
    def free_area_m2(self) -> float:
        return float(self.free.sum()) * self.cell * self.cell

    @classmethod
    def from_house(cls, house: House, cell: float = DEFAULT_CELL_M, radius: float = BODY_RADIUS_M) -> "NavGrid":
        if not (0 < cell <= 0.25):
            raise ValueError(f"cell must be in (0, 0.25] m, got {cell}")
        if radius < 0:
            raise ValueError(f"radius must be >= 0, got {radius}")
        xs = [v for r in house.rooms for v in (r.min[0], r.max[0])]
        ys = [v for r in house.rooms for v in (r.min[1], r.max[1])]
        margin = 2 * cell  # a blocked border, so the floor edge is always an obstacle to inflate
        ox, oy = min(xs) - margin, min(ys) - margin
        nx = int(math.ceil((max(xs) + margin - ox) / cell))
        ny = int(math.ceil((max(ys) + margin - oy) / cell))
        cx = ox + (np.arange(nx) + 0.5) * cell
        cy = oy + (np.arange(ny) + 0.5) * cell

        floor = np.zeros((ny, nx), dtype=bool)
        for r in house.rooms:
            floor[np.ix_((cy >= r.min[1]) & (cy <= r.max[1]), (cx >= r.min[0]) & (cx <= r.max[0]))] = True
        for d in house.doors:
            floor |= _polygon_mask(_door_polygon(d.position, d.width, d.yaw), ox, oy, cell, (ny, nx))
        blocked = ~floor
        for poly in house.blocking_polygons():
            blocked |= _polygon_mask(poly, ox, oy, cell, (ny, nx))

        # Distance from each cell centre to the nearest blocked cell centre; a blocked cell's edge lies half a
        # cell before its centre, so clearance = distance - cell/2 (exact for axis-aligned faces).
        dist = ndimage.distance_transform_edt(~blocked) * cell
        free = dist - 0.5 * cell >= radius - 1e-9
        return cls(free=_largest_component(free), origin=(ox, oy), cell=cell, radius=radius, house_name=house.name)

    # --- coordinates -------------------------------------------------------------------------------------
    def world_to_cell(self, x: float, y: float) -> tuple[int, int]:
        """(row i, column j) of the cell containing the world point; may lie outside the grid."""
        return int(math.floor((y - self.origin[1]) / self.cell)), int(math.floor((x - self.origin[0]) / self.cell))

    def cell_to_world(self, i: int, j: int) -> tuple[float, float]:
        """World (x, y) of the centre of cell (i, j)."""
        return self.origin[0] + (j + 0.5) * self.cell, self.origin[1] + (i + 0.5) * self.cell

    def cells_to_world(self, ij: np.ndarray) -> np.ndarray:
        """(N, 2) array of (i, j) -> (N, 2) world (x, y) of the cell centres."""
        ij = np.asarray(ij, dtype=float)
        return np.stack(
            [self.origin[0] + (ij[:, 1] + 0.5) * self.cell, self.origin[1] + (ij[:, 0] + 0.5) * self.cell], axis=1
        )

    def in_bounds(self, i: int, j: int) -> bool:
        return 0 <= i < self.free.shape[0] and 0 <= j < self.free.shape[1]

    def is_free(self, x: float, y: float) -> bool:
        """A point is free iff the cell containing it is free (outside the grid is never free)."""
        i, j = self.world_to_cell(x, y)
        return self.in_bounds(i, j) and bool(self.free[i, j])

    def are_free(self, xy: np.ndarray) -> np.ndarray:
        """Vectorised is_free over an (N, 2) array of world points."""
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        j = np.floor((xy[:, 0] - self.origin[0]) / self.cell).astype(np.int64)
        i = np.floor((xy[:, 1] - self.origin[1]) / self.cell).astype(np.int64)
        ok = (i >= 0) & (i < self.free.shape[0]) & (j >= 0) & (j < self.free.shape[1])
        out = np.zeros(len(xy), dtype=bool)
        out[ok] = self.free[i[ok], j[ok]]
        return out

    def segment_is_free(self, a: tuple[float, float], b: tuple[float, float]) -> bool:
        """Line of sight for the body: every point of segment a-b, sampled at <= cell/2, is free."""
        ax, ay, bx, by = float(a[0]), float(a[1]), float(b[0]), float(b[1])
        n = max(1, int(math.ceil(math.hypot(bx - ax, by - ay) / (0.5 * self.cell))))
        t = np.arange(n + 1) / n
        j = np.floor((ax + t * (bx - ax) - self.origin[0]) / self.cell).astype(np.int64)
        i = np.floor((ay + t * (by - ay) - self.origin[1]) / self.cell).astype(np.int64)
        ny, nx = self.free.shape
        if i.min() < 0 or j.min() < 0 or i.max() >= ny or j.max() >= nx:
            return False
        return bool(self.free[i, j].all())

    def sample_free(self, rng: np.random.Generator) -> tuple[float, float]:
        """A uniform random navigable point: a uniform free cell, then uniform within the cell.

        Uniform over the free area; the point is in a free cell by construction.
        """
        idx = self._free_indices()
        if len(idx) == 0:
            raise ValueError(f"house {self.house_name!r} has no navigable cell")
        i, j = idx[int(rng.integers(len(idx)))]
        u, v = rng.random(2)
        return float(self.origin[0] + (j + u) * self.cell), float(self.origin[1] + (i + v) * self.cell)

    def _free_indices(self) -> np.ndarray:
        cached = self.__dict__.get("_free_idx")
        if cached is None:
            cached = np.argwhere(self.free)
            object.__setattr__(self, "_free_idx", cached)  # frozen dataclass: lazily cached, never changes
        return cached


def _door_polygon(position: list[float], width: float, yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    along = np.array([c, s]) * width / 2
    across = np.array([-s, c]) * _DOOR_DEPTH_M / 2
    p = np.asarray(position, float)
    return np.array([p - along - across, p + along - across, p + along + across, p - along + across])


def _polygon_mask(poly: np.ndarray, ox: float, oy: float, cell: float, shape: tuple[int, int]) -> np.ndarray:
    """Cells whose centre lies inside the simple polygon (even-odd rule), evaluated only in its bounding box."""
    mask = np.zeros(shape, dtype=bool)
    poly = np.asarray(poly, dtype=float)
    j0 = max(0, int(math.floor((poly[:, 0].min() - ox) / cell)))
    j1 = min(shape[1], int(math.ceil((poly[:, 0].max() - ox) / cell)) + 1)
    i0 = max(0, int(math.floor((poly[:, 1].min() - oy) / cell)))
    i1 = min(shape[0], int(math.ceil((poly[:, 1].max() - oy) / cell)) + 1)
    if j0 >= j1 or i0 >= i1:
        return mask
    px = ox + (np.arange(j0, j1) + 0.5) * cell
    py = oy + (np.arange(i0, i1) + 0.5) * cell
    X, Y = np.meshgrid(px, py)
    inside = np.zeros(X.shape, dtype=bool)
    x0, y0 = poly[:, 0], poly[:, 1]
    x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
    for ax, ay, bx, by in zip(x0, y0, x1, y1):
        if ay == by:
            continue
        crosses = (ay > Y) != (by > Y)
        xint = ax + (Y - ay) * (bx - ax) / (by - ay)
        inside ^= crosses & (X < xint)
    mask[i0:i1, j0:j1] = inside
    return mask


def _largest_component(free: np.ndarray) -> np.ndarray:
    # 4-connectivity, like the FMM stencil: what is kept is exactly what the geodesic field can reach.
    labels, n = ndimage.label(free)
    if n <= 1:
        return free
    sizes = np.bincount(labels.ravel())
    sizes[0] = 0
    return labels == int(np.argmax(sizes))

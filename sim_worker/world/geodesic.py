"""Geodesic distances on a NavGrid with the fast marching method (scikit-fmm, second order).

A field is the arrival time of a front started at a source point and moving at unit speed through free
cells, so its value at a cell is the length of the shortest obstacle-free path (metres) from the source.
Non-free and unreachable cells hold +inf.
"""

from __future__ import annotations

import math

import numpy as np
import skfmm

from sim_worker.world.navgrid import NavGrid

# The front starts as a circle this many cells around the exact source point (inside it the distance is
# Euclidean); it lets FMM start from a sub-cell position instead of a cell centre.
_SEED_RADIUS_CELLS = 1.5



def fmm_seed(grid: NavGrid, xy: tuple[float, float], what: str = "source") -> tuple[np.ndarray, np.ma.MaskedArray, float]:
    """The start of a front at a sub-cell point: (Euclidean distance to every cell centre, the masked level
    set whose zero is the seed circle, the circle's radius). Where no free cell centre lies inside the circle
    the front starts from the point's own cell, with radius 0."""
    sx, sy = float(xy[0]), float(xy[1])
    if not grid.is_free(sx, sy):
        raise ValueError(f"{what} {xy} is not on free space of house {grid.house_name!r}")
    ny, nx = grid.shape
    xs = grid.origin[0] + (np.arange(nx) + 0.5) * grid.cell
    ys = grid.origin[1] + (np.arange(ny) + 0.5) * grid.cell
    euclid = np.hypot(xs[None, :] - sx, ys[:, None] - sy)
    r0 = _SEED_RADIUS_CELLS * grid.cell
    phi = np.ma.MaskedArray(euclid - r0, mask=~grid.free)
    if not (phi < 0).any():
        i, j = grid.world_to_cell(sx, sy)
        phi = np.ma.MaskedArray(np.ones_like(euclid), mask=~grid.free)
        phi[i, j] = -1.0
        r0 = 0.0
    return euclid, phi, r0


def distance_field(
    grid: NavGrid, source_xy: tuple[float, float], max_distance: float | None = None
) -> np.ndarray:
    """Geodesic distance (m) from `source_xy` to every cell centre; +inf where not free or unreachable.

    With `max_distance` the front stops there (FMM's narrow band): cells farther away hold +inf, and the
    values below it are the same as without the limit, since FMM fixes values in increasing order.
    """
    euclid, phi, r0 = fmm_seed(grid, source_xy, "source")
    narrow = 0.0 if max_distance is None else max(float(max_distance) - r0, grid.cell)
    d = skfmm.distance(phi, dx=grid.cell, order=2, narrow=narrow)
    out = np.asarray(np.ma.filled(d.astype(float), np.inf)) + r0
    inside = grid.free & (euclid <= r0)
    out[inside] = euclid[inside]  # within the seed circle the straight line is the geodesic
    out[~grid.free] = np.inf
    return out


def sample_field(grid: NavGrid, field: np.ndarray, xy: tuple[float, float]) -> float:
    """Bilinear interpolation of a field at a world point over the finite neighbouring cell centres.

    +inf when the point's own cell is not free or unreachable.
    """
    x, y = float(xy[0]), float(xy[1])
    i, j = grid.world_to_cell(x, y)
    if not grid.in_bounds(i, j) or not math.isfinite(field[i, j]):
        return math.inf
    fy = (y - grid.origin[1]) / grid.cell - 0.5
    fx = (x - grid.origin[0]) / grid.cell - 0.5
    i0, j0 = int(math.floor(fy)), int(math.floor(fx))
    ty, tx = fy - i0, fx - j0
    total = weight = 0.0
    for di, wy in ((0, 1 - ty), (1, ty)):
        for dj, wx in ((0, 1 - tx), (1, tx)):
            ii, jj = i0 + di, j0 + dj
            w = wy * wx
            if w > 0 and grid.in_bounds(ii, jj) and math.isfinite(field[ii, jj]):
                total += w * field[ii, jj]
                weight += w
    return total / weight if weight > 0 else float(field[i, j])


def geodesic_at(grid: NavGrid, field: np.ndarray, source_xy: tuple[float, float], xy: tuple[float, float]) -> float:
    """Geodesic distance (m) from the source of `field` (distance_field(grid, source_xy)) to the exact point xy.

    The field interpolated at the point (sample_field), bounded below by the straight line: FMM's values at
    the cell centres are within about 1.5 cm of the true distance either way (the seed circle's sub-cell
    start), so in the open they can fall below the Euclidean distance, which no path can. +inf when xy is not
    reachable from the source.
    """
    d = sample_field(grid, field, xy)
    if not math.isfinite(d):
        return math.inf
    return max(d, math.hypot(float(xy[0]) - float(source_xy[0]), float(xy[1]) - float(source_xy[1])))


def geodesic_distance(grid: NavGrid, a: tuple[float, float], b: tuple[float, float]) -> float:
    """Shortest obstacle-free path length (m) from a to b, never below |ab|; +inf when b cannot be reached."""
    if not grid.is_free(*b):
        return math.inf
    return geodesic_at(grid, distance_field(grid, a), a, b)


def descent_cells(field: np.ndarray, start_ij: tuple[int, int]) -> np.ndarray:
    """Cells (K, 2) of the steepest 8-neighbour descent from start_ij down to the field's minimum.

    Each step goes to the neighbour with the least value, so values strictly decrease and the walk ends.
    """
    ny, nx = field.shape
    i, j = start_ij
    if not (0 <= i < ny and 0 <= j < nx) or not math.isfinite(field[i, j]):
        raise ValueError(f"cell {start_ij} is not reachable in this field")
    padded = np.pad(field, 1, constant_values=np.inf)
    cells = [(i, j)]
    while True:
        window = padded[i : i + 3, j : j + 3]  # padded indices: the cell itself is window[1, 1]
        k = int(np.argmin(window))
        di, dj = divmod(k, 3)
        if window[di, dj] >= field[i, j]:
            return np.array(cells, dtype=np.int64)
        i, j = i + di - 1, j + dj - 1
        cells.append((i, j))


def string_pull(grid: NavGrid, points: np.ndarray) -> np.ndarray:
    """Shorten a polyline of free points by keeping only the corners needed for line of sight."""
    pts = np.asarray(points, dtype=float)
    if len(pts) <= 2:
        return pts
    out = [pts[0]]
    anchor, k = 0, 1
    while k < len(pts) - 1:
        # extend the straight run from the anchor while the next point stays visible
        if grid.segment_is_free(tuple(pts[anchor]), tuple(pts[k + 1])):
            k += 1
            continue
        out.append(pts[k])
        anchor, k = k, k + 1
    out.append(pts[-1])
    return np.array(out)


def shortest_path(
    grid: NavGrid, a: tuple[float, float], b: tuple[float, float], field_to_b: np.ndarray | None = None
) -> np.ndarray:
    """Shortest path from a to b as an (N, 2) polyline of world points, a first and b last.

    Steepest descent on the distance field from b, then string pulling with line-of-sight checks on the
    free grid. Pass `field_to_b` (distance_field(grid, b)) to reuse it. Raises ValueError when unreachable.
    """
    field = distance_field(grid, b) if field_to_b is None else field_to_b
    if not grid.is_free(*a):
        raise ValueError(f"start {a} is not on free space of house {grid.house_name!r}")
    ia, ja = grid.world_to_cell(*a)
    if not math.isfinite(field[ia, ja]):
        raise ValueError(f"{b} is not reachable from {a} in house {grid.house_name!r}")
    cells = descent_cells(field, (ia, ja))
    pts = np.vstack([np.asarray(a, float)[None], grid.cells_to_world(cells)[1:], np.asarray(b, float)[None]])
    return string_pull(grid, pts)


def path_length(path: np.ndarray) -> float:
    """Length (m) of an (N, 2) polyline."""
    p = np.asarray(path, dtype=float)
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) if len(p) > 1 else 0.0

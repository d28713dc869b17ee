"""The teleoperator's paths: a "comfortable" travel-time field (slower near obstacles, so that descending it keeps to
the middle of doorways and corridors, as a person walks), the stretch of path ahead, and what of it is in sight."""

from __future__ import annotations

import math

import numpy as np
import skfmm

from services.nav_types import Pose
from sim_worker.world.geodesic import fmm_seed
from sim_worker.world.navgrid import NavGrid


def comfort_field(grid: NavGrid, xy: tuple[float, float], clearance: np.ndarray, full_speed_m: float) -> np.ndarray:
    """Travel time (s at 1 m/s in the open) from `xy` to every free cell; slower near obstacles, +inf elsewhere.

    Like geodesic.distance_field, but the front moves at 0.3 m/s against an obstacle rising to 1 m/s at
    `full_speed_m` clearance, so descending it follows the middle of passages rather than their edges.
    """
    euclid, phi, r0 = fmm_seed(grid, xy, "target")
    speed = 0.3 + 0.7 * np.clip((clearance - grid.radius) / max(full_speed_m - grid.radius, 1e-6), 0.0, 1.0)
    t = skfmm.travel_time(phi, np.maximum(speed, 0.05), dx=grid.cell, order=1)
    out = np.asarray(np.ma.filled(np.abs(t).astype(float), np.inf))
    inside = grid.free & (euclid <= r0)
    out[inside] = euclid[inside] * 1e-3  # the seed disc: descend straight onto the target
    out[~grid.free] = np.inf
    return out


def path_ahead(grid: NavGrid, field: np.ndarray, pointers: np.ndarray, target_xy: tuple[float, float], pose: Pose,
               max_m: float) -> np.ndarray:
    """World points (N, 2) of the descent of `field` (its `pointers`) from the pose, about `max_m` long; the target
    itself ends them when the descent gets there. Empty where the pose is off the grid or cannot reach it."""
    i, j = grid.world_to_cell(pose.x, pose.y)
    if not grid.in_bounds(i, j) or not math.isfinite(field[i, j]):
        return np.zeros((0, 2))
    nx = grid.shape[1]
    k = i * nx + j
    flat: list[int] = []
    reached_end = False
    for _ in range(int(max_m / grid.cell)):
        k = int(pointers[k])
        if k < 0:
            reached_end = True
            break
        flat.append(k)
    ij = np.array([divmod(q, nx) for q in flat], dtype=np.int64).reshape(-1, 2)
    pts = grid.cells_to_world(ij) if len(ij) else np.zeros((0, 2))
    if reached_end:
        pts = np.vstack([pts, np.asarray([target_xy])])
    return pts


def visible_prefix(grid: NavGrid, pose: Pose, chain: np.ndarray, near_m: float = 0.4) -> np.ndarray:
    """Chain points (every 2nd cell) in line of sight, up to the first one beyond `near_m` that is not.

    Hidden points nearer than `near_m` are skipped rather than ending the scan: next to a wall the
    staircase edge of the grid can hide a point a few centimetres away that the body reaches anyway.
    """
    if len(chain) == 0:
        return chain
    idx = list(range(1, len(chain), 2))
    if not idx or idx[-1] != len(chain) - 1:
        idx.append(len(chain) - 1)
    keep: list[int] = []
    for k in idx:
        p = (float(chain[k, 0]), float(chain[k, 1]))
        if grid.segment_is_free((pose.x, pose.y), p):
            keep.append(k)
        elif math.dist((pose.x, pose.y), p) > near_m:
            break
    return chain[keep]

"""True geodesic distances between the views of each demonstration trajectory (for Figure 5 of the report).

The agent side never sees the houses, so the sim side writes them next to each trajectory, as
``<traj>/geodesics.npz``: ``frames`` (node indices 0, stride, 2*stride, ...: the frames `feudalnav train` keeps
with that frame stride), ``dist_m`` (float32, frames x frames, +inf where unreachable; one FMM field per kept
frame on the house's navigation grid, read at the other frames' exact positions and never below the straight
line between the two, as the episodes' geodesics: sim_worker.world.geodesic.geodesic_at), ``stride`` and ``version``
(GEODESICS_VERSION: files of another version, or without one, are recomputed). A LAVN folder from real homes
has no such files; the report then falls back to Euclidean distances between the recorded locations and says so.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable
from pathlib import Path

import numpy as np

from sim_worker.world.geodesic import distance_field, geodesic_at
from sim_worker.house.schema import House
from sim_worker.house.splits import house_for
from sim_worker.world.navgrid import NavGrid

log = logging.getLogger(__name__)

GEODESICS_FILE = "geodesics.npz"
GRAPH_FILE = "worker_graph.json"
# Bump when the distances change, so that files already written are recomputed. 1 (files without `version`): the
# FMM field value alone, up to about 1.5 cm below the straight line; 2: geodesic_at, never below it.
GEODESICS_VERSION = 2


def _positions(graph: dict) -> list[tuple[float, float]]:
    """Floor-plane (x, y) of every node: the simulator's own pose, else the habitat location [x, up, -y]."""
    out, i = [], 0
    while f"node{i}" in graph:
        node = graph[f"node{i}"]
        if isinstance(node.get("pose"), list) and len(node["pose"]) >= 2:
            out.append((float(node["pose"][0]), float(node["pose"][1])))
        else:
            loc = node["location"]
            out.append((float(loc[0]), -float(loc[2])))
        i += 1
    return out


def trajectory_geodesics(grid: NavGrid, positions: list[tuple[float, float]], stride: int) -> tuple[np.ndarray, np.ndarray]:
    frames = np.arange(0, len(positions), stride)
    dist = np.full((len(frames), len(frames)), np.inf, np.float32)
    for a, fa in enumerate(frames):
        field = distance_field(grid, positions[fa])
        for b, fb in enumerate(frames):
            dist[a, b] = 0.0 if a == b else geodesic_at(grid, field, positions[fa], positions[fb])
    return frames, dist


def write_demo_geodesics(root: Path, stride: int = 3, *, force: bool = False, house: Callable[[str], House] = house_for,
                         progress: Callable[[], None] | None = None) -> dict[str, int]:
    """Write geodesics.npz into every trajectory folder under ``root``; returns counts (written, kept, frames).

    ``house`` gives the House of a trajectory's env_name (default: the project's split houses, by name)."""
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    graphs = sorted(Path(root).rglob(GRAPH_FILE))
    if not graphs:
        raise FileNotFoundError(f"{root}: no {GRAPH_FILE} under it (not a LAVN demonstrations folder)")
    grids: dict[str, NavGrid] = {}
    counts = {"written": 0, "kept": 0, "frames": 0, "unreachable_pairs": 0}
    for path in graphs:
        out = path.parent / GEODESICS_FILE
        if out.is_file() and not force:
            with np.load(out) as z:
                current = int(z["stride"]) == stride and "version" in z.files and int(z["version"]) == GEODESICS_VERSION
            if current:
                counts["kept"] += 1
                continue
        graph = json.loads(path.read_text())
        env = str(graph.get("env_name", ""))
        if env not in grids:
            try:
                grids[env] = NavGrid.from_house(house(env))
            except (ValueError, KeyError) as err:
                raise ValueError(f"{path}: env_name {env!r} is not a house of this project's splits ({err})") from None
        frames, dist = trajectory_geodesics(grids[env], _positions(graph), stride)
        tmp = out.with_name(out.name + ".tmp.npz")
        np.savez_compressed(tmp, frames=frames, dist_m=dist, stride=np.int64(stride), version=np.int64(GEODESICS_VERSION))
        tmp.replace(out)
        counts["written"] += 1
        counts["frames"] += len(frames)
        counts["unreachable_pairs"] += int((~np.isfinite(dist)).sum())
        if progress is not None:
            progress()
    log.info("geodesics: %s", counts)
    return counts


__all__ = ["GEODESICS_FILE", "GEODESICS_VERSION", "trajectory_geodesics", "write_demo_geodesics"]

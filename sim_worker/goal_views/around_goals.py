"""Goal-recognition views: images at known poses around episode-like goals, for the learned goal matcher.

The agent side learns "is the goal pose within 1 m (and facing its way) of where I stand, and where does it lie
in my view" from pairs (current view, goal view) with known relative poses. Demonstration frames lie along the
teleoperator's routes; evaluation goals are the end poses of shortest-path followers and the agent arrives from
anywhere. So this module renders, per house, goals made as the NRNS protocol makes them (a follower's final pose
from a random start) and views around each goal at the evaluation camera (120x90 by default): views within 1 m
facing the goal's way (positives), within 1 m facing elsewhere, 1-2 m away facing the same way (the hard
negatives: the same scene from a little too far), 2-4 m away facing the goal (steering), anywhere in the house, and
optionally close to walls and furniture facing them (where an agent that bumps into things spends many steps, and where a
matcher trained on open views alone fires on look-alike blank surfaces).
Every view is labelled against every goal of its house (distance, heading difference, bearing of the goal point
in the view, line of sight, geodesic), so each render serves many pairs.

One compressed ``<house>.npz`` per house; a rerun keeps the houses already written with the same settings.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from services.nav_types import Pose
from sim_worker.world.follower import follow
from sim_worker.world.geodesic import distance_field, geodesic_at
from sim_worker.house.schema import House
from sim_worker.world.motion import wrap_angle
from sim_worker.world.navgrid import NavGrid
from sim_worker.world.render import DEFAULT_RESOLUTION, HouseRenderer

GOAL_VIEWS_VERSION = 3  # 2: geodesics bounded below by the straight line (geodesic_at); 3: wall-facing views (option)


@dataclass(frozen=True)
class GoalViewsConfig:
    goals_per_house: int = 16
    positives: int = 4  # within 1 m, heading within 30 deg of the goal's
    turned: int = 2  # within 1 m, heading 30-180 deg off
    behind: int = 3  # 1-2 m away, heading within 30 deg (hard negatives)
    approach: int = 3  # 2-4 m away, facing the goal point within 50 deg
    anywhere: int = 2  # uniform in the house, any heading
    # facing the nearest obstacle from under 1.5 m, what an agent that bumps around sees; 0 by default: a matcher
    # trained with 3 per goal (and 24 goals, mirrored) scored better on held-out pairs but worse in closed loop
    walls: int = 0
    width: int = DEFAULT_RESOLUTION[0]
    height: int = DEFAULT_RESOLUTION[1]
    seed: int = 0
    version: int = GOAL_VIEWS_VERSION

    def fingerprint(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)


def _house_rng(config: GoalViewsConfig, house: House) -> np.random.Generator:
    key = int.from_bytes(house.name.encode()[:16].ljust(16, b"\0"), "little") % (2**63)
    return np.random.default_rng(np.random.SeedSequence([config.seed, key, house.seed or 0, 7]))


def _episode_goal(grid: NavGrid, rng: np.random.Generator) -> Pose | None:
    """The final pose of a shortest-path follower from a random start to a random point 1.5-10 m away."""
    sx, sy = grid.sample_free(rng)
    start = Pose(sx, sy, float(rng.uniform(-math.pi, math.pi)))
    field = distance_field(grid, (sx, sy), max_distance=10.5)
    flat = np.flatnonzero((field >= 1.5) & (field < 10.0))
    if len(flat) == 0:
        return None
    i, j = divmod(int(flat[int(rng.integers(len(flat)))]), grid.shape[1])
    target = grid.cell_to_world(i, j)
    run = follow(grid, start, target, goal_radius=0.25)
    return run.final_pose if run.reached else None


def _near_pose(grid: NavGrid, rng: np.random.Generator, goal: Pose, r_lo: float, r_hi: float,
               yaw_fn: Callable[[float, float], float], tries: int = 200) -> Pose | None:
    for _ in range(tries):
        r = math.sqrt(rng.uniform(r_lo**2, r_hi**2))
        a = rng.uniform(-math.pi, math.pi)
        x, y = goal.x + r * math.cos(a), goal.y + r * math.sin(a)
        if grid.is_free(x, y):
            return Pose(x, y, wrap_angle(yaw_fn(x, y)))
    return None


def _free_run(grid: NavGrid, x: float, y: float, yaw: float, max_m: float, step_m: float = 0.1) -> float:
    for k in range(1, int(max_m / step_m) + 1):
        d = k * step_m
        if not grid.is_free(x + d * math.cos(yaw), y + d * math.sin(yaw)):
            return d
    return max_m


def _wall_view(grid: NavGrid, rng: np.random.Generator, max_m: float = 1.5, tries: int = 50) -> Pose | None:
    """A free point from which some obstacle is under ``max_m`` away, looking at it (within 20 deg)."""
    for _ in range(tries):
        x, y = grid.sample_free(rng)
        yaws = np.linspace(-math.pi, math.pi, 24, endpoint=False)
        runs = np.array([_free_run(grid, x, y, float(a), max_m) for a in yaws])
        if runs.min() < max_m:
            yaw = float(yaws[int(runs.argmin())]) + math.radians(rng.uniform(-20, 20))
            return Pose(x, y, wrap_angle(yaw))
    return None


def sample_views(grid: NavGrid, config: GoalViewsConfig, rng: np.random.Generator) -> tuple[list[Pose], list[int], list[int]]:
    """Poses to render, the goal each was drawn for (-1: anywhere), and the indices of the goal poses."""
    poses: list[Pose] = []
    drawn_for: list[int] = []
    goal_index: list[int] = []
    attempts = 0
    while len(goal_index) < config.goals_per_house and attempts < 4 * config.goals_per_house:
        attempts += 1
        goal = _episode_goal(grid, rng)
        if goal is None:
            continue
        g = len(goal_index)
        goal_index.append(len(poses))
        poses.append(goal)
        drawn_for.append(g)

        def same_way(_x: float, _y: float, goal: Pose = goal) -> float:
            return goal.yaw + math.radians(rng.uniform(-30, 30))

        def turned(_x: float, _y: float, goal: Pose = goal) -> float:
            return goal.yaw + math.radians(rng.uniform(30, 180)) * (1 if rng.random() < 0.5 else -1)

        def facing(x: float, y: float, goal: Pose = goal) -> float:
            return math.atan2(goal.y - y, goal.x - x) + math.radians(rng.uniform(-50, 50))

        for n, lo, hi, fn in ((config.positives, 0.0, 1.0, same_way), (config.turned, 0.0, 1.0, turned),
                              (config.behind, 1.0, 2.0, same_way), (config.approach, 2.0, 4.0, facing)):
            for _ in range(n):
                p = _near_pose(grid, rng, goal, lo, hi, fn)
                if p is not None:
                    poses.append(p)
                    drawn_for.append(g)
    for _ in range(config.anywhere * len(goal_index)):
        x, y = grid.sample_free(rng)
        poses.append(Pose(x, y, float(rng.uniform(-math.pi, math.pi))))
        drawn_for.append(-1)
    for _ in range(config.walls * len(goal_index)):
        p = _wall_view(grid, rng)
        if p is not None:
            poses.append(p)
            drawn_for.append(-1)
    return poses, drawn_for, goal_index


def pair_labels(grid: NavGrid, poses: Sequence[Pose], goal_index: Sequence[int]) -> dict[str, np.ndarray]:
    """(views, goals) matrices: Euclidean and geodesic distance, heading difference, bearing, line of sight."""
    n, g = len(poses), len(goal_index)
    xy = np.array([(p.x, p.y) for p in poses], dtype=np.float64)
    yaw = np.array([p.yaw for p in poses], dtype=np.float64)
    gxy, gyaw = xy[goal_index], yaw[goal_index]
    d = gxy[None, :, :] - xy[:, None, :]
    euclid = np.hypot(d[..., 0], d[..., 1])
    dyaw = np.angle(np.exp(1j * (gyaw[None, :] - yaw[:, None])))
    bearing = np.angle(np.exp(1j * (np.arctan2(d[..., 1], d[..., 0]) - yaw[:, None])))  # + = to the left
    geodesic = np.empty((n, g))
    los = np.zeros((n, g), dtype=bool)
    for k, gi in enumerate(goal_index):
        fld = distance_field(grid, (float(gxy[k, 0]), float(gxy[k, 1])))
        for v in range(n):
            geodesic[v, k] = geodesic_at(grid, fld, (float(gxy[k, 0]), float(gxy[k, 1])), (float(xy[v, 0]), float(xy[v, 1])))
            if euclid[v, k] < 6.0:
                los[v, k] = grid.segment_is_free((float(xy[v, 0]), float(xy[v, 1])), (float(gxy[k, 0]), float(gxy[k, 1])))
    return {"euclid": euclid.astype(np.float32), "dyaw": dyaw.astype(np.float32), "bearing": bearing.astype(np.float32),
            "geodesic": geodesic.astype(np.float32), "los": los}


def render_view_set(house: House, grid: NavGrid, poses: Sequence[Pose], drawn_for: Sequence[int],
                    goal_index: Sequence[int], width: int, height: int,
                    texture_dir: Path | None = None) -> dict[str, np.ndarray]:
    """The views rendered at `poses` and labelled against the goals among them (`goal_index`): the arrays every
    goal-views file holds (sim_worker.goal_views.mined writes the same layout)."""
    cam = HouseRenderer(house, width=width, height=height, texture_dir=texture_dir)
    try:
        obs = [cam.render(p) for p in poses]
    finally:
        cam.close()
    out = {
        "rgb": np.stack([o.rgb for o in obs]).astype(np.uint8),
        "depth": np.stack([o.depth for o in obs]).astype(np.float16),
        "poses": np.array([(p.x, p.y, p.yaw) for p in poses], dtype=np.float32),
        "drawn_for": np.array(drawn_for, dtype=np.int32),
        "goal_index": np.array(goal_index, dtype=np.int32),
    }
    out.update(pair_labels(grid, poses, goal_index))
    return out


def make_house_views(house: House, config: GoalViewsConfig, texture_dir: Path | None = None) -> dict[str, np.ndarray]:
    grid = NavGrid.from_house(house)
    poses, drawn_for, goal_index = sample_views(grid, config, _house_rng(config, house))
    out = render_view_set(house, grid, poses, drawn_for, goal_index, config.width, config.height, texture_dir)
    out["fingerprint"] = np.array(config.fingerprint())
    return out


def house_views_done(path: Path, config: GoalViewsConfig) -> bool:
    if not path.is_file():
        return False
    try:
        with np.load(path) as z:
            return str(z["fingerprint"]) == config.fingerprint()
    except (OSError, ValueError, KeyError):
        return False


def write_house_views(house: House, out_dir: Path, config: GoalViewsConfig, texture_dir: Path | None = None) -> Path:
    path = out_dir / f"{house.name}.npz"
    if house_views_done(path, config):
        return path
    if path.exists():
        raise FileExistsError(f"{path} was made with other settings or code (GOAL_VIEWS_VERSION); "
                              f"remove it or choose another --out")
    data = make_house_views(house, config, texture_dir)
    tmp = path.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, **data)
    tmp.replace(path)
    return path

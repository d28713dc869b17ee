"""A shortest-path follower that turns the geodesic field to a goal into discrete actions.

Like habitat's ShortestPathFollower it is greedy and privileged: it reads the ground-truth distance field.
Each call looks ahead along the steepest-descent chain of the field from the agent's current cell (so it
re-plans from wherever sliding left it), aims at the farthest chain point still in line of sight, turns
toward it while the heading error exceeds half a turn step (7.5 deg, so turning cannot oscillate), else
moves forward, and stops within `goal_radius` of the goal.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from services.nav_types import FORWARD_STEP_M, MAX_EPISODE_STEPS, TURN_STEP_DEG, Action, Pose
from sim_worker.world.geodesic import distance_field
from sim_worker.world.motion import apply_action, wrap_angle
from sim_worker.world.navgrid import NavGrid

DEFAULT_LOOKAHEAD_M = 2.0


class ShortestPathFollower:
    """Greedy follower of the geodesic field to `goal_xy`; `next_action(pose)` returns one Action."""

    def __init__(
        self,
        grid: NavGrid,
        goal_xy: tuple[float, float],
        goal_radius: float = FORWARD_STEP_M,
        lookahead_m: float = DEFAULT_LOOKAHEAD_M,
        field_to_goal: np.ndarray | None = None,
    ) -> None:
        if goal_radius <= 0:
            raise ValueError(f"goal_radius must be > 0, got {goal_radius}")
        self.grid = grid
        self.goal = (float(goal_xy[0]), float(goal_xy[1]))
        self.goal_radius = goal_radius
        self.field = distance_field(grid, self.goal) if field_to_goal is None else field_to_goal
        self._lookahead_cells = max(2, int(round(lookahead_m / grid.cell)))
        self._tolerance = math.radians(TURN_STEP_DEG / 2)
        self._next = descent_pointers(self.field)
        self._last: tuple[Pose, Action] | None = None
        self._target_cache: tuple[tuple[float, float, bool], tuple[float, float] | None] | None = None

    def distance_to_goal(self, pose: Pose) -> float:
        return math.hypot(pose.x - self.goal[0], pose.y - self.goal[1])

    def next_action(self, pose: Pose) -> Action:
        """The next action from `pose`; STOP within goal_radius (Euclidean) of the goal."""
        if self.distance_to_goal(pose) <= self.goal_radius:
            return self._remember(pose, Action.STOP)
        # A forward move that did not move (pinned on a corner): aim at the very next chain cell instead,
        # which is adjacent and free, so the next move makes progress.
        pinned = self._last is not None and self._last[1] == Action.MOVE_FORWARD and self._last[0] == pose
        key = (pose.x, pose.y, pinned)
        if self._target_cache is None or self._target_cache[0] != key:  # a turn keeps the same waypoint
            self._target_cache = (key, self._waypoint(pose, near_only=pinned))
        target = self._target_cache[1]
        if target is None:  # not reachable from here (cannot happen on a connected grid): give up
            return self._remember(pose, Action.STOP)
        err = wrap_angle(math.atan2(target[1] - pose.y, target[0] - pose.x) - pose.yaw)
        if err > self._tolerance:
            return self._remember(pose, Action.TURN_LEFT)
        if err < -self._tolerance:
            return self._remember(pose, Action.TURN_RIGHT)
        return self._remember(pose, Action.MOVE_FORWARD)

    def _remember(self, pose: Pose, action: Action) -> Action:
        self._last = (pose, action)
        return action

    def _waypoint(self, pose: Pose, near_only: bool = False) -> tuple[float, float] | None:
        grid = self.grid
        i, j = grid.world_to_cell(pose.x, pose.y)
        if not grid.in_bounds(i, j) or not math.isfinite(self.field[i, j]):
            return None
        nx = grid.shape[1]
        flat: list[int] = []
        reached_goal_cell = False
        k = i * nx + j
        for _ in range(2 if near_only else self._lookahead_cells):
            k = int(self._next[k])
            if k < 0:
                reached_goal_cell = True
                break
            flat.append(k)
        ij = np.array([divmod(k, nx) for k in flat], dtype=np.int64).reshape(-1, 2)
        chain = [tuple(p) for p in grid.cells_to_world(ij)]
        if reached_goal_cell:
            chain.append(self.goal)
        if not chain:
            return self.goal
        if near_only:
            return chain[0]
        # farthest visible chain point; the chain is free, so its first point is always a fallback
        lo, hi = 0, len(chain) - 1
        if grid.segment_is_free((pose.x, pose.y), chain[hi]):
            return chain[hi]
        while hi - lo > 1:  # binary search on visibility: good enough along a descent chain
            mid = (lo + hi) // 2
            if grid.segment_is_free((pose.x, pose.y), chain[mid]):
                lo = mid
            else:
                hi = mid
        return chain[lo]


def descent_pointers(field: np.ndarray) -> np.ndarray:
    """For every cell, the flat index of its least 8-neighbour if lower than itself, else -1."""
    ny, nx = field.shape
    padded = np.pad(field, 1, constant_values=np.inf)
    best = field.copy()
    arg = np.full(field.shape, -1, dtype=np.int64)
    ii, jj = np.meshgrid(np.arange(ny), np.arange(nx), indexing="ij")
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            if di == 0 and dj == 0:
                continue
            shifted = padded[1 + di : 1 + di + ny, 1 + dj : 1 + dj + nx]
            better = shifted < best
            best = np.where(better, shifted, best)
            arg = np.where(better, (ii + di) * nx + (jj + dj), arg)
    arg[~np.isfinite(field)] = -1
    return arg.ravel()


@dataclass(frozen=True)
class FollowResult:
    """A simulated follower run: poses[0] is the start, then one pose per action (len(actions) + 1)."""

    poses: list[Pose]
    actions: list[Action]
    reached: bool  # stopped within goal_radius of the goal
    collisions: int
    path_length: float  # sum of the per-step moves (m)

    @property
    def final_pose(self) -> Pose:
        return self.poses[-1]

    @property
    def num_steps(self) -> int:
        return len(self.actions)


def follow(
    grid: NavGrid,
    start_pose: Pose,
    goal_xy: tuple[float, float],
    max_steps: int = MAX_EPISODE_STEPS,
    goal_radius: float = FORWARD_STEP_M,
    field_to_goal: np.ndarray | None = None,
) -> FollowResult:
    """Run the follower from start_pose with apply_action until it stops or max_steps actions are taken."""
    follower = ShortestPathFollower(grid, goal_xy, goal_radius=goal_radius, field_to_goal=field_to_goal)
    poses, actions = [start_pose], []
    collisions, length = 0, 0.0
    pose = start_pose
    for _ in range(max_steps):
        action = follower.next_action(pose)
        actions.append(action)
        if action == Action.STOP:
            poses.append(pose)
            break
        out = apply_action(grid, pose, action)
        collisions += int(out.collided)
        length += out.moved
        pose = out.pose
        poses.append(pose)
    reached = bool(actions) and actions[-1] == Action.STOP and follower.distance_to_goal(pose) <= goal_radius
    return FollowResult(poses=poses, actions=actions, reached=reached, collisions=collisions, path_length=length)

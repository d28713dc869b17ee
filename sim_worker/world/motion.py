"""The agent's discrete actions on the navigable grid, with collisions.

A forward move SLIDES along obstacles, like habitat-sim's default (`allow_sliding=True`): the 0.25 m move is
taken in sub-steps no longer than half a cell; when a sub-step would enter a non-free cell, the agent keeps
the component of the remaining motion along x or along y that stays free (the one that keeps more of the
motion, x first on a tie), and stops short when neither does. Any such contact counts as one collision for
the action. Because every accepted sub-step ends in a free cell, the agent can never end up inside an
obstacle or outside the house. Turns never collide.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from services.nav_types import FORWARD_STEP_M, TURN_STEP_DEG, Action, Pose
from sim_worker.world.navgrid import NavGrid


@dataclass(frozen=True)
class MoveOutcome:
    """Result of one action: the new pose, whether it touched an obstacle, how far it moved (m)."""

    pose: Pose
    collided: bool
    moved: float


def wrap_angle(a: float) -> float:
    """Angle in radians wrapped to [-pi, pi)."""
    return (a + math.pi) % (2 * math.pi) - math.pi


def apply_action(
    grid: NavGrid,
    pose: Pose,
    action: Action,
    forward_m: float = FORWARD_STEP_M,
    turn_deg: float = TURN_STEP_DEG,
) -> MoveOutcome:
    """Apply one action to a pose on free space; STOP leaves the pose unchanged."""
    action = Action.parse(action)
    if action == Action.TURN_LEFT:
        return MoveOutcome(Pose(pose.x, pose.y, wrap_angle(pose.yaw + math.radians(turn_deg))), False, 0.0)
    if action == Action.TURN_RIGHT:
        return MoveOutcome(Pose(pose.x, pose.y, wrap_angle(pose.yaw - math.radians(turn_deg))), False, 0.0)
    if action == Action.STOP:
        return MoveOutcome(pose, False, 0.0)
    return _forward(grid, pose, forward_m)


def _forward(grid: NavGrid, pose: Pose, distance: float) -> MoveOutcome:
    if not grid.is_free(pose.x, pose.y):
        raise ValueError(f"pose {pose} is not on free space of house {grid.house_name!r}")
    n = max(1, int(math.ceil(distance / (0.5 * grid.cell))))
    dx, dy = math.cos(pose.yaw) * distance / n, math.sin(pose.yaw) * distance / n
    x, y = pose.x, pose.y
    collided = False
    for _ in range(n):
        if grid.is_free(x + dx, y + dy):
            x, y = x + dx, y + dy
            continue
        collided = True
        # slide: keep the axis component of this sub-step that stays free, larger component first
        options = [(dx, 0.0), (0.0, dy)] if abs(dx) >= abs(dy) else [(0.0, dy), (dx, 0.0)]
        for sx, sy in options:
            if (sx or sy) and grid.is_free(x + sx, y + sy):
                x, y = x + sx, y + sy
                break
        else:
            break  # blocked on both axes: stop short
    moved = math.hypot(x - pose.x, y - pose.y)
    return MoveOutcome(Pose(x, y, pose.yaw), collided, moved)

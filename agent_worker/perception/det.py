"""The deterministic waypoint-to-action rule ("Det" in the paper's ablation), from the authors' early agents.

Turn toward the click when |x - W/2| > W/10; otherwise move forward unless the click is below y = 0.6 H (then
turn toward its side: the target is at the agent's feet, so re-aim); never step forward into an obstacle: when
the mean depth of rows [0.3H:] x columns [0.3W:0.6W] is <= 0.4 m, turn toward the click's side instead.
"""

from __future__ import annotations

import numpy as np

from services.nav_types import Action

OBSTACLE_DEPTH_M = 0.4


def ahead_window(depth: np.ndarray) -> np.ndarray:
    """The depth the rule checks for an obstacle ahead: rows [0.3H:], columns [0.3W:0.6W]."""
    h, w = depth.shape[:2]
    return depth[int(0.3 * h) :, int(0.3 * w) : max(int(0.6 * w), int(0.3 * w) + 1)]


def det_action(click_xy: tuple[float, float], depth: np.ndarray, width: int, height: int) -> Action:
    """click in pixels of a (width x height) image; depth (h, w) metres at any resolution."""
    x, y = click_xy
    side = Action.TURN_LEFT if x < width / 2 else Action.TURN_RIGHT
    if abs(x - width / 2) > width / 10:
        return side
    window = ahead_window(depth)
    if y > 0.6 * height or (window.size and float(window.mean()) <= OBSTACLE_DEPTH_M):
        return side
    return Action.MOVE_FORWARD

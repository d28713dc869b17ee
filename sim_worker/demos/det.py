"""The authors' deterministic rule (Det, REFERENCE.md section 2) that turns a point click into actions: a turn
when the click is off centre, then a forward move unless the click is at the operator's feet or the view ahead
is blocked. The simulated teleoperator (sim_worker/demos/teleop.py) clicks; this rule acts."""

from __future__ import annotations

import math

import numpy as np

from services.nav_types import Action

DET_TURN_BAND = 0.1  # |x - W/2| > W/10 turns
DET_FORWARD_ROW = 0.6  # no forward move when the click is below y = 0.6 H
DET_OBSTACLE_DEPTH_M = 0.4  # no forward move when the mean depth of the window is <= this


def det_window_mean(depth: np.ndarray) -> float:
    """Mean depth (m) of rows [0.3 H:] x columns [0.3 W:0.6 W], the window the authors' rule checks."""
    h, w = depth.shape[:2]
    window = depth[int(0.3 * h):, int(0.3 * w):max(int(0.6 * w), int(0.3 * w) + 1)]
    return float(window.mean()) if window.size else math.inf


def det_moves(click: tuple[float, float], depth: np.ndarray, width: int, height: int) -> list[Action]:
    """The moves one click produces under the authors' rule: a turn when |x - W/2| > W/10, then a forward
    move unless the click is below y = 0.6 H or the depth window's mean is <= 0.4 m (checked on `depth`).

    In the authors' tool the forward move's depth check ran on the image after the turn; the teleoperator
    here clicks afresh on every frame and executes only the first move (see `det_first`).
    """
    x, y = float(click[0]), float(click[1])
    moves: list[Action] = []
    if abs(x - width / 2) > width * DET_TURN_BAND:
        moves.append(Action.TURN_LEFT if x < width / 2 else Action.TURN_RIGHT)
    if y <= DET_FORWARD_ROW * height and det_window_mean(depth) > DET_OBSTACLE_DEPTH_M:
        moves.append(Action.MOVE_FORWARD)
    return moves


def det_first(click: tuple[float, float], depth: np.ndarray, width: int, height: int) -> Action | None:
    """The single action a click leads to on this frame: the rule's first move, or None (it gives none)."""
    x = float(click[0])
    if abs(x - width / 2) > width * DET_TURN_BAND:
        return Action.TURN_LEFT if x < width / 2 else Action.TURN_RIGHT
    moves = det_moves(click, depth, width, height)
    return moves[0] if moves else None

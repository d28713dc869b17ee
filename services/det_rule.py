"""The authors' deterministic rule (Det, REFERENCE.md section 2) that turns a point click into actions.

A turn when the click is off centre (|x - W/2| > W/10), then a forward move unless the click is at the
operator's feet (below y = 0.6 H) or the view ahead is blocked (the mean depth of rows [0.3 H:] x columns
[0.3 W:0.6 W] is <= 0.4 m). Both rooms use it: the simulated teleoperator's clicks become actions by it
(`det_first`, `det_moves`), and FeudalNav's "Det" worker turns its waypoints into actions by it (`det_action`).
"""

from __future__ import annotations

import math

import numpy as np

from services.nav_types import Action

DET_TURN_BAND = 0.1  # |x - W/2| > W/10 turns
DET_FORWARD_ROW = 0.6  # no forward move when the click is below y = 0.6 H
DET_OBSTACLE_DEPTH_M = 0.4  # no forward move when the mean depth of the window is <= this


def ahead_window(depth: np.ndarray) -> np.ndarray:
    """The depth the rule checks for an obstacle ahead: rows [0.3 H:], columns [0.3 W:0.6 W] (at least one)."""
    h, w = depth.shape[:2]
    return depth[int(0.3 * h):, int(0.3 * w):max(int(0.6 * w), int(0.3 * w) + 1)]


def det_window_mean(depth: np.ndarray) -> float:
    """Mean depth (m) of the window ahead; infinite (nothing ahead) for an empty image."""
    window = ahead_window(depth)
    return float(window.mean()) if window.size else math.inf


def _turn(x: float, width: int) -> Action | None:
    if abs(x - width / 2) > width * DET_TURN_BAND:
        return Action.TURN_LEFT if x < width / 2 else Action.TURN_RIGHT
    return None


def _forward_allowed(y: float, depth: np.ndarray, height: int) -> bool:
    return y <= DET_FORWARD_ROW * height and det_window_mean(depth) > DET_OBSTACLE_DEPTH_M


def det_moves(click: tuple[float, float], depth: np.ndarray, width: int, height: int) -> list[Action]:
    """The moves one click produces: a turn when off centre, then a forward move where allowed (on `depth`).

    In the authors' tool the forward move's depth check ran on the image after the turn; the teleoperator
    here clicks afresh on every frame and executes only the first move (see `det_first`).
    """
    x, y = float(click[0]), float(click[1])
    turn = _turn(x, width)
    moves = [turn] if turn is not None else []
    if _forward_allowed(y, depth, height):
        moves.append(Action.MOVE_FORWARD)
    return moves


def det_first(click: tuple[float, float], depth: np.ndarray, width: int, height: int) -> Action | None:
    """The single action a click leads to on this frame: the rule's first move, or None (it gives none)."""
    moves = det_moves(click, depth, width, height)
    return moves[0] if moves else None


def det_action(click: tuple[float, float], depth: np.ndarray, width: int, height: int) -> Action:
    """The Det worker's action for a waypoint: the rule's first move, or, where it gives none (the waypoint at
    the agent's feet, or blocked ahead), a turn toward the waypoint's side, so that the agent re-aims.

    click in pixels of a (width x height) image; depth (h, w) metres at any resolution.
    """
    first = det_first(click, depth, width, height)
    if first is not None:
        return first
    return Action.TURN_LEFT if float(click[0]) < width / 2 else Action.TURN_RIGHT

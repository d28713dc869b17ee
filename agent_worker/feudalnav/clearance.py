"""Keeping clear: a deviation from the paper, kept because val said so (agent README, "Keeping clear").

The worker's forward move is a 0.25 m step; the world counts a collision whenever the body touches an obstacle on
the way, sliding or not. Before a forward move of the hierarchy the agent reads its own depth image as a range scan:
every pixel below the horizon is back-projected (pinhole camera, planar depth, camera at CAMERA_HEIGHT_M, pitch 0,
HFOV_DEG), points above the floor are obstacles, and when one lies in the corridor the step would sweep
(``half_width_m`` either side of the camera's line, up to the step plus that width ahead) the move becomes a turn
away from the corridor's obstacles (toward the waypoint's side where they lie straight ahead). The agent keeps
turning that way, whatever the worker says, until the corridor is clear and then takes the forward move, or gives
the worker back its say after ``max_turns``: a single turn aside would be turned back at once by a worker that
still sees its waypoint ahead, a left-right dither that makes no progress.
It sees what the camera sees: an obstacle lower than the camera's lowest ray at that range is not in the image
(furniture under about 1 m within 0.2 m). Such an obstacle shows itself when a forward move of the hierarchy barely
changes the view (blocked, or sliding a few millimetres along an obstacle faced head-on): the next forward move of
the hierarchy becomes a turn of at least ``bump_turns`` toward the waypoint's side (the side with more free depth
where the waypoint is straight ahead), on until the corridor is clear.
Near the estimated goal (within ``near_goal_m`` of the goal estimate) the hierarchy moves as it likes: goal views
often face a wall or furniture at close range, and a turn away from it would take the view the stop rule waits for.
The geometry is the service camera's (as homing's bearings are): observations from another camera need
``clearance_m=0``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from agent_worker.feudalnav.unstuck import freer_side
from services.nav_types import CAMERA_HEIGHT_M, FORWARD_STEP_M, HFOV_DEG, Action, focal_px

FLOOR_TOLERANCE_M = 0.03  # points this close to the floor are floor
# mean |depth change| (m) below which a forward move counts as a bump: a full step changes a frame by more, a
# blocked move or a slide of millimetres by less (bench_clearance.py measures both)
BUMP_CHANGE_M = 0.025
_CENTRED_M = 0.02  # corridor obstacles whose mean offset is this small lie straight ahead
_NONE = np.zeros(0, np.float32)


@lru_cache(maxsize=8)
def _rays(width: int, height: int, hfov_deg: float) -> tuple[int, np.ndarray, np.ndarray]:
    """First row below the horizon, and per pixel of those rows the lateral and downward offset per metre of depth."""
    f = focal_px(width, hfov_deg)
    top = height // 2
    u = (np.arange(width, dtype=np.float32) + 0.5 - width / 2.0) / f
    v = (np.arange(top, height, dtype=np.float32) + 0.5 - height / 2.0) / f
    shape = (height - top, width)
    lateral = np.ascontiguousarray(np.broadcast_to(u[None, :], shape))
    return top, lateral, np.ascontiguousarray(np.broadcast_to(v[:, None], shape))


def corridor_obstacles(depth: np.ndarray, half_width_m: float, *, hfov_deg: float = HFOV_DEG,
                       camera_height_m: float = CAMERA_HEIGHT_M, step_m: float = FORWARD_STEP_M) -> np.ndarray:
    """Lateral offsets (m, positive right) of the obstacle points in the corridor a forward step sweeps."""
    h, w = depth.shape[:2]
    top, lateral, down = _rays(w, h, float(hfov_deg))
    z = depth[top:].astype(np.float32, copy=False)
    x = z * lateral
    above_floor = camera_height_m - z * down > FLOOR_TOLERANCE_M
    inside = above_floor & (z > 0) & (z <= step_m + half_width_m) & (np.abs(x) < half_width_m)
    return x[inside]


@dataclass
class Clearance:
    half_width_m: float = 0.0  # corridor half-width (body radius plus a margin); 0 = off
    max_turns: int = 6  # 90 deg
    bump_turns: int = 3  # 45 deg; 0 = bumps are left to the escape (feudalnav.unstuck)
    near_goal_m: float = 1.5  # no corridor check within this distance of the goal estimate (0: everywhere)
    near_goal_bumps: bool = False  # a bump there still starts a turn
    # a forward move whose forward part, read from the frames (unstuck.forward_progress), is under this also counts
    # as a bump: a slide along an obstacle beside the body, which changes the view; 0 = off
    stall_m: float = 0.0
    vetoes: int = field(default=0, init=False)  # forward moves turned aside this episode, for diagnostics
    bump_vetoes: int = field(default=0, init=False)  # of those, after a bump
    _turn: Action | None = field(default=None, init=False)  # the turn under way
    _turns: int = field(default=0, init=False)
    _min_turns: int = field(default=0, init=False)

    def __post_init__(self) -> None:
        if self.half_width_m < 0:
            raise ValueError(f"clearance half-width must be >= 0 (0 = off), got {self.half_width_m}")
        if self.stall_m < 0:
            raise ValueError(f"clearance stall threshold must be >= 0 (0 = off), got {self.stall_m}")
        if self.max_turns < 1 or not 0 <= self.bump_turns <= self.max_turns:
            raise ValueError(f"clearance needs max_turns >= 1 and 0 <= bump_turns <= max_turns, got "
                             f"max_turns={self.max_turns} bump_turns={self.bump_turns}")

    def reset(self) -> None:
        self.vetoes, self.bump_vetoes, self._turn, self._turns, self._min_turns = 0, 0, None, 0, 0

    def check(self, action: Action, depth: np.ndarray, waypoint_x: float, last_change: float | None = None,
              goal_m: float | None = None, progress: Callable[[], float | None] | None = None) -> Action:
        """The hierarchy's ``action``, or, for a forward move into the corridor's obstacles (or after a bump) and
        until the corridor is clear, the turn away from them. ``last_change``: the mean |depth change| the last
        action made if it was a forward move (None otherwise); ``goal_m``: the goal estimate's distance, if any;
        ``progress``: gives that move's forward part (m) as the frames show it, or None (asked only with stall_m)."""
        if self.half_width_m <= 0:
            return action
        near = goal_m is not None and goal_m < self.near_goal_m
        if near and (not self.near_goal_bumps or (self._turn is not None and self._min_turns == 0)):
            self._turn = None  # near the goal a corridor turn under way ends; bumps count only with near_goal_bumps
            return action
        if self._turn is None and action != Action.MOVE_FORWARD:
            return action
        xs = _NONE if near else corridor_obstacles(depth, self.half_width_m)
        if self._turn is not None:
            if xs.size == 0 and self._turns >= self._min_turns:
                self._turn = None
                return Action.MOVE_FORWARD
            if self._turns >= self.max_turns:
                self._turn = None
                return action
            self._turns += 1
            return self._turn
        stalled = self.stall_m > 0 and progress is not None and (p := progress()) is not None and p < self.stall_m
        bumped = self.bump_turns > 0 and ((last_change is not None and last_change < BUMP_CHANGE_M) or stalled)
        if xs.size == 0 and not bumped:
            return action
        self.vetoes += 1
        self._turns, self._min_turns = 1, 0
        offset = float(xs.mean()) if xs.size else 0.0
        if bumped:
            self.bump_vetoes += 1
            self._min_turns = self.bump_turns
            self._turn = (freer_side(depth) if abs(waypoint_x - 0.5) < 0.05
                          else Action.TURN_LEFT if waypoint_x < 0.5 else Action.TURN_RIGHT)
        elif abs(offset) < _CENTRED_M:
            self._turn = Action.TURN_LEFT if waypoint_x < 0.5 else Action.TURN_RIGHT
        else:
            self._turn = Action.TURN_LEFT if offset > 0 else Action.TURN_RIGHT
        return self._turn

    def blocked(self, depth: np.ndarray) -> bool:
        """The depth image shows an obstacle in the next forward move's corridor (False when the check is off)."""
        return self.half_width_m > 0 and corridor_obstacles(depth, self.half_width_m).size > 0

    def cancel(self) -> None:
        """Another rule took this step (the stop, an escape, a look-around): the turn under way ends."""
        self._turn = None

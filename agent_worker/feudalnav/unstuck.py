"""Getting unstuck: a deviation from the paper, kept because val dev said so (agent README).

Closed-loop probes on the val dev subset found most episodes that ran out of steps motionless for their last
hundreds of steps: either pressing forward into an obstacle the camera does not show (below its field of view, or a
corner the body catches; the view is clear, the move is blocked) or turning left and right in place around a
waypoint that flips sides. The agent can tell both apart from its own frames: a forward move that leaves the
depth image unchanged did not move. After ``window`` steps without a single forward move that changed the
view, the agent turns toward the side with more free depth (at least ``min_turns`` steps, until the view ahead is
clear or ``max_turns``) and then moves forward ``forward_steps`` times; a move that is blocked again sends it
back to turning the same way. The hierarchy decides every other step, and the stop rule always has priority.
A slide along an obstacle the body catches changes the view by more than a blocked move and takes the camera a few
centimetres: with ``stall_m`` set, a forward move whose forward part (forward_progress) is under it counts as blocked
too, for the window and for the escape's own moves (not for ``bumped``, which homing's dead reckoning reads: a slide
near the goal still moves the agent there, and undoing it sends the agent on into what it slid along).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np

from services.det_rule import ahead_window
from services.nav_types import DEPTH_MAX_M, FORWARD_STEP_M, Action

# mean |depth change| (m) below which a forward move did not move the camera (a blocked move renders the same view)
BLOCKED_CHANGE_M = 0.005
CLEAR_AHEAD_M = 1.0  # mean depth of the Det rule's window (services.det_rule) that counts as a clear way ahead


def ahead_depth(depth: np.ndarray) -> float:
    """Mean depth of the window the Det rule looks at (services.det_rule.ahead_window)."""
    window = ahead_window(depth)
    return float(window.mean()) if window.size else 0.0


def forward_progress(before: np.ndarray, after: np.ndarray) -> float | None:
    """How far (m) a forward move took the camera along its heading, read from the depth near the image centre.

    Moving forward by d lowers the planar depth of every static point ahead by d, and the points near the centre of
    expansion stay near the centre: the median drop of the central patch's depth, pixel by pixel, is the move's
    forward part. A slide along an obstacle beside the body changes the view but makes little of it. None where the
    patch holds no usable depth (nearer than the step, or at the sensor's range)."""
    h, w = before.shape[:2]
    rows, cols = slice(h // 2 - h // 8, h // 2 + h // 8 + 1), slice(w // 2 - w // 10, w // 2 + w // 10 + 1)
    a, b = before[rows, cols], after[rows, cols]
    usable = (a > FORWARD_STEP_M) & (a < DEPTH_MAX_M - 0.5) & (b > 0.0) & (b < DEPTH_MAX_M - 0.5)
    if usable.mean() < 0.5:
        return None
    return float(np.median((a - b)[usable]))


def freer_side(depth: np.ndarray) -> Action:
    """The turn toward the image third with the larger mean depth (left on a tie)."""
    w = depth.shape[1]
    left, right = float(depth[:, : w // 3].mean()), float(depth[:, w - w // 3 :].mean())
    return Action.TURN_LEFT if left >= right else Action.TURN_RIGHT


@dataclass
class Unstuck:
    window: int = 12  # steps without an effective forward move that start an escape; 0 = never
    min_turns: int = 4  # 60 deg
    max_turns: int = 12  # 180 deg
    forward_steps: int = 4
    stall_m: float = 0.0  # a forward move with a smaller forward part (m) counts as blocked; 0 = off
    escapes: int = field(default=0, init=False)  # per episode, for diagnostics
    bumps: int = field(default=0, init=False)  # forward moves that did not move the camera
    stalls: int = field(default=0, init=False)  # forward moves that changed the view and went under stall_m

    def __post_init__(self) -> None:
        if (self.window < 0 or self.min_turns < 1 or self.max_turns < self.min_turns or self.forward_steps < 1
                or self.stall_m < 0):
            raise ValueError(f"bad Unstuck settings: window={self.window} min_turns={self.min_turns} "
                             f"max_turns={self.max_turns} forward_steps={self.forward_steps} stall_m={self.stall_m}")
        self.reset()

    def reset(self) -> None:
        self._prev: np.ndarray | None = None
        self._last: Action | None = None
        self._moved: deque[bool] = deque(maxlen=max(self.window, 1))
        self._phase: str | None = None  # None | "turn" | "forward"
        self._turn = Action.TURN_LEFT
        self._count = 0
        self._bumped = self._stalled = False
        self.last_change: float | None = None  # mean |depth change| of the last action, if a forward move
        self._before: np.ndarray | None = None  # the frame before the last forward move, for progress()
        self._progress: float | None = None
        self._progress_known = False  # progress() computed for the last forward move
        self.escapes = self.bumps = self.stalls = 0

    def observe(self, depth: np.ndarray) -> None:
        """The new frame's depth, before the step decides: did the last forward move change the view?"""
        moved = self._stalled = False
        self.last_change, self._before, self._progress_known = None, None, False
        if self._last == Action.MOVE_FORWARD and self._prev is not None and self._prev.shape == depth.shape:
            self.last_change = float(np.abs(depth - self._prev).mean())
            self._before = self._prev
            moved = self.last_change > BLOCKED_CHANGE_M
            self._bumped = not moved
            self.bumps += int(self._bumped)
            if moved and self.stall_m > 0:
                self._progress, self._progress_known = forward_progress(self._before, depth), True
                moved = self._progress is None or self._progress >= self.stall_m  # unreadable: the change decides
                self._stalled = not moved
                self.stalls += int(self._stalled)
        else:
            self._bumped = False
        self._prev = np.array(depth, dtype=np.float32, copy=True)
        self._moved.append(moved)

    def progress(self) -> float | None:
        """The last forward move's forward part read from its two frames (forward_progress), None if the last action
        was no forward move; computed only when asked for (stall_m here, or clearance_stall_m)."""
        if self._before is None or self._prev is None:
            return None
        if not self._progress_known:
            self._progress, self._progress_known = forward_progress(self._before, self._prev), True
        return self._progress

    def override(self, depth: np.ndarray, corridor_blocked: bool = False, near_goal: bool = False) -> Action | None:
        """The escape's action for this step, or None to let the hierarchy decide. ``corridor_blocked``: another
        check (feudalnav.clearance) sees an obstacle in the next step's way; the escape then turns on. ``near_goal``:
        the goal estimate is close; a stall (stall_m) there counts as a move (homing slides along furniture to its goal
        point, and an escape there takes it away only to come back)."""
        if self.window == 0:
            return None
        if near_goal and self._stalled:
            self._stalled = False
            self._moved[-1] = True
        if self._phase == "forward":
            if self._bumped or self._stalled or ahead_depth(depth) <= CLEAR_AHEAD_M / 2.5 or corridor_blocked:
                self._phase, self._count = "turn", 0  # blocked again: keep turning the same way
            elif self._count < self.forward_steps:
                self._count += 1
                return Action.MOVE_FORWARD
            else:
                self._phase = None
                self._moved.clear()
                return None
        if self._phase == "turn":
            if self._count >= self.max_turns or (self._count >= self.min_turns and ahead_depth(depth) >= CLEAR_AHEAD_M
                                                 and not corridor_blocked):
                self._phase, self._count = "forward", 1
                return Action.MOVE_FORWARD
            self._count += 1
            return self._turn
        if len(self._moved) == self.window and not any(self._moved):
            self._phase, self._count, self._turn = "turn", 1, freer_side(depth)
            self.escapes += 1
            return self._turn
        return None

    def record(self, action: Action) -> None:
        """The action the agent finally took this step."""
        self._last = action
        if action == Action.STOP:
            self._phase = None

    def hold(self) -> None:
        """Another rule turns in place on purpose (homing's look-around): those steps do not count as stuck."""
        self._moved.clear()

    @property
    def bumped(self) -> bool:
        """The last forward move did not change the view (set by observe)."""
        return self._bumped

    @property
    def active(self) -> bool:
        return self._phase is not None

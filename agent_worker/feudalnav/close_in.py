"""Closing in before a stop: a deviation from the paper, kept because val said so (agent README, "Closing in").

P(stop) is trained as "the goal pose within 1 m and 30 deg", and a view from a little farther back, facing the
goal, looks much the same, so many false stops end just beyond the success radius. Where the stop rule holds the
agent can first take a few steps toward the goal estimate (agent_worker.feudalnav.homing): it turns to the
estimate's bearing and moves forward, and stops once the steps are made, the estimate is within ``min_m`` (a step) or gone, or
a forward move was blocked. Without an estimate that leads (none, within ``min_m``, off to the side) it stops at once,
or, with ``ahead``, moves straight on instead. With ``confirm``, the view at the approach's end must confirm the
goal (the caller says whether it does) or the approach is given up and the hierarchy goes on, at most
MAX_UNCONFIRMED times an episode.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from services.nav_types import FORWARD_STEP_M, TURN_STEP_DEG, Action

_HALF_TURN = math.radians(TURN_STEP_DEG / 2)
MAX_TURNS = 6  # an approach makes at most its forward moves and this many turns
MAX_UNCONFIRMED = 3  # approaches given up for want of a confirming view, an episode; the next one stops regardless


@dataclass
class CloseIn:
    steps: int = 0  # forward moves toward the estimate before the stop (0: stop where the rule holds)
    max_bearing_deg: float = 45.0  # close in on an estimate within this bearing
    # without such an estimate (none, within min_m, off to the side: the stop rule held during a turn in place)
    # move straight ahead instead, the way the view that matched the goal faces; False: stop at once
    ahead: bool = False
    confirm: bool = False  # an approach ends in a stop only where its last view confirms the goal
    min_m: float = FORWARD_STEP_M  # an estimate this near or nearer leads nowhere: the approach stops there
    _left: int = field(default=0, init=False)  # forward moves still to make
    _moves: int = field(default=0, init=False)  # actions of this approach so far (turns included)
    _blind: bool = field(default=False, init=False)  # straight ahead, not on the estimate
    active: bool = field(default=False, init=False)
    started: int = field(default=0, init=False)  # approaches this episode
    unconfirmed: int = field(default=0, init=False)  # approaches given up this episode

    def reset(self) -> None:
        self._left, self._moves, self._blind, self.active, self.started = 0, 0, False, False, 0
        self.unconfirmed = 0

    def cancel(self) -> None:
        """Give up an approach under way (the partner said the goal is not here)."""
        self.active = False

    def _end(self, confirmed: bool) -> Action | None:
        self.active = False
        if not self.confirm or confirmed or self.unconfirmed >= MAX_UNCONFIRMED:
            return Action.STOP
        self.unconfirmed += 1
        return None

    def _usable(self, relative: tuple[float, float] | None) -> bool:
        return (relative is not None and relative[0] > self.min_m
                and abs(relative[1]) <= math.radians(self.max_bearing_deg))

    def step(self, stop_rule: bool, relative: tuple[float, float] | None, bumped: bool,
             confirmed: bool = True) -> Action | None:
        """STOP, an action of the approach under way or starting now, or None (no stop: the hierarchy decides).
        ``relative``: the goal estimate's (distance m, bearing rad); ``bumped``: the last forward move was blocked;
        ``confirmed``: this step's view confirms the goal (read where an approach ends, with ``confirm``)."""
        if not self.active:
            if not stop_rule:
                return None
            if self.steps <= 0 or not (self.ahead or self._usable(relative)):
                return Action.STOP
            self.active, self._left, self._moves, self._blind = True, self.steps, 0, not self._usable(relative)
            self.started += 1
        elif bumped or self._left <= 0 or (not self._blind and (relative is None or relative[0] <= self.min_m)):
            return self._end(confirmed)
        self._moves += 1
        if self._moves > self.steps + MAX_TURNS:  # turns that never line up (an estimate that keeps moving)
            return self._end(confirmed)
        bearing = 0.0 if self._blind or relative is None else relative[1]
        if bearing > _HALF_TURN:
            return Action.TURN_LEFT
        if bearing < -_HALF_TURN:
            return Action.TURN_RIGHT
        self._left -= 1
        return Action.MOVE_FORWARD

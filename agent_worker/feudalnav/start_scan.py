"""A full turn in place at the episode's start that places the goal from its best sighting only (`start_scan_best`,
an option; what it did on val: agent README, "Tried on val"), and look-arounds on the way (`scan_every_m`).

On curved episodes the goal is often near but out of the first view. The plain start scan (`start_scan`) is a
look-around: 23 turns that end 15 deg off the start heading and use up one of the episode's look-arounds, and every
view of it that passes alpha_k places the goal point, so false sightings facing elsewhere pull the estimate's mean
away. This scan turns 24 times, back to the start heading, is not one of the look-arounds, and keeps the single view
with the highest P(near) at or above alpha_k; once the turn is complete that view alone places the goal point (at
the pose it was seen from), and homing steers to it. The turn only looks: the stop rule waits until it is complete
(an NRNS episode starts at least 1.5 m from its goal, so a stop during the turn would be a false one).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

from services.nav_types import TURN_STEP_DEG

FULL_TURN = round(360 / TURN_STEP_DEG)  # 24 turns of 15 deg: every heading seen, the start heading again


class Sighting(NamedTuple):
    p_near: float
    x: float  # the goal point's normalised image column
    range_m: float
    pose: tuple[float, float, float]  # the dead-reckoned pose it was seen from


@dataclass
class StartScan:
    enabled: bool = False
    min_near: float = 0.0  # the best sighting places the goal only where its P(near) reaches this (0: any that passed alpha_k)
    turns_left: int = field(default=0, init=False)
    best: Sighting | None = field(default=None, init=False)  # the best sighting so far

    def reset(self) -> None:
        self.turns_left = FULL_TURN if self.enabled else 0
        self.best = None

    @property
    def active(self) -> bool:
        return self.turns_left > 0

    def sighting(self, p_near: float, x: float, range_m: float, pose: tuple[float, float, float]) -> None:
        """A view of the turn whose P(near) passed alpha_k: kept when it is the best so far."""
        if self.best is None or p_near > self.best.p_near:
            self.best = Sighting(p_near, x, range_m, pose)

    def turned(self) -> Sighting | None:
        """One turn of the scan made; when it was the last, the best sighting to place (or None)."""
        self.turns_left -= 1
        if self.turns_left > 0 or self.best is None:
            return None
        return self.best if self.best.p_near >= self.min_near else None


@dataclass
class WalkScan:
    """A look-around at the first step without a goal estimate once ``every_m`` metres (dead-reckoned) have been
    walked since the episode's start or the last look-around, at most ``max_scans`` an episode. Turns add no path
    length: an agent that passes within a metre of the goal facing elsewhere, or walks by a room the goal is seen
    from, would otherwise go on without seeing it."""

    every_m: float = 0.0  # 0 = off
    max_scans: int = 3
    scans: int = field(default=0, init=False)
    walked: float = field(default=0.0, init=False)  # since the episode's start or the last scan
    _xy: tuple[float, float] | None = field(default=None, init=False)

    def reset(self) -> None:
        self.scans, self.walked, self._xy = 0, 0.0, None

    def due(self, pose: tuple[float, float, float], estimate: bool, scanning: bool) -> bool:
        """Called once a step with the dead-reckoned pose: whether a scan should start here now. ``estimate``: a
        goal estimate steers; ``scanning``: a look-around is under way (it resets the count too)."""
        if self._xy is not None:
            self.walked += math.hypot(pose[0] - self._xy[0], pose[1] - self._xy[1])
        self._xy = (pose[0], pose[1])
        if scanning:
            self.walked = 0.0
            return False
        if self.every_m <= 0 or estimate or self.scans >= self.max_scans or self.walked < self.every_m:
            return False
        self.scans += 1
        self.walked = 0.0
        return True

"""Homing on the goal point: a deviation from the paper, kept because val dev said so (agent README).

In the paper the matched keypoints' mean steers the agent for the step they are seen; here many of the episodes
whose path came within 1 m of the goal did not end there (the goal slips out of view as the agent turns or
slides along a wall near it). The goal head's ``x`` (the goal point's image column) and ``range`` (its
distance) place the goal point in the agent's own dead-reckoned frame each step it is in sight; the estimate is
a decaying, confidence-weighted mean of those placements, kept while the goal is out of view, and the waypoint
follows it. P(stop) still decides the stop (stopping on the estimate itself did worse on val dev), and
``LookAround`` turns the agent in place where the estimate says it has arrived. Dead reckoning integrates the
agent's own actions; a forward move that did not change the view (agent_worker.feudalnav.unstuck) is taken back.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

from agent_worker.feudalnav.landmarks import dead_reckon
from services.nav_types import FORWARD_STEP_M, HFOV_DEG, Action, tan_half_fov

_TAN_HALF = tan_half_fov()


def bearing_of_x(x: float) -> float:
    """The bearing (rad, + = left) of normalised image column ``x`` of a pinhole camera of HFOV_DEG."""
    return math.atan((0.5 - x) * 2.0 * _TAN_HALF)


def x_of_bearing(bearing: float) -> float:
    """The inverse of bearing_of_x for one bearing, clipped to the image (0 = left border, 1 = right border); a
    bearing outside the view goes to its border, where agent_worker.training.goal.x_of_bearing (the training targets) clips
    tan's argument instead."""
    if abs(bearing) >= math.radians(HFOV_DEG / 2):
        return 0.0 if bearing > 0 else 1.0
    return min(1.0, max(0.0, 0.5 - math.tan(bearing) / (2.0 * _TAN_HALF)))


@dataclass
class GoalEstimate:
    decay: float = 0.85  # the weight an old placement keeps per step
    max_age: int = 40  # steps without a sighting after which the estimate is dropped
    # an estimate is trusted (relative() gives it) once its weight has reached this; then until it is dropped
    min_weight: float = 0.0
    pose: tuple[float, float, float] = field(default=(0.0, 0.0, 0.0), init=False)  # dead-reckoned x, y, yaw
    xy: tuple[float, float] | None = field(default=None, init=False)
    weight: float = field(default=0.0, init=False)
    age: int = field(default=0, init=False)  # steps since the last sighting
    sightings: int = field(default=0, init=False)
    trusted: bool = field(default=False, init=False)

    def reset(self) -> None:
        self.pose, self.xy, self.weight, self.age, self.sightings = (0.0, 0.0, 0.0), None, 0.0, 0, 0
        self.trusted = False

    def advance(self, action: Action) -> None:
        self.pose = dead_reckon(self.pose, action)
        if self.xy is not None:
            self.weight *= self.decay
            self.age += 1
            if self.age > self.max_age:
                self.drop()

    def undo_forward(self) -> None:
        """The last forward move was blocked: the agent did not move."""
        x, y, yaw = self.pose
        self.pose = (x - FORWARD_STEP_M * math.cos(yaw), y - FORWARD_STEP_M * math.sin(yaw), yaw)

    def measure(self, x: float, range_m: float, confidence: float,
                pose: tuple[float, float, float] | None = None,
                veto: Callable[[tuple[float, float]], bool] | None = None) -> None:
        """A sighting: the goal point at image column ``x``, ``range_m`` away, seen with ``confidence`` from the
        current pose (or from ``pose``, an earlier one of the same frame); ignored where ``veto`` rules its point out."""
        if not (math.isfinite(range_m) and math.isfinite(x)) or confidence <= 0:
            return
        px, py, yaw = self.pose if pose is None else pose
        b = yaw + bearing_of_x(x)
        pt = (px + range_m * math.cos(b), py + range_m * math.sin(b))
        if veto is not None and veto(pt):
            return
        if self.xy is None:
            self.xy, self.weight = pt, confidence
        else:
            w = self.weight + confidence
            self.xy = ((self.weight * self.xy[0] + confidence * pt[0]) / w, (self.weight * self.xy[1] + confidence * pt[1]) / w)
            self.weight = w
        self.age = 0
        self.sightings += 1
        self.trusted = self.trusted or self.weight >= self.min_weight

    def drop(self) -> None:
        """Forget the goal point (the pose stays)."""
        self.xy, self.weight, self.trusted = None, 0.0, False

    def relative(self) -> tuple[float, float] | None:
        """(distance m, bearing rad, + = left) of the estimated goal point from the current pose, or None (none, or
        not trusted yet)."""
        if self.xy is None or not self.trusted:
            return None
        px, py, yaw = self.pose
        dx, dy = self.xy[0] - px, self.xy[1] - py
        b = math.atan2(dy, dx) - yaw
        return math.hypot(dx, dy), math.atan2(math.sin(b), math.cos(b))


@dataclass
class LookAround:
    """A turn in place where the estimate puts the goal point. The goal image was taken facing one way and the
    stop rule recognises it only facing about that way; an agent that arrives from elsewhere passes over the goal
    facing another (on val dev, 7 of 60 episodes came within 0.03-0.88 m of the goal and timed out)."""

    near_m: float = 0.75  # start when the estimated goal point is closer than this
    turns: int = 23  # 345 deg, in steps of 15
    max_scans: int = 3  # per episode
    spacing_m: float = 1.0  # never twice within this distance (dead-reckoned)
    confidence_at: float = 0.0  # also start where this step's stop confidence is at least this (0: off)
    scans: int = field(default=0, init=False)
    # (the highest stop confidence over a scan's views, the goal estimate it started on) of the scan that has just
    # ended; None otherwise. Read by the agent, which may rule the estimate's place out (option look_rule_out)
    finished: tuple[float, tuple[float, float] | None] | None = field(default=None, init=False)

    def __post_init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self._left = 0
        self._spots: list[tuple[float, float]] = []
        self.scans = 0
        self._scanning, self._peak, self._target = False, 0.0, None
        self.finished = None

    def step(self, relative: tuple[float, float] | None, pose: tuple[float, float, float], confidence: float = 0.0,
             estimate: tuple[float, float] | None = None) -> Action | None:
        """The turn of a scan under way or starting now, or None to let the hierarchy decide. ``confidence``: this
        step's stop confidence; ``estimate``: the goal estimate's point (dead-reckoned), kept with a scan it starts."""
        self.finished = None
        if self._left > 0:
            self._peak = max(self._peak, confidence)
            self._left -= 1
            return Action.TURN_LEFT
        if self._scanning:  # this step's view is the scan's last
            self._scanning = False
            self.finished = (max(self._peak, confidence), self._target)
        near = relative is not None and relative[0] < self.near_m
        alike = 0.0 < self.confidence_at <= confidence  # a view half like the goal's: see the place from every side
        if not (near or alike) or self.scans >= self.max_scans or self.turns <= 0:
            return None
        if any(math.hypot(pose[0] - x, pose[1] - y) < self.spacing_m for x, y in self._spots):
            return None
        self._begin(pose, confidence, estimate)
        self._left = self.turns - 1
        return Action.TURN_LEFT

    def start(self, pose: tuple[float, float, float], counted: bool = True) -> None:
        """A scan here now, whatever the estimate says (the partner's beacon reached: agent_worker.feudalnav.beacon;
        a walk scan: feudalnav.start_scan.WalkScan); its spot kept like the others' and, where ``counted``, one of
        the episode's max_scans; it rules no estimate out."""
        if self.turns > 0 and self._left == 0:
            self._begin(pose, 0.0, None, counted)
            self._left = self.turns

    def _begin(self, pose: tuple[float, float, float], confidence: float, estimate: tuple[float, float] | None,
               counted: bool = True) -> None:
        self._spots.append((pose[0], pose[1]))
        self.scans += counted
        self._scanning, self._peak, self._target = True, confidence, estimate

    def cancel(self) -> None:
        self._left, self._scanning = 0, False  # a scan cut short says nothing of its place

    @property
    def active(self) -> bool:
        return self._left > 0

"""Places the human partner said the goal is not at (a deviation from the paper's MPM edit alone; option
feedback_not_here, kept because val said so: agent README, "Not here").

In the paper an "away" click on a landmark fills its MPM region in, so that exploration leaves it. The largest kind
of FeudalNav's failures here is the false stop: the goal head takes a look-alike view for the goal and the episode ends
before any click can change the way there. An "away" click on the node the agent is at also says "not here": the
agent's dead-reckoned position becomes a place it does not stop within ``radius_m`` of, a closing in under way is
given up, and a goal estimate there (placed by the look-alike) is dropped, as are later sightings that would place
the goal point there again.

The agent rules places out by itself too (option look_rule_out, off by default): a look-around at the goal estimate
whose best stop confidence stays low saw no goal there, so the estimate is dropped and later sightings that would
place the goal within ``radius_m`` of it are ignored; unlike the partner's places, these do not forbid a stop.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field


@dataclass
class NotHere:
    enabled: bool = True
    radius_m: float = 1.0
    rule_out: float = 0.0  # a look-around's best stop confidence below this rules its estimate out; 0 = never
    places: list[tuple[float, float]] = field(default_factory=list, init=False)
    unseen: list[tuple[float, float]] = field(default_factory=list, init=False)  # estimates the agent ruled out

    def reset(self) -> None:
        self.places, self.unseen = [], []

    def mark(self, xy: tuple[float, float]) -> bool:
        """The partner said "not here" where the agent is, at dead-reckoned ``xy``; False when disabled."""
        if self.enabled:
            self.places.append((float(xy[0]), float(xy[1])))
        return self.enabled

    def covers(self, xy: tuple[float, float]) -> bool:
        """``xy`` lies within ``radius_m`` of a place the partner ruled out."""
        return self._near(xy, self.places)

    def covers_sighting(self, xy: tuple[float, float]) -> bool:
        """A sighting that would place the goal point at ``xy`` is ignored: the partner or a look-around ruled it out."""
        return self._near(xy, self.places) or self._near(xy, self.unseen)

    def _near(self, xy: tuple[float, float], places: list[tuple[float, float]]) -> bool:
        return any(math.hypot(xy[0] - p[0], xy[1] - p[1]) < self.radius_m for p in places)

    def after_scan(self, finished: tuple[float, tuple[float, float] | None] | None,
                   estimate: tuple[float, float] | None) -> bool:
        """A look-around's (best stop confidence, the estimate it started on) when one has just ended: True when the
        current ``estimate`` is now ruled out (the caller drops it)."""
        if finished is None or finished[1] is None or finished[0] >= self.rule_out:
            return False
        self.unseen.append((float(finished[1][0]), float(finished[1][1])))
        return estimate is not None and self.covers_sighting(estimate)

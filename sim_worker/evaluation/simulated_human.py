"""A simulated human partner for jobs with hf_mode "simulated" (the paper's human-feedback protocol, automated).

The person of the paper watches the agent's landmark graph (nodes at dead-reckoned positions) and nudges it:
"toward" a landmark to explore there again, "away" from one to leave it. The simulated partner does the same
with what a person who knows the house would know, the true geodesic distances:
- every ``check_every`` steps it looks at the agent's progress, the geodesic distance from its true pose to the
  goal; if that fell by at least ``progress_m`` since the last look, it leaves the agent alone;
- otherwise it places each landmark where the graph shows it (the dead-reckoned position, carried into the
  world frame by the start pose, so dead-reckoning drift misleads it as it would a person) and picks the node
  with the shortest geodesic distance to the goal: "toward" that node, unless the agent is already there, and
  "away" from the agent's current node when that one is more than ``away_margin_m`` farther from the goal; when
  the agent is at that best node and within ``here_m`` of the goal (it is there and does not stop), "toward" the
  node it is at: look here again;
- "not here" (``not_here``): on any step, where the agent's goal confidence (each step reply carries it, the
  live panel shows it to a person) is at least ``not_here_confidence`` while it is more than ``not_here_m`` from the
  goal, "away" on the node it is at: a person who sees the view and the goal image knows the agent took a
  look-alike for the goal; not again within ``not_here_spacing_m`` of an earlier such click. With it, the look's
  "away" comes only where the agent is more than ``not_here_m`` from the goal too (FeudalNav takes an "away" on its
  node as "not here" as well);
- at most ``max_interventions`` per episode. Nodes placed inside obstacles or outside the house are ignored.
The agent must declare the landmarks and interventions capabilities (services.agents.Capabilities: FeudalNav does, in
process and through RemoteAgent); any other agent is left alone.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from services.agents import capabilities, reported_confidence
from services.episodes import Episode
from services.nav_types import Pose
from sim_worker.world.env import HouseEnv


@dataclass
class SimulatedHuman:
    env: HouseEnv
    episode: Episode
    agent: Any
    check_every: int = 40
    progress_m: float = 0.5
    away_margin_m: float = 1.0
    here_m: float = 1.5
    max_interventions: int = 8
    not_here: bool = True
    not_here_confidence: float = 0.9
    not_here_m: float = 1.5  # as here_m: within it the agent is there
    not_here_spacing_m: float = 1.0
    log: list[dict[str, Any]] = field(default_factory=list)
    _last_distance: float = field(default=math.inf, init=False)
    _ruled_out: list[tuple[float, float]] = field(default_factory=list, init=False)  # true poses of "not here" clicks

    def __post_init__(self) -> None:
        if self.check_every < 1 or self.max_interventions < 0:
            raise ValueError("check_every must be >= 1 and max_interventions >= 0")
        self._last_distance = self.episode.geodesic_distance  # the first look compares with the start

    @property
    def _goal(self) -> tuple[float, float]:
        return self.episode.goal.x, self.episode.goal.y

    def _world(self, xy: tuple[float, float]) -> tuple[float, float]:
        s = self.episode.start
        c, si = math.cos(s.yaw), math.sin(s.yaw)
        return s.x + c * xy[0] - si * xy[1], s.y + si * xy[0] + c * xy[1]

    def _distance_from(self, xy: tuple[float, float]) -> float:
        return self.env.geodesic_to(self._goal, Pose(xy[0], xy[1], 0.0))

    def on_step(self, step: int) -> None:
        """Called by run_episode before each action."""
        caps = capabilities(self.agent)
        if step == 0 or not (caps.landmarks and caps.interventions) or len(self.log) >= self.max_interventions:
            return
        if self.not_here:
            self._doubt(step)
        if step % self.check_every:
            return
        now = self.env.geodesic_to(self._goal)
        progressed = now <= self._last_distance - self.progress_m
        self._last_distance = now
        if progressed:
            return
        nodes, current = self.agent.landmark_view()
        dist = {n: self._distance_from(self._world(xy)) for n, xy in nodes.items()}
        dist = {n: d for n, d in dist.items() if math.isfinite(d)}
        if not dist:
            return
        best = min(dist, key=lambda n: (dist[n], n))
        if best != current or now <= self.here_m:
            self._send(step, best, "toward")
        if (current is not None and current in dist and dist[current] > dist[best] + self.away_margin_m
                and (not self.not_here or now > self.not_here_m)):
            self._send(step, current, "away")

    def _doubt(self, step: int) -> None:
        confidence = reported_confidence(self.agent)
        if confidence is None or confidence < self.not_here_confidence:
            return
        here = (self.env.pose.x, self.env.pose.y)
        if any(math.hypot(here[0] - p[0], here[1] - p[1]) < self.not_here_spacing_m for p in self._ruled_out):
            return
        if self.env.geodesic_to(self._goal) <= self.not_here_m:
            return
        _, current = self.agent.landmark_view()
        if current is not None:
            self._ruled_out.append(here)
            self._send(step, current, "away")

    def _send(self, step: int, node_id: int, kind: str) -> None:
        if len(self.log) >= self.max_interventions:
            return
        k = len(self.log)
        self.agent.intervene({"intervention_id": f"simulated-{k}", "node_id": node_id, "kind": kind,
                              "source": "simulated"})
        self.log.append({"step": step, "node_id": node_id, "kind": kind})

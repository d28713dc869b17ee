"""What a human partner sees of a running episode: the sim worker publishes it in human-feedback mode.

Each step, before the agent acts, `LivePublisher.on_step` puts a LiveView on Keys.live_view(sim worker, lease): the current
first-person view and the goal image as JPEG, the agent's landmark graph as the agent worker last reported
it (node ids, dead-reckoned positions, the current node) and, where the api reads it (the lease's ``live_extras``),
the agent's goal confidence behind its last action: what the simulated partner (sim_worker.evaluation.simulated_human)
reads to tell that the agent takes a look-alike for the goal. The api keeps the newest per episode for the
dashboard, where the person picks a node and sends "toward" or "away" (POST /jobs/{id}/interventions).

A person needs time to look: the episode is paced to at least `step_s` per step (the lease option
``human_step_ms``, set by `feudalnav api --human-step-ms`; DEFAULT_HUMAN_STEP_MS otherwise).
"""

from __future__ import annotations

import base64
import logging
import time
from typing import Any

import cv2
import numpy as np

from services import bus
from services import messages as m
from services.agents import capabilities, reported_confidence
from services.nav_types import Observation

log = logging.getLogger(__name__)

DEFAULT_HUMAN_STEP_MS = 200.0  # 5 steps per second: a 500-step episode takes under two minutes
JPEG_QUALITY = 85


def jpeg_b64(rgb: np.ndarray, quality: int = JPEG_QUALITY) -> str:
    """An RGB uint8 image as base64 JPEG text."""
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR),
                           [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError(f"could not JPEG-encode an image of shape {rgb.shape}")
    return base64.b64encode(buf.tobytes()).decode("ascii")


def live_view(lease_id: str, step: int, view: Observation, goal_jpeg: str, agent: Any,
              with_confidence: bool = False) -> m.LiveView:
    """The LiveView of one step; the landmark graph comes from the agent's `landmark_view()` if it has one, the goal
    confidence (``with_confidence``) from its `last_goal_confidence` if it has one and it is a finite number."""
    caps = capabilities(agent)
    nodes: dict[int, tuple[float, float]] = {}
    current = None
    if caps.landmarks:
        nodes, current = agent.landmark_view()
    confidence = reported_confidence(agent) if with_confidence else None
    return m.LiveView(lease_id=lease_id, step_index=step,
                      landmarks=[[float(k), float(x), float(y)] for k, (x, y) in sorted(nodes.items())],
                      landmark_current=current, view_jpeg=jpeg_b64(view.rgb), goal_jpeg=goal_jpeg,
                      goal_confidence=confidence)


class LivePublisher:
    """`on_step` for sim_worker.evaluation.loop.run_episode: publish the live view, then wait out the step's pace."""

    def __init__(self, session: Any, sim_worker_id: str, lease_id: str, goal: Observation, agent: Any, step_s: float,
                 with_confidence: bool = False) -> None:
        self._session = session
        self.with_confidence = with_confidence
        self._key = bus.Keys.live_view(sim_worker_id, lease_id)
        self.lease_id = lease_id
        self.goal_jpeg = jpeg_b64(goal.rgb)
        self.agent = agent
        self.step_s = max(0.0, float(step_s))
        self.published = 0
        self._next = time.monotonic()

    def on_step(self, step: int, observation: Observation | None) -> None:
        now = time.monotonic()
        if now < self._next:
            time.sleep(self._next - now)
        self._next = time.monotonic() + self.step_s
        if observation is None:
            return
        try:
            self._session.put(self._key, m.encode(live_view(self.lease_id, step, observation, self.goal_jpeg, self.agent,
                                                             self.with_confidence)))
            self.published += 1
        except Exception as err:  # the live view is a courtesy: the episode goes on without it
            log.warning("live view of lease %s step %d not published: %s", self.lease_id, step, err)

"""The sim side's stand-in for an agent that lives in an agent worker: one request-reply over the bus per step
(RemoteAgent), with retries and the round trips it waited (what the sim worker's slot governor reads)."""

from __future__ import annotations

import dataclasses
import logging
import time
from typing import Any

import zenoh

from services import bus
from services import messages as m
from services.agents import Capabilities
from services.nav_types import Action, Observation
from sim_worker.service.slots import WaitMeter

log = logging.getLogger(__name__)


class AgentWorkerError(RuntimeError):
    """The agent worker failed a request or did not answer."""


class RemoteAgent:
    """An Agent whose decisions come from an agent worker over the bus (one request-reply per step).

    Its `capabilities` observe images until `describe()` asks the agent worker: an agent that ignores images
    (random) then gets none, so the episode loop skips rendering exactly as it does in process. It offers the
    other capabilities whatever the remote agent is (their values are None, or empty, where the remote agent has
    none). `last_goal_confidence` is
    the remote agent's, as its last step reply told it (None when it exposes none), read by the episode loop
    after each act as it reads an in-process agent's.
    """

    capabilities = Capabilities(observes=True, goal_confidence=True, waypoint=True, landmarks=True, interventions=True)
    last_goal_confidence: float | None = None
    last_waypoint: list[float] | None = None  # the agent's, when `want_waypoint` asked for it (kept frames)
    want_waypoint = False

    def __init__(
        self,
        session: zenoh.Session,
        worker_id: str,
        lease_id: str,
        agent_name: str,
        agent_options: dict[str, Any],
        *,
        caller_id: str,
        timeout_s: float = 30.0,
        retries: int = 2,
        writer: bus.ShmWriter | None = None,
        meter: WaitMeter | None = None,
    ) -> None:
        self._session = session
        self._meter = meter
        self.worker_id = worker_id
        self._key = bus.Keys.agent_step(worker_id, caller_id)  # the key names this sim worker (bus_acl)
        self.lease_id = lease_id
        self.agent_name = agent_name
        self.agent_options = dict(agent_options)
        self.timeout_s = timeout_s
        self.retries = retries
        self._writer = writer or bus.ShmWriter(enabled=False)
        self._index = 0
        self.round_trips: list[float] = []
        self._landmarks: dict[int, tuple[float, float]] = {}
        self._landmark_steps: dict[int, int] = {}  # node -> the step whose reply brought it (the step that made it)
        self._landmark_current: int | None = None

    def _call(self, req: m.StepRequest) -> m.StepReply:
        data = m.encode(req)
        for attempt in range(self.retries + 1):
            if attempt:
                time.sleep(min(0.2 * attempt, 1.0))
            t0 = time.perf_counter()
            raw = bus.get_one(self._session, self._key, self._writer.payload(data), self.timeout_s)
            if raw is None:
                log.warning("no reply from agent worker %s to %s of %s (try %d)", self.worker_id, req.op, self.lease_id, attempt + 1)
                continue
            self.round_trips.append(time.perf_counter() - t0)
            if self._meter is not None:
                self._meter.add(self.round_trips[-1])
            try:
                reply = m.decode(raw, m.StepReply)
            except m.MessageError as err:
                raise AgentWorkerError(f"agent worker {self.worker_id} sent a bad reply: {err}") from None
            assert isinstance(reply, m.StepReply)
            if reply.error is not None:
                raise AgentWorkerError(f"agent worker {self.worker_id}: {reply.error}")
            return reply
        raise AgentWorkerError(f"agent worker {self.worker_id} did not answer {req.op} of {self.lease_id} after {self.retries + 1} tries")

    def describe(self) -> bool:
        reply = self._call(m.StepRequest(op="describe", lease_id=self.lease_id, step_index=-1, agent_name=self.agent_name, agent_options=self.agent_options))
        observes = bool(reply.uses_observations) if reply.uses_observations is not None else True
        self.capabilities = dataclasses.replace(self.capabilities, observes=observes)
        return observes

    def reset(self, goal: Observation | None, *, seed: int) -> None:
        self._index = 0
        self._landmarks, self._landmark_steps, self._landmark_current = {}, {}, None
        self.last_goal_confidence = self.last_waypoint = None
        req = m.StepRequest(op="reset", lease_id=self.lease_id, step_index=-1, agent_name=self.agent_name,
                            agent_options=self.agent_options, seed=seed, observation=goal, want_waypoint=self.want_waypoint)
        try:
            self._call(req)
        except AgentWorkerError as err:
            if not self.want_waypoint:
                raise
            log.warning("reset asking for waypoints failed (%s); once more without (a schema-2 agent worker)", err)
            self.want_waypoint = False
            self._call(req.model_copy(update={"want_waypoint": False}))

    def act(self, observation: Observation | None) -> Action:
        reply = self._call(m.StepRequest(op="step", lease_id=self.lease_id, step_index=self._index, observation=observation))
        self._index += 1
        self.last_goal_confidence, self.last_waypoint = reply.goal_confidence, reply.waypoint
        for node in reply.landmarks or []:
            self._landmarks[int(node[0])] = (float(node[1]), float(node[2]))
            self._landmark_steps.setdefault(int(node[0]), self._index - 1)
        if reply.landmark_current is not None:
            self._landmark_current = reply.landmark_current
        return reply.to_action()

    def landmark_view(self) -> tuple[dict[int, tuple[float, float]], int | None]:
        """The agent's landmark graph as its replies told it: node -> dead-reckoned (x, y), and the current node."""
        return dict(self._landmarks), self._landmark_current

    def landmark_steps(self) -> dict[int, int]:
        """Node -> the step that made it (sim_worker.service.frames.landmark_nodes places it at that step's world pose)."""
        return dict(self._landmark_steps)

    def intervene(self, intervention: dict[str, Any]) -> None:
        self._call(m.StepRequest(op="intervention", lease_id=self.lease_id, step_index=max(self._index - 1, -1), intervention=intervention))

    def end(self) -> None:
        try:
            bus.get_one(self._session, self._key, m.encode(m.StepRequest(op="end", lease_id=self.lease_id, step_index=max(self._index - 1, -1))), 2.0)
        except Exception as err:
            log.debug("end of %s on %s not delivered: %s", self.lease_id, self.worker_id, err)

"""The agent worker: serves reset/step requests for many episodes at once over Zenoh.

It declares a liveliness token (Keys.liveliness("agent", id)) and a queryable on Keys.agent_serve(id): each sim
worker asks on its own key, Keys.agent_step(id, sim worker id). Each episode (named by its lease id) gets its own
Agent, built at reset by services.agent_registry.make_agent and kept to the sim worker that reset it (a request for it on
another sim worker's key gets an error reply, as does one on a wildcard key); requests that arrive together are
answered together, up to a cap of half the batchable episodes (so that the episodes form two halves that alternate
between the networks and the renderer, see AgentServer.batch_cap), and agents whose capabilities declare
`batched` (services.agents.Capabilities: the class's `act_batch(agents, observations) -> list[Action]`) get their
networks run once across all the episodes waiting. A malformed request gets an error reply and a logged error; the worker keeps
serving. An episode is forgotten at "end" or after `idle_timeout_s` without requests.

A request repeating the step index last answered gets the same reply again (the sender may retry after a
timeout without advancing the agent twice). A step reply carries the agent's `last_goal_confidence` read right
after the step (None for agents without one), which the sim side records for the goal-confidence AUC.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import zenoh
from pydantic import Field, field_validator

from services import bus
from services import messages as m
from services.agent_options import INFERENCE_BACKENDS, option_json
from services.agent_registry import agent_spec, agents, make_agent, resolve_factory
from services.agents import Agent, AgentSpec, capabilities, reported_confidence
from services.nav_types import Action

log = logging.getLogger(__name__)


class AgentWorkerSettings(bus.BusSettings):
    worker_id: str = Field(default_factory=lambda: bus.default_worker_id("agent"))
    max_episodes: int = Field(default=64, ge=1, description="episodes served at once")
    batch_window_ms: float = Field(default=2.0, ge=0.0, description="how long to wait for more steps to batch")
    max_batch: int = Field(default=0, ge=0, description="requests handled together; 0 = half the batchable episodes, rounded up")
    idle_timeout_s: float = Field(default=300.0, gt=0.0, description="forget an episode after this long without requests")
    agents: list[str] = Field(default_factory=list, description="agents to serve (empty: every non-privileged one installed)")
    backend: str | None = Field(
        default=None, description="inference backend of the agents that declare a `backend` option, where a job's "
                                  "options name none (agent_worker/nn/backends.py); unset: each agent's own default")

    @field_validator("backend")
    @classmethod
    def _known_backend(cls, value: str | None) -> str | None:
        if value is not None and value not in INFERENCE_BACKENDS:
            raise ValueError(f"backend must be one of {INFERENCE_BACKENDS}, got {value!r}")
        return value


def served_agents(names: Sequence[str] = ()) -> list[AgentSpec]:
    """The specs of the agents a worker serves: `names`, or every non-privileged registered agent; a ValueError
    names an agent that is unknown or privileged (the sim workers run those)."""
    if not names:
        return [spec for spec in agents().values() if not spec.privileged]
    out = []
    for name in names:
        spec = agent_spec(name)
        if spec.privileged:
            raise ValueError(f"agent {name!r} needs ground truth: the sim workers run it, not an agent worker")
        out.append(spec)
    return out


def with_backend(backend: str | None, specs: Sequence[AgentSpec]) -> Callable[[str, Mapping[str, Any]], Agent]:
    """make_agent, giving the agents that declare a `backend` option this worker's backend where a job names none."""
    if backend is None:
        return make_agent
    takes = {s.name for s in specs if any(o.name == "backend" for o in s.options)}

    def factory(name: str, options: Mapping[str, Any]) -> Agent:
        return make_agent(name, {"backend": backend, **options} if name in takes else options)

    return factory


def catalog(worker_id: str, specs: Sequence[AgentSpec]) -> m.AgentCatalog:
    """What the worker announces: each agent's name, version, options and the digest of its default weights (its
    factory is not imported for it)."""
    return m.AgentCatalog(agent_worker_id=worker_id, agents=[
        m.AgentOfferData(name=s.name, version=s.version, description=s.description[:2000],
                         options=[option_json(o) for o in s.options], checkpoint_digest=_default_digest(s)) for s in specs])


def _default_digest(spec: AgentSpec) -> str | None:
    try:
        return spec.checkpoint_digest(None)
    except Exception as err:  # a plugin's digest that fails: announced without one
        log.warning("agent %s: no checkpoint digest (%s: %s)", spec.name, type(err).__name__, err)
        return None


def batch_function(cls: type) -> Callable[[list[Any], list[Any]], list[Any]] | None:
    """The class's act_batch where its capabilities declare it (batched); None otherwise."""
    return cls.act_batch if capabilities(cls).batched else None  # type: ignore[attr-defined, no-any-return]


@dataclass
class _Episode:
    agent: Agent
    last_index: int = -1  # the step index last answered (reset is -1)
    last_reply: bytes = b""
    last_seen: float = field(default_factory=time.monotonic)
    interventions: set[str] = field(default_factory=set)
    landmarks_sent: int = 0  # landmark-graph nodes already reported to the sim worker
    want_waypoint: bool = False  # the reset asked for the agent's waypoint in each step reply (schema 3)
    caller: str | None = None  # the sim worker whose key the reset came on (None: no key given, AgentServer.handle)


@dataclass
class _Pending:
    req: m.StepRequest
    reply: bytes | None = None


class AgentServer:
    """The worker's logic without the bus: a batch of request payloads in, one reply payload each out."""

    def __init__(
        self,
        *,
        max_episodes: int = 64,
        idle_timeout_s: float = 300.0,
        factory: Callable[[str, Mapping[str, Any]], Agent] = make_agent,
        served: Sequence[str] | None = None,
    ) -> None:
        self.max_episodes = max_episodes
        self.served = None if served is None else frozenset(served)  # None: any agent the factory builds
        self.idle_timeout_s = idle_timeout_s
        self._factory = factory
        self.episodes: dict[str, _Episode] = {}
        self.rejected = 0
        self.steps = 0
        self.batches = 0
        self.busy_s = 0.0  # time spent handling batches (serve adds it): busy_s / wall is the worker's utilisation
        self._duplicates: list[tuple[int, _Episode]] = []

    # -------------------------------------------------------------------------------------- helpers
    def _reply(self, req: m.StepRequest, action: Action | None = None, error: str | None = None, uses_observations: bool | None = None,
               landmarks: tuple[list[list[float]], int | None] | None = None, goal_confidence: float | None = None,
               waypoint: list[float] | None = None) -> bytes:
        new, current = landmarks if landmarks is not None else (None, None)
        return bytes(m.encode(m.StepReply(lease_id=req.lease_id, step_index=req.step_index, action=None if action is None else int(action),
                                          error=error, uses_observations=uses_observations, landmarks=new, landmark_current=current,
                                          goal_confidence=goal_confidence, waypoint=waypoint)))

    @staticmethod
    def _waypoint(ep: _Episode) -> list[float] | None:
        """The agent's ``last_waypoint`` ((x, y) in 0..1 of the image) when the episode's reset asked for it."""
        value = ep.agent.last_waypoint if ep.want_waypoint and capabilities(ep.agent).waypoint else None  # type: ignore[attr-defined]
        try:
            xy = [float(value[0]), float(value[1])] if value is not None else None
        except (TypeError, ValueError, IndexError):
            return None
        return xy if xy is not None and all(math.isfinite(v) for v in xy) else None

    @staticmethod
    def _new_landmarks(ep: _Episode) -> tuple[list[list[float]], int | None] | None:
        """Nodes the agent's landmark graph (its ``landmark_view()``) made since the last reply, and its current node."""
        if not capabilities(ep.agent).landmarks:
            return None
        nodes, current = ep.agent.landmark_view()  # type: ignore[attr-defined]
        # the view lists nodes in the order they were made, so the new ones are its tail
        new = [[float(k), float(x), float(y)] for k, (x, y) in list(nodes.items())[ep.landmarks_sent :]]
        ep.landmarks_sent = len(nodes)
        return new, current

    def uses_observations(self, agent_name: str) -> bool:
        """Whether agent `agent_name` observes images, from the capabilities its factory declares (a class's
        `capabilities`), without building one."""
        if agent_spec(agent_name).privileged:
            raise ValueError(f"agent {agent_name!r} needs ground truth and is built by the sim side, not make_agent")
        if self._factory is not make_agent:
            return True
        return capabilities(resolve_factory(agent_name)).observes

    def _error(self, req: m.StepRequest, text: str) -> bytes:
        self.rejected += 1
        log.error("rejected %s request for episode %s step %d: %s", req.op, req.lease_id, req.step_index, text)
        return self._reply(req, error=text)

    def evict_idle(self, now: float | None = None) -> list[str]:
        now = time.monotonic() if now is None else now
        gone = [k for k, e in self.episodes.items() if now - e.last_seen > self.idle_timeout_s]
        for k in gone:
            log.info("forgetting idle episode %s", k)
            del self.episodes[k]
        return gone

    def batchable(self) -> int:
        return sum(1 for e in self.episodes.values() if batch_function(type(e.agent)) is not None)

    def batch_cap(self, max_batch: int = 0) -> int:
        """How many requests one batch takes. Auto (0): half the batchable episodes, rounded up. A batch of every
        episode would put them in lockstep (all wait for the networks, then the networks wait for all the renders);
        two halves alternate, so one half renders on the sim side while the networks run on the other."""
        if max_batch > 0:
            return max_batch
        return max(1, (self.batchable() + 1) // 2)

    def wants_more(self, pending: int, cap: int | None = None) -> bool:
        """Whether waiting a little could batch more: some batchable episode is not in this batch, under the cap."""
        batchable = self.batchable()
        cap = self.batch_cap() if cap is None else cap
        return batchable > 1 and pending < min(batchable, cap)

    # -------------------------------------------------------------------------------------- one batch
    def handle(self, payloads: list[bytes], callers: list[str | None] | None = None) -> list[bytes | str]:
        """A reply payload per request; a str is a reply error (the request was not a StepRequest at all).
        `callers`: the sim worker each request's key named (None: unknown): an episode answers only its own."""
        self.batches += 1
        out: list[bytes | str | None] = [None] * len(payloads)
        steps: list[tuple[int, m.StepRequest, _Episode]] = []
        now = time.monotonic()
        for i, payload in enumerate(payloads):
            try:
                req = m.decode(payload, m.StepRequest)
            except m.MessageError as err:
                self.rejected += 1
                log.error("rejected malformed step request (%d bytes): %s", len(payload), err)
                out[i] = f"malformed step request: {err}"
                continue
            assert isinstance(req, m.StepRequest)
            caller = callers[i] if callers is not None else None
            ep = self.episodes.get(req.lease_id)
            if ep is not None and ep.caller != caller and req.op != "describe":
                out[i] = self._error(req, f"episode {req.lease_id} belongs to sim worker {ep.caller!r}, not {caller!r}")
                continue
            out[i] = self._handle_one(i, req, now, steps, caller)
        self._run_steps(steps, out)
        for slot, ep in self._duplicates:
            out[slot] = ep.last_reply or None
        self._duplicates.clear()
        return [o if o is not None else "internal error: no reply" for o in out]

    def _handle_one(self, slot: int, req: m.StepRequest, now: float, steps: list[tuple[int, m.StepRequest, _Episode]],
                    caller: str | None = None) -> bytes | None:
        ep = self.episodes.get(req.lease_id)
        if req.op == "describe":
            if not req.agent_name:
                return self._error(req, "describe needs agent_name")
            try:
                return self._reply(req, uses_observations=self.uses_observations(req.agent_name))
            except Exception as err:
                return self._error(req, f"cannot describe agent {req.agent_name!r}: {err}")
        if req.op == "end":
            self.episodes.pop(req.lease_id, None)
            return self._reply(req)
        if req.op == "reset":
            if ep is not None and ep.last_index == -1 and ep.last_reply:
                ep.last_seen = now
                return ep.last_reply  # a retried reset
            if not req.agent_name:
                return self._error(req, "reset needs agent_name")
            if self.served is not None and req.agent_name not in self.served:
                return self._error(req, f"this agent worker does not serve agent {req.agent_name!r} (it serves {sorted(self.served)})")
            if req.step_index != -1:
                return self._error(req, f"reset must have step_index -1, got {req.step_index}")
            if req.lease_id not in self.episodes and len(self.episodes) >= self.max_episodes:
                self.evict_idle(now)
                if len(self.episodes) >= self.max_episodes:
                    return self._error(req, f"worker at capacity ({self.max_episodes} episodes)")
            try:
                agent = self._factory(req.agent_name, req.agent_options)
                uses = capabilities(agent).observes  # make_agent checked it against its declaration
                if uses and req.observation is None:
                    return self._error(req, f"reset needs the goal observation (agent {req.agent_name!r} uses images)")
                agent.reset(req.observation, seed=req.seed)  # type: ignore[arg-type]
            except Exception as err:
                return self._error(req, f"cannot start agent {req.agent_name!r}: {err}")
            reply = self._reply(req, uses_observations=uses)
            self.episodes[req.lease_id] = _Episode(agent=agent, last_index=-1, last_reply=reply, last_seen=now,
                                                   want_waypoint=req.want_waypoint, caller=caller)
            return reply
        if ep is None:
            return self._error(req, f"unknown episode {req.lease_id!r} (not reset here, ended, or forgotten)")
        ep.last_seen = now
        if req.op == "intervention":
            if req.intervention is None:
                return self._error(req, "intervention request without its intervention")
            iid = str(req.intervention.get("intervention_id", ""))
            if iid and iid in ep.interventions:
                return self._reply(req)
            if not capabilities(ep.agent).interventions:
                log.info("agent of episode %s takes no interventions; ignoring %s", req.lease_id, iid)
            else:
                try:
                    ep.agent.intervene(req.intervention)  # type: ignore[attr-defined]
                except Exception as err:
                    return self._error(req, f"intervention failed: {err}")
            ep.interventions.add(iid)
            return self._reply(req)
        # op == "step"
        if req.step_index == ep.last_index:
            return ep.last_reply  # a retried step: same answer, agent not advanced
        if req.step_index != ep.last_index + 1:
            return self._error(req, f"step {req.step_index} out of order (last answered {ep.last_index})")
        if req.observation is None and capabilities(ep.agent).observes:
            return self._error(req, "step needs an observation")
        for _, other, other_ep in steps:
            if other_ep is ep and other.step_index == req.step_index:
                self._duplicates.append((slot, ep))  # a retry that arrived with the original
                return None
        steps.append((slot, req, ep))
        return None

    def _run_steps(self, steps: list[tuple[int, m.StepRequest, _Episode]], out: list[Any]) -> None:
        if not steps:
            return
        groups: dict[type, list[tuple[int, m.StepRequest, _Episode]]] = {}
        for slot, req, ep in steps:
            groups.setdefault(type(ep.agent), []).append((slot, req, ep))
        for cls, members in groups.items():
            batch = batch_function(cls)
            actions: list[Action | Exception]
            if batch is not None and len(members) > 1:
                try:
                    actions = list(batch([ep.agent for _, _, ep in members], [req.observation for _, req, _ in members]))
                    if len(actions) != len(members):
                        raise RuntimeError(f"act_batch returned {len(actions)} actions for {len(members)} episodes")
                except Exception as err:
                    actions = [err] * len(members)
            else:
                actions = []
                for _, req, ep in members:
                    try:
                        actions.append(ep.agent.act(req.observation))
                    except Exception as err:
                        actions.append(err)
            for (slot, req, ep), action in zip(members, actions):
                if isinstance(action, Exception):
                    reply = self._error(req, f"agent failed: {action}")
                else:
                    reply = self._reply(req, Action.parse(action), landmarks=self._new_landmarks(ep),
                                        goal_confidence=reported_confidence(ep.agent), waypoint=self._waypoint(ep))
                    ep.last_index, ep.last_reply = req.step_index, reply
                    self.steps += 1
                out[slot] = reply


def _reply_err(query: Any, text: str) -> None:
    try:
        query.reply_err(text)
    except Exception as err:  # the asker may be gone
        log.warning("could not reply on %s: %s", query.key_expr, err)


def serve(session: zenoh.Session, settings: AgentWorkerSettings, stop: threading.Event, server: AgentServer | None = None,
          *, declare_token: bool = False) -> AgentServer:
    """Answer step requests until `stop` is set. `declare_token`: declare the worker's liveliness token once its
    queryables are up (the api asks for the catalog as soon as it sees the token)."""
    specs = served_agents(settings.agents)
    server = server or AgentServer(max_episodes=settings.max_episodes, idle_timeout_s=settings.idle_timeout_s,
                                   served=[s.name for s in specs], factory=with_backend(settings.backend, specs))
    key = bus.Keys.agent_serve(settings.worker_id)
    callback, inbox = bus.queue_handler()
    queryable = session.declare_queryable(key, callback)
    announcement = bytes(m.encode(catalog(settings.worker_id, specs)))

    def answer_catalog(query: Any) -> None:
        try:
            query.reply(query.key_expr, announcement)
        except Exception as err:  # the asker may be gone
            log.warning("could not answer the catalog query on %s: %s", query.key_expr, err)

    catalog_queryable = session.declare_queryable(bus.Keys.agent_catalog(settings.worker_id), answer_catalog)
    token = bus.declare_worker_token(session, "agent", settings.worker_id) if declare_token else None
    window = settings.batch_window_ms / 1000.0
    last_evict = time.monotonic()
    try:
        while not stop.is_set():
            try:
                first = inbox.get(timeout=0.2)
            except queue.Empty:
                first = None
            now = time.monotonic()
            if now - last_evict > min(30.0, server.idle_timeout_s / 2):
                server.evict_idle(now)
                last_evict = now
            if first is None:
                continue
            queries = [first]
            cap = server.batch_cap(settings.max_batch)
            deadline = time.monotonic() + window
            while len(queries) < cap:  # what stays in the inbox starts the next batch
                try:
                    queries.append(inbox.get_nowait())
                    continue
                except queue.Empty:
                    pass
                remaining = deadline - time.monotonic()
                if remaining <= 0 or not server.wants_more(len(queries), cap):
                    break
                try:
                    queries.append(inbox.get(timeout=remaining))
                except queue.Empty:
                    break
            t_busy = time.perf_counter()
            payloads, callers, asked = [], [], []
            for q in queries:
                asker = bus.Keys.parse_agent_step(str(q.key_expr))
                if asker is None:  # a wildcard key names no one sim worker (and a reply would reach every key's)
                    with q:
                        _reply_err(q, f"ask on {key.replace('*', '<sim worker id>')}")
                    continue
                p = q.payload
                payloads.append(p.to_bytes() if p is not None else b"")
                callers.append(asker[1])
                asked.append(q)
            replies = server.handle(payloads, callers)
            for q, reply in zip(asked, replies):
                with q:
                    if isinstance(reply, str):
                        _reply_err(q, reply)
                    else:
                        try:
                            q.reply(q.key_expr, reply)
                        except Exception as err:  # the asker may be gone
                            log.warning("could not reply on %s: %s", q.key_expr, err)
            server.busy_s += time.perf_counter() - t_busy
    finally:
        if token is not None:
            token.undeclare()
        queryable.undeclare()
        catalog_queryable.undeclare()
    return server


def main(settings: AgentWorkerSettings, stop: threading.Event | None = None) -> int:
    stop = stop or threading.Event()
    names = ", ".join(s.name for s in served_agents(settings.agents))  # an unknown agent fails here, before connecting
    conf = bus.client_config(settings.connect, shared_memory=settings.shared_memory, lease_s=settings.zenoh_lease_s)
    log.info("agent worker %s connecting to %s", settings.worker_id, ", ".join(settings.connect))
    with zenoh.open(conf) as session:
        log.info("agent worker %s serving %s on %s", settings.worker_id, names, bus.Keys.agent_serve(settings.worker_id))
        t0 = time.perf_counter()
        server = serve(session, settings, stop, declare_token=True)
        log.info("agent worker %s stopping: %d steps in %d batches, %d rejected, busy %.1f s of %.1f s",
                 settings.worker_id, server.steps, server.batches, server.rejected, server.busy_s, time.perf_counter() - t0)
    return 0

"""Agent worker logic and the RemoteAgent <-> agent worker round trip over a loopback router."""

from __future__ import annotations

import logging
import socket
import threading
import time

import numpy as np
import pytest
import zenoh

from agent_worker.serve.worker import AgentServer, AgentWorkerSettings, serve
from services import bus
from services import messages as m
from services.agent_registry import make_agent
from services.agents import Capabilities, RandomAgent
from services.nav_types import Action, Observation


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def obs(seed: int = 0, h: int = 6, w: int = 8) -> Observation:
    rng = np.random.default_rng(seed)
    return Observation(rgb=rng.integers(0, 256, (h, w, 3), dtype=np.uint8), depth=rng.uniform(0, 10, (h, w)).astype(np.float32))


def reset(ep: str, seed: int = 1, agent: str = "random", **options) -> bytes:
    return m.encode(m.StepRequest(op="reset", lease_id=ep, step_index=-1, agent_name=agent, agent_options=options, seed=seed, observation=obs(99)))


def step(ep: str, i: int) -> bytes:
    return m.encode(m.StepRequest(op="step", lease_id=ep, step_index=i, observation=obs(i)))


def reply(data: bytes | str) -> m.StepReply:
    assert isinstance(data, bytes), data
    r = m.decode(data, m.StepReply)
    assert isinstance(r, m.StepReply)
    return r


def reference_actions(seed: int, n: int, **options) -> list[int]:
    agent = make_agent("random", options)
    agent.reset(obs(99), seed=seed)
    return [int(agent.act(obs(i))) for i in range(n)]


def test_server_matches_in_process_agent_and_serves_many_episodes() -> None:
    server = AgentServer()
    assert reply(server.handle([reset("a", seed=1), reset("b", seed=2, stop_probability=0.2)])[0]).error is None
    got: dict[str, list[int]] = {"a": [], "b": []}
    for i in range(30):
        for ep, r in zip("ab", server.handle([step("a", i), step("b", i)])):
            got[ep].append(reply(r).to_action())
    assert got["a"] == reference_actions(1, 30)
    assert got["b"] == reference_actions(2, 30, stop_probability=0.2)


def test_retried_step_gets_the_same_reply_and_does_not_advance() -> None:
    server = AgentServer()
    server.handle([reset("a", seed=5)])
    first = server.handle([step("a", 0)])[0]
    assert server.handle([step("a", 0)])[0] == first
    both = server.handle([step("a", 1), step("a", 1)])  # a retry that arrives with the original
    assert both[0] == both[1]
    assert [reply(first).action, reply(both[0]).action] == reference_actions(5, 2)


def test_errors_are_replies_and_logged(caplog: pytest.LogCaptureFixture) -> None:
    server = AgentServer(max_episodes=1)
    caplog.set_level(logging.ERROR)
    out = server.handle([b"garbage", step("nobody", 0), reset("x", agent="no-such-agent"), reset("y", agent="oracle")])
    assert isinstance(out[0], str) and "malformed step request" in out[0]
    assert "unknown episode" in reply(out[1]).error
    assert "unknown agent" in reply(out[2]).error
    assert "ground truth" in reply(out[3]).error
    server.handle([reset("a")])
    assert "capacity" in reply(server.handle([reset("b")])[0]).error
    assert "out of order" in reply(server.handle([step("a", 3)])[0]).error
    assert server.rejected == 6
    assert "rejected malformed step request" in caplog.text
    assert reply(server.handle([step("a", 0)])[0]).error is None  # still serving


def test_describe_and_agents_that_ignore_images() -> None:
    server = AgentServer()
    describe = m.encode(m.StepRequest(op="describe", lease_id="a", step_index=-1, agent_name="random"))
    assert reply(server.handle([describe])[0]).uses_observations is False
    assert server.episodes == {}  # describing builds nothing
    bare_reset = m.encode(m.StepRequest(op="reset", lease_id="a", step_index=-1, agent_name="random", seed=4))
    assert reply(server.handle([bare_reset])[0]).uses_observations is False
    bare_steps = [reply(server.handle([m.encode(m.StepRequest(op="step", lease_id="a", step_index=i))])[0]).action for i in range(10)]
    assert bare_steps == reference_actions(4, 10)

    class Looking(RandomAgent):
        capabilities = Capabilities(observes=True)

    looking = AgentServer(factory=lambda name, options: Looking())
    assert "needs the goal observation" in reply(looking.handle([bare_reset])[0]).error
    looking.handle([reset("b")])
    assert "needs an observation" in reply(looking.handle([m.encode(m.StepRequest(op="step", lease_id="b", step_index=0))])[0]).error
    assert "ground truth" in reply(server.handle([m.encode(m.StepRequest(op="describe", lease_id="x", step_index=-1, agent_name="oracle"))])[0]).error


def test_end_and_idle_timeout_forget_episodes() -> None:
    server = AgentServer(idle_timeout_s=10.0)
    server.handle([reset("a"), reset("b")])
    server.handle([m.encode(m.StepRequest(op="end", lease_id="a", step_index=0))])
    assert set(server.episodes) == {"b"}
    assert server.evict_idle(time.monotonic() + 11.0) == ["b"]
    assert server.episodes == {}


def test_an_episode_answers_only_the_sim_worker_whose_key_reset_it() -> None:
    """Another sim worker (another step key) can neither step, nudge, end nor reset again someone else's episode."""
    server = AgentServer()
    assert reply(server.handle([reset("a")], ["sim-0"])[0]).error is None
    end = m.encode(m.StepRequest(op="end", lease_id="a", step_index=0))
    nudge = m.encode(m.StepRequest(op="intervention", lease_id="a", step_index=0, intervention={"intervention_id": "i", "node_id": 0, "kind": "toward"}))
    for foreign in (step("a", 0), end, nudge, reset("a")):
        err = reply(server.handle([foreign], ["sim-1"])[0]).error
        assert err == "episode a belongs to sim worker 'sim-0', not 'sim-1'"
    assert reply(server.handle([step("a", 0)], [None])[0]).error  # no key named: not the holder either
    assert server.rejected == 5 and server.episodes["a"].last_index == -1
    assert reply(server.handle([step("a", 0)], ["sim-0"])[0]).error is None
    assert reply(server.handle([end], ["sim-0"])[0]).error is None and server.episodes == {}


class BatchAgent(RandomAgent):
    capabilities = Capabilities(observes=False, batched=True)
    batches: list[int] = []

    @classmethod
    def act_batch(cls, agents: list["BatchAgent"], observations: list[Observation]) -> list[Action]:
        cls.batches.append(len(agents))
        return [a.act(o) for a, o in zip(agents, observations)]


def test_act_batch_runs_once_across_episodes() -> None:
    BatchAgent.batches = []
    server = AgentServer(factory=lambda name, options: BatchAgent())
    server.handle([reset(e) for e in "abc"])
    server.handle([step(e, 0) for e in "abc"])
    assert BatchAgent.batches == [3]
    assert server.wants_more(1) and not server.wants_more(3)


def test_batch_cap_splits_the_episodes_in_two_halves() -> None:
    server = AgentServer(factory=lambda name, options: BatchAgent())
    assert server.batch_cap() == 1  # nothing served yet
    server.handle([reset(e) for e in "abcde"])
    assert server.batch_cap() == 3  # 5 batchable episodes: halves of 3 and 2
    assert server.wants_more(2) and not server.wants_more(3)
    assert server.batch_cap(max_batch=8) == 8 and server.wants_more(4, cap=8)
    plain = AgentServer(factory=lambda name, options: RandomAgent())
    plain.handle([reset(e) for e in "ab"])
    assert plain.batch_cap() == 1 and not plain.wants_more(1)  # agents without act_batch are not batched


def test_only_a_declared_act_batch_is_used() -> None:
    from agent_worker.serve.worker import batch_function

    class Undeclared(RandomAgent):  # an act_batch the agent does not declare is not guessed at
        @staticmethod
        def act_batch(agents: list, observations: list) -> list:
            raise AssertionError("not declared")

    assert batch_function(RandomAgent) is None and batch_function(Undeclared) is None
    assert batch_function(BatchAgent) == BatchAgent.act_batch


def test_intervention_reaches_agent_once() -> None:
    seen: list[dict] = []

    class Listening(RandomAgent):
        capabilities = Capabilities(observes=False, interventions=True)

        def intervene(self, note: dict) -> None:
            seen.append(note)

    server = AgentServer(factory=lambda name, options: Listening())
    server.handle([reset("a")])
    note = m.encode(m.StepRequest(op="intervention", lease_id="a", step_index=-1, intervention={"intervention_id": "7", "node_id": 2, "kind": "away"}))
    assert reply(server.handle([note])[0]).error is None
    server.handle([note])
    assert seen == [{"intervention_id": "7", "node_id": 2, "kind": "away"}]


def test_step_replies_carry_new_landmarks_once() -> None:
    from agent_worker.feudalnav.landmarks import LandmarkGraph

    class Mapping(RandomAgent):
        capabilities = Capabilities(observes=False, landmarks=True)

        def __init__(self) -> None:
            super().__init__()
            self.landmarks = LandmarkGraph(px_per_unit=10.0)

        def landmark_view(self) -> tuple[dict[int, tuple[float, float]], int | None]:
            return {n.node_id: n.position_m for n in self.landmarks.nodes}, self.landmarks.current

        def landmark_steps(self) -> dict[int, int]:
            return {n.node_id: n.step for n in self.landmarks.nodes}

        def act(self, observation):
            self.landmarks.observe((float(len(self.landmarks.nodes)) if observation.rgb[0, 0, 0] % 2 else 0.0, 0.0))
            return super().act(observation)

    server = AgentServer(factory=lambda name, options: Mapping())
    server.handle([reset("a")])
    replies = [reply(server.handle([step("a", i)])[0]) for i in range(6)]
    sent = [node for r in replies for node in (r.landmarks or [])]
    ids = [int(n[0]) for n in sent]
    assert ids == sorted(set(ids)) and ids[0] == 0  # every node once, in order
    assert all(r.landmark_current is not None for r in replies)
    assert reply(server.handle([step("a", 5)])[0]) == replies[5]  # a retried step repeats its reply


class Confident(RandomAgent):
    """A random agent that exposes a goal confidence (a function of its step count), None before its first step."""

    capabilities = Capabilities(observes=False, goal_confidence=True)

    def __init__(self) -> None:
        super().__init__()
        self.k = 0
        self.last_goal_confidence: float | None = None

    def act(self, observation):
        self.k += 1
        self.last_goal_confidence = None if self.k == 2 else (self.k % 7) / 7
        return super().act(observation)


def test_step_replies_carry_the_goal_confidence() -> None:
    server = AgentServer(factory=lambda name, options: Confident() if name == "feudalnav" else RandomAgent())
    server.handle([reset("a", agent="feudalnav"), reset("b")])
    got = [[reply(r).goal_confidence for r in server.handle([step("a", i), step("b", i)])] for i in range(4)]
    assert [g[0] for g in got] == [1 / 7, None, 3 / 7, 4 / 7]  # None where the agent had none
    assert [g[1] for g in got] == [None] * 4  # random exposes none
    assert reply(server.handle([step("a", 3)])[0]).goal_confidence == 4 / 7  # a retry repeats it


# ------------------------------------------------------------------------------------------------ over the bus
@pytest.fixture
def agent_bus(request: pytest.FixtureRequest):
    """A router session, an agent worker serving in a thread, and a client session for the sim side.

    Parametrized indirectly with an agent factory, the worker builds its agents with it."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    settings = AgentWorkerSettings(connect=[ep], worker_id="aw-test")
    stop = threading.Event()
    factory = getattr(request, "param", None)
    with zenoh.open(bus.router_config([ep])), zenoh.open(bus.client_config([ep])) as worker_session, zenoh.open(bus.client_config([ep])) as sim:
        server = AgentServer(factory=factory) if factory is not None else AgentServer()
        t = threading.Thread(target=serve, args=(worker_session, settings, stop, server), daemon=True)
        t.start()
        time.sleep(0.3)
        try:
            yield sim, server
        finally:
            stop.set()
            t.join(timeout=5)


def test_remote_agent_equals_in_process_agent(agent_bus) -> None:
    from sim_worker.service.worker import RemoteAgent

    from sim_worker.service.slots import WaitMeter

    sim, server = agent_bus
    meter = WaitMeter()  # what the slot governor reads: every round trip of the agents that share it
    agents = [RemoteAgent(sim, "aw-test", f"lease-{k}", "random", {}, caller_id="sw-test", timeout_s=5.0, writer=bus.ShmWriter(threshold=16),
                          meter=meter if k < 2 else None) for k in range(3)]
    assert agents[0].capabilities.observes is True and agents[0].describe() is False
    assert agents[0].capabilities.observes is False
    for k, a in enumerate(agents):
        a.reset(obs(99), seed=k)
    got = [[int(a.act(obs(i))) for i in range(20)] for a in agents]
    assert got == [reference_actions(k, 20) for k in range(3)]
    for a in agents:
        a.end()
    assert server.episodes == {}
    rt = sorted(agents[0].round_trips)
    assert rt[len(rt) // 2] < 0.05
    assert meter.take() == pytest.approx(sum(agents[0].round_trips) + sum(agents[1].round_trips))
    assert meter.take() == 0.0


def test_agent_worker_rejects_malformed_and_keeps_serving(agent_bus, caplog: pytest.LogCaptureFixture) -> None:
    sim, server = agent_bus
    caplog.set_level(logging.ERROR)
    key = bus.Keys.agent_step("aw-test", "sw-test")
    wild = list(sim.get(bus.Keys.agent_serve("aw-test"), payload=reset("wild"), timeout=5.0))  # every caller's key at once
    assert len(wild) == 1 and wild[0].err is not None and "ask on feudalnav/agent/aw-test/step/<sim worker id>" in wild[0].err.payload.to_string()
    assert "wild" not in server.episodes
    for junk in (b"", b"junk", m.encode(m.Cancel(lease_id="x")), step("nobody", 0)):
        replies = list(sim.get(key, payload=junk, timeout=5.0))
        assert len(replies) == 1
        r = replies[0]
        if r.ok is not None:
            assert m.decode(r.ok.payload.to_bytes(), m.StepReply).error
        else:
            assert "malformed" in r.err.payload.to_string()
    assert server.rejected == 4
    assert bus.get_one(sim, key, reset("fine"), 5.0) is not None
    assert m.decode(bus.get_one(sim, key, step("fine", 0), 5.0), m.StepReply).error is None
    other = m.decode(bus.get_one(sim, bus.Keys.agent_step("aw-test", "sw-other"), step("fine", 1), 5.0), m.StepReply)
    assert other.error == "episode fine belongs to sim worker 'sw-test', not 'sw-other'"


@pytest.mark.parametrize("agent_bus", [lambda name, options: Confident()], indirect=True)
def test_remote_agent_exposes_the_goal_confidence(agent_bus) -> None:
    """The sim side reads `last_goal_confidence` of the proxy after each act, as of an in-process agent."""
    from sim_worker.service.worker import RemoteAgent

    sim, _ = agent_bus
    remote = RemoteAgent(sim, "aw-test", "lease-c", "random", {}, caller_id="sw-test", timeout_s=5.0)
    local = Confident()
    remote.reset(obs(99), seed=4)
    local.reset(obs(99), seed=4)
    assert remote.last_goal_confidence is None
    for i in range(9):
        assert int(remote.act(obs(i))) == int(local.act(obs(i)))
        assert remote.last_goal_confidence == local.last_goal_confidence
    remote.reset(obs(99), seed=4)
    assert remote.last_goal_confidence is None  # a new episode starts without one
    remote.end()

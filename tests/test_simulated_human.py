"""The simulated human partner (hf_mode "simulated"): it nudges a stuck agent through its landmark graph, and
leaves a progressing one alone."""

import math

import pytest

from services.agents import Capabilities
from services.nav_types import Action, Pose
from sim_worker.evaluation.baselines import OracleAgent
from sim_worker.world.env import HouseEnv
from sim_worker.evaluation.loop import run_episode
from sim_worker.evaluation.simulated_human import SimulatedHuman
from tests.house_fixtures import apartment
from tests.test_runner import StubCamera, _episode


@pytest.fixture(scope="module")
def env():
    return HouseEnv(apartment(), camera=StubCamera())


class Spinner:
    """Turns forever; its landmark graph holds its start (node 0, where it is) and one node near the goal."""

    capabilities = Capabilities(observes=False, landmarks=True, interventions=True)

    def __init__(self, near_goal_start_frame: tuple[float, float]) -> None:
        self.nodes = {0: (0.0, 0.0), 1: near_goal_start_frame}
        self.received: list[dict] = []

    def reset(self, goal, *, seed: int) -> None:
        pass

    def act(self, observation) -> Action:
        return Action.TURN_LEFT

    def landmark_view(self):
        return dict(self.nodes), 0

    def landmark_steps(self):
        return dict.fromkeys(self.nodes, 0)

    def intervene(self, intervention: dict) -> None:
        self.received.append(intervention)


class ObservedOracle(OracleAgent):
    capabilities = Capabilities(observes=False, landmarks=True, interventions=True)

    def landmark_view(self):
        return {0: (0.0, 0.0)}, 0

    def landmark_steps(self):
        return {0: 0}

    def intervene(self, intervention: dict) -> None:
        raise AssertionError("a progressing agent must be left alone")


def _start_frame(start: Pose, xy: tuple[float, float]) -> tuple[float, float]:
    dx, dy = xy[0] - start.x, xy[1] - start.y
    c, s = math.cos(start.yaw), math.sin(start.yaw)
    return c * dx + s * dy, -s * dx + c * dy


def test_a_stuck_agent_is_sent_toward_the_landmark_nearest_the_goal(env):
    start = Pose(1.0, 4.0, 0.7)
    ep = _episode(env, start, (10.5, 3.2))
    agent = Spinner(_start_frame(start, (10.0, 3.2)))
    run = run_episode(env, ep, agent, seed=0, max_steps=200, hf_mode="simulated")
    log = run.agent_info["interventions"]
    assert log[:2] == [{"step": 40, "node_id": 1, "kind": "toward"}, {"step": 40, "node_id": 0, "kind": "away"}]
    assert len(log) <= 8 and all(e["step"] % 40 == 0 for e in log)
    assert [(i["node_id"], i["kind"], i["source"]) for i in agent.received] == [(e["node_id"], e["kind"], "simulated") for e in log]
    assert len({i["intervention_id"] for i in agent.received}) == len(agent.received)


def test_a_progressing_agent_is_left_alone(env):
    ep = _episode(env, Pose(1.0, 4.0, 0.0), (10.5, 3.2))
    run = run_episode(env, ep, ObservedOracle(env, ep), seed=0, hf_mode="simulated")
    assert run.metrics.success == 1.0 and run.agent_info["interventions"] == []


def test_agents_without_a_landmark_graph_and_bad_modes(env):
    ep = _episode(env, Pose(1.0, 4.0, 0.0), (10.5, 3.2))
    human = SimulatedHuman(env, ep, agent=object())
    for step in range(0, 200, 40):
        human.on_step(step)
    assert human.log == []
    with pytest.raises(ValueError, match="hf_mode"):
        run_episode(env, ep, OracleAgent(env, ep), seed=0, hf_mode="sometimes")
    with pytest.raises(ValueError, match="check_every"):
        SimulatedHuman(env, ep, agent=object(), check_every=0)


def test_the_services_partner_parameters_are_the_partners_own():
    # the api checks a job's `partner` against services.partner_options, which is written by hand (no pybullet there)
    from dataclasses import fields

    from services.partner_options import PARTNER_OPTIONS

    own = {f.name: f for f in fields(SimulatedHuman) if f.init and f.name not in ("env", "episode", "agent", "log")}
    assert [s.name for s in PARTNER_OPTIONS] == list(own)
    for spec in PARTNER_OPTIONS:
        assert spec.default == own[spec.name].default and spec.type.__name__ == own[spec.name].type, spec.name


class Lingerer(Spinner):
    """Turns in place at the goal: its only node, where it is, is the one nearest the goal."""

    def __init__(self) -> None:
        super().__init__((0.0, 0.0))
        self.nodes = {0: (0.0, 0.0)}


def test_an_agent_at_the_goal_that_does_not_stop_is_told_to_look_here_again(env):
    start = Pose(1.0, 4.0, 0.0)
    ep = _episode(env, start, (1.5, 4.0))  # 0.5 m ahead: within here_m, the agent's node is the best one
    agent = Lingerer()
    run = run_episode(env, ep, agent, seed=0, max_steps=100, hf_mode="simulated")
    assert run.agent_info["interventions"][:2] == [{"step": 40, "node_id": 0, "kind": "toward"},
                                                   {"step": 80, "node_id": 0, "kind": "toward"}]
    far = _episode(env, start, (10.5, 3.2))  # the same agent far from the goal: nothing to point at
    assert run_episode(env, far, Lingerer(), seed=0, max_steps=100, hf_mode="simulated").agent_info["interventions"] == []


class Doubter(Spinner):
    """Turns in place, sure it sees the goal (its reported goal confidence is high)."""

    capabilities = Capabilities(observes=False, landmarks=True, interventions=True, goal_confidence=True)

    def __init__(self, confidence: float = 0.95) -> None:
        super().__init__((0.0, 0.0))
        self.nodes = {0: (0.0, 0.0)}
        self.last_goal_confidence = confidence


def test_not_here_an_agent_sure_of_a_look_alike_far_from_the_goal_is_told_so_once_per_place(env):
    start = Pose(1.0, 4.0, 0.0)
    far = _episode(env, start, (10.5, 3.2))
    run = run_episode(env, far, Doubter(), seed=0, max_steps=100, hf_mode="simulated")  # the partner's default
    log = run.agent_info["interventions"]
    assert log[0] == {"step": 1, "node_id": 0, "kind": "away"}
    assert [e for e in log if e["step"] % 40] == [log[0]]  # turning in place: not again at the same place
    # the partner without it, or a low confidence: no such click
    assert all(e["step"] % 40 == 0 for e in run_episode(env, far, Doubter(), seed=0, max_steps=100, hf_mode="simulated",
                                                         partner={"not_here": False}).agent_info["interventions"])
    assert all(e["step"] % 40 == 0 for e in
               run_episode(env, far, Doubter(0.5), seed=0, max_steps=100, hf_mode="simulated").agent_info["interventions"])
    # 1.4 m from the goal (within not_here_m), a node at the goal: no "not here", and the look's "away" from the
    # agent's node is held back too
    near = _episode(env, start, (2.4, 4.0))
    logs = {}
    for flag in (False, True):
        agent = Doubter()
        agent.nodes[1] = (1.4, 0.0)
        logs[flag] = run_episode(env, near, agent, seed=0, max_steps=41, hf_mode="simulated",
                                 partner={"not_here": flag}).agent_info["interventions"]
    assert logs[False] == [{"step": 40, "node_id": 1, "kind": "toward"}, {"step": 40, "node_id": 0, "kind": "away"}]
    assert logs[True] == [{"step": 40, "node_id": 1, "kind": "toward"}]

"""habitat-lab style agents run unchanged (services.habitat_adapter): the observations dict they expect, every
action form they may return, registered through the entry-point group `feudalnav.habitat_agents`."""

from __future__ import annotations

import math
import random
import sys
import textwrap
from importlib import metadata
from pathlib import Path

import numpy as np
import pytest

from services.agent_registry import build_registry
from services.episodes import Episode
from services.habitat_adapter import HABITAT_ENTRY_POINT_GROUP, HabitatAgent, parse_habitat_action
from services.nav_types import DEPTH_MAX_M, Action, Observation, Pose
from sim_worker.evaluation.loop import run_episode
from sim_worker.world.env import HouseEnv
from sim_worker.world.geodesic import geodesic_distance
from tests.house_fixtures import apartment
from tests.test_runner import StubCamera

# written as for habitat-lab: no feudalnav import, habitat's dict in, an action name out
HABITAT_AGENT = textwrap.dedent('''
    import random

    class ForwardThenStop:
        """walks forward `steps` times, then stops"""
        def __init__(self, steps=3):
            self.steps = steps
            self.seen = []
        def reset(self):
            self.left = self.steps
            self.draw = random.random()
        def act(self, observations):
            self.seen.append({k: (v.shape, v.dtype) for k, v in observations.items()})
            self.left -= 1
            return {"action": "move_forward"} if self.left >= 0 else "stop"
''')


def obs(h: int = 6, w: int = 8) -> Observation:
    return Observation(rgb=np.full((h, w, 3), 7, np.uint8), depth=np.full((h, w), 2.5, np.float32))


@pytest.mark.parametrize(
    ("value", "action"),
    [("stop", Action.STOP), ("MOVE_FORWARD", Action.MOVE_FORWARD), (2, Action.TURN_LEFT), (np.int64(3), Action.TURN_RIGHT),
     ({"action": "turn_right"}, Action.TURN_RIGHT), ({"action": 0}, Action.STOP), ({"action": ("move_forward",)}, Action.MOVE_FORWARD)],
)
def test_every_habitat_action_form_is_understood(value: object, action: Action) -> None:
    assert parse_habitat_action(value) is action


@pytest.mark.parametrize("value", ["jump", 4, -1, True, None, {"act": "stop"}, 1.0])
def test_an_action_habitat_does_not_have_is_refused_naming_it(value: object) -> None:
    with pytest.raises(ValueError, match=f"habitat agent returned {value!r}".replace("(", r"\(").replace("{", r"\{")):
        parse_habitat_action(value)


def test_the_observations_dict_is_habitats() -> None:
    got: dict[str, np.ndarray] = {}

    class Peek:
        def reset(self) -> None:
            pass

        def act(self, observations: dict[str, np.ndarray]) -> str:
            got.update(observations)
            return "stop"

    goal = Observation(rgb=np.full((6, 8, 3), 200, np.uint8), depth=np.ones((6, 8), np.float32))
    agent = HabitatAgent(Peek())
    agent.reset(goal, seed=1)
    assert agent.act(obs()) is Action.STOP
    assert got["rgb"].shape == (6, 8, 3) and got["rgb"].dtype == np.uint8
    assert got["depth"].shape == (6, 8, 1) and got["depth"].dtype == np.float32 and float(got["depth"].max()) == 2.5
    assert np.array_equal(got["imagegoal"], goal.rgb)
    normalized = HabitatAgent(Peek(), depth_normalized=True)
    normalized.reset(goal, seed=1)
    normalized.act(obs())
    assert float(got["depth"].max()) == pytest.approx(2.5 / DEPTH_MAX_M)
    with pytest.raises(TypeError, match=r"habitat agent object lacks reset\(\)"):
        HabitatAgent(object())


def test_a_registered_habitat_agent_runs_an_episode_unchanged(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    (tmp_path / "habitat_style.py").write_text(HABITAT_AGENT)
    monkeypatch.syspath_prepend(str(tmp_path))
    try:
        reg = build_registry([], [metadata.EntryPoint("forward3", "habitat_style:ForwardThenStop", HABITAT_ENTRY_POINT_GROUP)])
        spec = reg.specs["forward3"]
        assert spec.interface == "habitat" and spec.description == "walks forward `steps` times, then stops"
        env = HouseEnv(apartment(), camera=StubCamera())
        start = Pose(1.0, 4.0, 0.0)
        geo = geodesic_distance(env.grid, (start.x, start.y), (3.0, 4.0))
        episode = Episode(scene_id=env.house.name, episode_id="e1", start=start, goal=Pose(3.0, 4.0, 0.0), length_shortest=geo,
                          curvature="straight", difficulty="easy", geodesic_distance=geo, euclidean_distance=2.0, seed=3)
        agent = spec(steps=3)
        run = run_episode(env, episode, agent, seed=5)
        assert [s.action for s in run.trajectory[1:]] == [1, 1, 1, 0]
        assert math.isclose(run.metrics.path_length, 0.75, abs_tol=1e-6)
        inner = agent.inner
        assert inner.seen[0] == {"rgb": ((12, 16, 3), np.uint8), "depth": ((12, 16, 1), np.float32), "imagegoal": ((12, 16, 3), np.uint8)}
        first_draw = inner.draw
        run_episode(env, episode, agent, seed=5)
        assert inner.draw == first_draw  # seeded by the episode: a random habitat agent repeats itself
        random.seed()
    finally:
        sys.modules.pop("habitat_style", None)

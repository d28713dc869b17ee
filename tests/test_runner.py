"""The episode loop (run_episode) and the privileged oracle, on hand-made houses with a stub camera."""

import math

import numpy as np
import pytest

from services.agents import RandomAgent
from services.episodes import Episode, episode_seed
from services.nav_types import Action, Observation, Pose
from sim_worker.baselines import OracleAgent
from sim_worker.env import HouseEnv
from sim_worker.geodesic import geodesic_distance
from sim_worker.runner import build_agent, run_episode
from tests.house_fixtures import apartment


class StubCamera:
    """Renders the pose into the pixels so that agents that read images see something pose-dependent."""

    def __init__(self) -> None:
        self.calls = 0

    def render(self, pose: Pose) -> Observation:
        self.calls += 1
        rgb = np.zeros((12, 16, 3), np.uint8)
        rgb[..., 0] = int(pose.x * 10) % 256
        return Observation(rgb=rgb, depth=np.full((12, 16), 2.0, np.float32))

    def close(self) -> None:
        pass


@pytest.fixture(scope="module")
def env():
    return HouseEnv(apartment(), camera=StubCamera())


def _episode(env, start, goal_xy, goal_yaw=0.0):
    geo = geodesic_distance(env.grid, (start.x, start.y), goal_xy)
    return Episode(
        scene_id=env.house.name, episode_id="e1", start=start, goal=Pose(goal_xy[0], goal_xy[1], goal_yaw),
        length_shortest=geo, curvature="curved", difficulty="hard", geodesic_distance=geo,
        euclidean_distance=math.dist((start.x, start.y), goal_xy), seed=3,
    )


def test_oracle_reaches_goal_through_doors(env):
    ep = _episode(env, Pose(1.0, 4.0, 0.0), (10.5, 3.2))  # room a -> corridor -> room c
    run = run_episode(env, ep, OracleAgent(env, ep), seed=1)
    m = run.metrics
    assert m.success == 1.0 and m.stopped
    assert m.euclidean_to_goal <= 0.25 + 1e-9
    assert 0.5 < m.spl <= 1.0
    assert m.path_length >= ep.length_shortest * 0.95
    # trajectory: the start plus one record per action, ending with the stop
    assert len(run.trajectory) == m.num_steps + 1
    assert run.trajectory[-1].action == int(Action.STOP)
    assert all(env.grid.is_free(r.x, r.y) for r in run.trajectory)


def test_step_cap_fails_and_counts_every_action(env):
    ep = _episode(env, Pose(1.0, 4.0, 0.0), (10.5, 3.2))

    class Spinner:
        def reset(self, goal, *, seed):
            pass

        def act(self, obs):
            return Action.TURN_LEFT

    run = run_episode(env, ep, Spinner(), seed=0, max_steps=40)
    assert run.metrics.num_steps == 40 and not run.metrics.stopped
    assert run.metrics.success == 0.0 and run.metrics.path_length == 0.0


def test_stop_near_goal_at_cap_boundary_is_nrns_success(env):
    ep = _episode(env, Pose(6.0, 1.0, 0.0), (6.5, 1.0))

    class StopAtOnce:
        def reset(self, goal, *, seed):
            pass

        def act(self, obs):
            return Action.STOP

    run = run_episode(env, ep, StopAtOnce(), seed=0)
    assert run.metrics.num_steps == 1 and run.metrics.success == 1.0
    assert run.metrics.spl == 1.0  # no path taken, l / max(l, 0) = 1


def test_random_agent_is_reproducible_from_seed(env):
    ep = _episode(env, Pose(1.0, 4.0, 0.0), (10.5, 3.2))
    seed = episode_seed(0, ep.key)
    a = run_episode(env, ep, RandomAgent(), seed=seed, max_steps=120)
    b = run_episode(env, ep, RandomAgent(), seed=seed, max_steps=120)
    c = run_episode(env, ep, RandomAgent(), seed=seed + 1, max_steps=120)
    assert a.result_dict() == b.result_dict()
    assert a.result_dict()["trajectory"] != c.result_dict()["trajectory"]


def test_cancel_stops_the_episode(env):
    ep = _episode(env, Pose(1.0, 4.0, 0.0), (10.5, 3.2))
    calls = iter(range(1000))
    run = run_episode(env, ep, OracleAgent(env, ep), seed=0, should_stop=lambda: next(calls) >= 5)
    assert run.cancelled and run.metrics.num_steps == 5


def test_episode_for_another_scene_is_refused(env):
    ep = _episode(env, Pose(1.0, 4.0, 0.0), (10.5, 3.2))
    other = Episode(**{**ep.__dict__, "scene_id": "elsewhere"})
    with pytest.raises(ValueError, match="elsewhere"):
        run_episode(env, other, RandomAgent(), seed=0)


def test_build_agent_routes_privileged_agents(env):
    ep = _episode(env, Pose(1.0, 4.0, 0.0), (10.5, 3.2))
    assert isinstance(build_agent("oracle", {}, env, ep), OracleAgent)
    assert isinstance(build_agent("random", {}, env, ep), RandomAgent)
    with pytest.raises(ValueError, match="goal_radius"):
        build_agent("oracle", {"speed": 2}, env, ep)
    with pytest.raises(ValueError, match="unknown agent"):
        build_agent("nobody", {}, env, ep)

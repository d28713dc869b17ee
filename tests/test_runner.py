"""The episode loop (run_episode) and the privileged oracle, on hand-made houses with a stub camera."""

import math

import numpy as np
import pytest

from services.agents import Capabilities, RandomAgent
from services.episodes import Episode, episode_seed
from services.metrics import roc_auc, summarize
from services.nav_types import Action, Observation, Pose
from sim_worker.evaluation.baselines import OracleAgent
from sim_worker.world.env import HouseEnv
from sim_worker.world.geodesic import geodesic_distance
from sim_worker.evaluation.loop import build_agent, run_episode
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


class WalkPast:
    """Walks straight along the corridor for `forwards` steps, then stops; its goal confidence (if it has one)
    falls off with the distance it will have walked, without looking at the world."""

    capabilities = Capabilities(goal_confidence=True)

    def __init__(self, forwards: int, goal_x: float | None = None, start_x: float = 1.0):
        self.forwards, self.goal_x, self.start_x = forwards, goal_x, start_x
        self.k = 0
        self.last_goal_confidence = None

    def reset(self, goal, *, seed):
        self.k = 0
        self.last_goal_confidence = None

    def act(self, obs):
        if self.goal_x is not None:  # the observation of step k is taken at x = start + 0.25 k
            self.last_goal_confidence = max(0.0, 1.0 - abs(self.start_x + 0.25 * self.k - self.goal_x) / 5.0)
        self.k += 1
        return Action.MOVE_FORWARD if self.k <= self.forwards else Action.STOP


def test_reach_closest_approach_and_false_stop_from_the_trajectory(env):
    ep = _episode(env, Pose(1.0, 1.0, 0.0), (4.1, 1.0))  # along the corridor
    run = run_episode(env, ep, WalkPast(18, goal_x=4.1), seed=0)  # passes 0.1 m from the goal, stops 1.4 m past it
    m = run.metrics
    xs = [r.x for r in run.trajectory]
    assert xs[0] == 1.0 and xs[-1] == pytest.approx(5.5) and m.stopped and m.num_steps == 19
    assert m.success == 0.0 and m.reach == 1.0
    assert m.min_euclidean_to_goal == pytest.approx(0.1) and m.euclidean_to_goal == pytest.approx(1.4)
    # one trace entry per step, labelled by the pose the step's observation was taken at (before its action)
    trace = run.goal_trace
    assert trace is not None and len(trace["confidence"]) == len(trace["within"]) == m.num_steps
    assert trace["within"] == [int(abs(1.0 + 0.25 * k - 4.1) <= 1.0) for k in range(19)]
    assert trace["confidence"][12] == 0.98 and all(c == round(c, 3) for c in trace["confidence"])
    assert roc_auc(trace["confidence"], trace["within"]) == 1.0  # this confidence separates the two perfectly
    assert run.result_dict()["goal_trace"] == trace
    # reach counts the start: an episode that starts within 1 m and walks away has reached, and stopped falsely
    near = _episode(env, Pose(3.5, 1.0, 0.0), (2.8, 1.0))
    away = run_episode(env, near, WalkPast(10), seed=0)
    assert away.metrics.reach == 1.0 and away.metrics.min_euclidean_to_goal == pytest.approx(0.7)
    assert away.goal_trace is None  # its confidence stays None: nothing to pool
    cell = summarize([{**away.result_dict()["metrics"], "curvature": "curved", "difficulty": "hard", "goal_trace": None}])[0]
    assert (cell.reach, cell.stop_precision, cell.false_stop_rate) == (100.0, 0.0, 100.0)


def test_never_near_the_goal_is_no_reach(env):
    ep = _episode(env, Pose(1.0, 1.0, 0.0), (10.5, 3.2))
    run = run_episode(env, ep, WalkPast(4), seed=0)
    assert run.metrics.reach == 0.0 and run.metrics.min_euclidean_to_goal == pytest.approx(math.dist((2.0, 1.0), (10.5, 3.2)))
    assert not hasattr(OracleAgent, "last_goal_confidence")
    oracle = run_episode(env, ep, OracleAgent(env, ep), seed=0)
    assert oracle.metrics.reach == 1.0 and oracle.goal_trace is None

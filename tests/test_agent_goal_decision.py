"""The learned head's decision (FeudalNavAgent._learned_decision): sightings, the stop, near_from_stop."""

from __future__ import annotations

from pathlib import Path

import pytest

from agent_worker.feudalnav.agent import make_agent

WAYNET = (0.5, 0.6)


@pytest.fixture(scope="module")
def agents(tiny_weights: Path) -> dict[bool, object]:
    return {flag: make_agent(checkpoint=str(tiny_weights), backend="torch", near_from_stop=flag, alpha_k=0.5,
                             alpha_m=0.99) for flag in (False, True)}


def test_a_confident_stop_view_with_a_low_near_output_places_the_goal_only_with_near_from_stop(agents) -> None:
    for flag, agent in agents.items():
        agent.home.reset()
        d = agent._learned_decision(0.95, 0.04, 0.87, 0.9, WAYNET)
        assert not d.stop  # 0.95 < alpha_m either way
        if flag:
            dist, bearing = agent.home.relative()
            assert dist == pytest.approx(0.9) and bearing < 0  # the column right of centre: to the right
            assert d.waypoint[0] > 0.5
        else:
            assert agent.home.relative() is None and d.waypoint == WAYNET


def test_low_outputs_leave_the_waypoint_and_a_stop_is_a_stop_either_way(agents) -> None:
    for agent in agents.values():
        agent.home.reset()
        assert agent._learned_decision(0.3, 0.1, 0.2, 2.0, WAYNET).waypoint == WAYNET
        assert agent.home.relative() is None
        assert agent._learned_decision(0.995, 0.2, 0.5, 0.5, WAYNET).stop


def test_start_scan_turns_in_place_first_and_counts_as_a_look_around(tiny_weights: Path) -> None:
    import numpy as np

    from services.nav_types import Action, Observation

    rng = np.random.default_rng(0)
    obs = Observation(rng.integers(0, 255, (90, 120, 3), dtype=np.uint8), np.full((90, 120), 3.0, np.float32))
    for flag in (False, True):
        agent = make_agent(checkpoint=str(tiny_weights), backend="torch", start_scan=flag, alpha_m=1.0)
        agent.reset(obs, seed=0)
        actions = [agent.act(obs) for _ in range(23)]
        if flag:
            assert actions == [Action.TURN_LEFT] * 23 and agent.look.scans == 1
        else:
            assert agent.look.scans == 0 and actions[0] != Action.STOP


def test_start_scan_best_turns_a_full_circle_then_places_only_its_best_sighting(tiny_weights: Path) -> None:
    import math

    import numpy as np

    from agent_worker.feudalnav.start_scan import FULL_TURN, StartScan
    from services.nav_types import Action, Observation

    scan = StartScan(enabled=True)
    scan.reset()
    assert scan.active and FULL_TURN == 24
    scan.sighting(0.6, 0.2, 2.0, (0.0, 0.0, 0.0))
    scan.sighting(0.9, 0.7, 3.0, (0.0, 0.0, 1.0))
    scan.sighting(0.5, 0.5, 1.0, (0.0, 0.0, 2.0))
    assert [scan.turned() for _ in range(FULL_TURN - 1)] == [None] * (FULL_TURN - 1)
    assert scan.turned() == (0.9, 0.7, 3.0, (0.0, 0.0, 1.0)) and not scan.active
    scan.reset()
    assert scan.active and scan.best is None
    off = StartScan()
    off.reset()
    assert not off.active
    strict = StartScan(enabled=True, min_near=0.95)  # start_scan_near: a best sighting below it places nothing
    strict.reset()
    strict.sighting(0.9, 0.7, 3.0, (0.0, 0.0, 1.0))
    assert [strict.turned() for _ in range(FULL_TURN)] == [None] * FULL_TURN and not strict.active
    strict.reset()
    strict.sighting(0.96, 0.4, 2.0, (0.0, 0.0, 0.5))
    assert [strict.turned() for _ in range(FULL_TURN)][-1] == (0.96, 0.4, 2.0, (0.0, 0.0, 0.5))

    rng = np.random.default_rng(0)
    obs = Observation(rng.integers(0, 255, (90, 120, 3), dtype=np.uint8), np.full((90, 120), 3.0, np.float32))
    # alpha_k 0: every view of the turn is a sighting; alpha_m 1: no stop
    agent = make_agent(checkpoint=str(tiny_weights), backend="torch", start_scan_best=True, alpha_k=0.0, alpha_m=1.0)
    agent.reset(obs, seed=0)
    actions = [agent.act(obs) for _ in range(FULL_TURN)]
    assert actions == [Action.TURN_LEFT] * FULL_TURN and agent.look.scans == 0  # not one of the look-arounds
    assert agent.home.sightings == 1 and agent.home.relative() is not None  # the best view alone, once complete
    assert math.isclose(math.cos(agent.home.pose[2]), 1.0, abs_tol=1e-9)  # back to the start heading
    agent.act(obs)
    assert agent.home.sightings == 2 and not agent.start.active  # the hierarchy again, sightings placed as before
    # the turn only looks: a view that passes alpha_m stops the agent once the turn is complete, not before
    stopper = make_agent(checkpoint=str(tiny_weights), backend="torch", start_scan_best=True, alpha_m=0.0,
                         close_in_steps=0)
    stopper.reset(obs, seed=0)
    assert [stopper.act(obs) for _ in range(FULL_TURN + 1)] == [Action.TURN_LEFT] * FULL_TURN + [Action.STOP]


def test_the_homing_options_reach_the_estimate_and_the_look_around(tiny_weights: Path) -> None:
    agent = make_agent(checkpoint=str(tiny_weights), backend="torch", home_decay=0.95, look_around_m=1.25)
    assert agent.home.decay == 0.95 and agent.look.near_m == 1.25
    default = make_agent(checkpoint=str(tiny_weights), backend="torch")
    assert default.home.decay == 0.85 and default.look.near_m == 0.75
    with pytest.raises(ValueError, match="home_decay"):
        make_agent(checkpoint=str(tiny_weights), backend="torch", home_decay=1.5)


def test_the_estimates_stop_with_a_confidence_needs_both_cues(tiny_weights: Path) -> None:
    """home_stop_m with home_stop_confidence: within the distance of the estimate, a P(stop) below alpha_m but at
    least the confidence stops; a lower one, or the same view farther from the estimate, does not."""
    agent = make_agent(checkpoint=str(tiny_weights), backend="torch", alpha_k=0.5, alpha_m=0.99, home_stop_m=1.0,
                       home_stop_confidence=0.5)
    agent.home.reset()
    assert not agent._learned_decision(0.6, 0.9, 0.5, 2.5, WAYNET).stop  # the goal placed 2.5 m ahead: too far
    agent.home.reset()
    assert agent._learned_decision(0.6, 0.9, 0.5, 0.8, WAYNET).stop  # placed 0.8 m ahead, P(stop) 0.6 >= 0.5
    agent.home.reset()
    assert not agent._learned_decision(0.4, 0.9, 0.5, 0.8, WAYNET).stop  # 0.4 < 0.5
    with pytest.raises(ValueError, match="home_stop_confidence"):
        make_agent(checkpoint=str(tiny_weights), backend="torch", home_stop_confidence=1.5)


def test_stop_mirrored_takes_the_mirrored_pairs_p_stop_where_it_falls_short(tiny_weights: Path) -> None:
    """alpha_m 0 puts every view to the second look; a left-right symmetric pair is its own mirror image."""
    import numpy as np
    import torch

    from agent_worker.feudalnav.goal_rules import mirrored, mirrored_p_stop
    from agent_worker.nn.goalnet import GoalNet
    from agent_worker.nn.inputs import rgbd_tensor_array
    from services.nav_types import Observation

    rng = np.random.default_rng(3)
    goal = Observation(rng.integers(0, 255, (90, 120, 3), dtype=np.uint8), rng.uniform(0.5, 5.0, (90, 120)).astype(np.float32))
    cur = Observation(rng.integers(0, 255, (90, 120, 3), dtype=np.uint8), rng.uniform(0.5, 5.0, (90, 120)).astype(np.float32))
    seen: dict[float, float] = {}
    for value in (0.0, 1.0):
        agent = make_agent(checkpoint=str(tiny_weights), backend="torch", alpha_m=0.0, stop_mirrored=value, homing=False)
        agent.reset(goal, seed=0)
        agent.act(cur)
        seen[value] = agent.last.goal_confidence
    nets, size = agent.models.nets, agent.models.image_size
    g, c = rgbd_tensor_array(goal.rgb, goal.depth, size)[None], rgbd_tensor_array(cur.rgb, cur.depth, size)[None]
    views = [nets.views(x)[0] for x in (c, g)]
    plain = GoalNet.decode(torch.from_numpy(nets.goal(*(t.numpy() for v in views for t in v.parts()))[0]))[0].item()
    mirror = mirrored_p_stop(nets, c, nets.views(mirrored(g))[0])[0]
    assert seen[0.0] == pytest.approx(plain, abs=1e-6)  # off: the pair as seen
    assert seen[1.0] == pytest.approx(min(plain, mirror), abs=1e-6)  # below 1.0 the mirrored pair's P(stop) counts
    def symmetric(x: np.ndarray) -> np.ndarray:
        half = x[..., : x.shape[-1] // 2]
        return np.ascontiguousarray(np.concatenate([half, half[..., ::-1]], axis=-1))

    sym_views = [nets.views(symmetric(x))[0] for x in (c, g)]
    same = GoalNet.decode(torch.from_numpy(nets.goal(*(t.numpy() for v in sym_views for t in v.parts()))[0]))[0].item()
    assert mirrored_p_stop(nets, symmetric(c), nets.views(mirrored(symmetric(g)))[0])[0] == pytest.approx(same, abs=1e-5)
    with pytest.raises(ValueError, match="stop_mirrored"):
        make_agent(stop_mirrored=1.5)


def test_orb_second_look_raises_a_near_miss_where_orb_matches_and_vetoes_where_it_does_not() -> None:
    from types import SimpleNamespace

    from agent_worker.feudalnav.goal_rules import orb_second_look

    class Stub:
        """A matcher whose every match has the given confidence; counts the matches asked for."""

        def __init__(self, confidence: float) -> None:
            self.confidence, self.calls = confidence, 0

        def features(self, rgb: object) -> object:
            return rgb

        def match_features(self, a: object, b: object) -> SimpleNamespace:
            self.calls += 1
            return SimpleNamespace(confidence=self.confidence)

    match, none = Stub(0.02), Stub(0.0)
    assert orb_second_look(0.95, 0.99, 0.0, 0.9, match, "view", "goal") == 0.99  # boosted to the stop threshold
    assert orb_second_look(0.95, 0.99, 0.0, 0.9, none, "view", "goal") == 0.95  # no ORB match: unchanged
    assert orb_second_look(0.85, 0.99, 0.0, 0.9, match, "view", "goal") == 0.85  # below the boost's range
    assert orb_second_look(0.995, 0.99, 0.0, 0.9, match, "view", "goal") == 0.995  # a stop already
    assert match.calls == 1 and none.calls == 1  # ORB runs only in the boost's range
    assert orb_second_look(0.995, 0.99, 0.05, 0.0, match, "view", "goal") == 0.02  # vetoed: below stop_orb
    assert orb_second_look(0.995, 0.99, 0.01, 0.0, match, "view", "goal") == 0.995
    assert orb_second_look(0.95, 0.99, 0.0, 0.0, match, "view", "goal") == 0.95  # both off


def test_the_default_agent_boosts_near_misses_with_orb_and_reads_the_goal_image_once(tiny_weights: Path) -> None:
    import numpy as np

    from services.nav_types import Observation

    rng = np.random.default_rng(5)
    goal = Observation(rng.integers(0, 255, (90, 120, 3), dtype=np.uint8), np.full((90, 120), 2.0, np.float32))
    agent = make_agent(checkpoint=str(tiny_weights), backend="torch")
    assert agent.options.stop_orb_alpha == 0.9 and agent.options.stop_orb == 0.0
    agent.reset(goal, seed=0)
    assert agent._goal_orb is not None and len(agent._goal_orb.keypoints) > 0  # the goal image's ORB features
    off = make_agent(checkpoint=str(tiny_weights), backend="torch", stop_orb_alpha=0.0)
    off.reset(goal, seed=0)
    assert off._goal_orb is None
    with pytest.raises(ValueError, match="stop_orb_alpha"):
        make_agent(stop_orb_alpha=2.0)

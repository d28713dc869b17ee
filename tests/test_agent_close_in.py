"""Closing in before a stop (agent_worker.feudalnav.close_in): when it starts, what it does, when it stops."""

from __future__ import annotations

import math

from hypothesis import given, settings
from hypothesis import strategies as st

from agent_worker.feudalnav.close_in import MAX_TURNS, CloseIn
from agent_worker.feudalnav.homing import GoalEstimate
from services.nav_types import Action

AHEAD = (1.0, 0.0)


def test_off_it_stops_where_the_rule_holds_and_otherwise_leaves_the_step_alone() -> None:
    c = CloseIn(steps=0)
    assert c.step(False, AHEAD, False) is None
    assert c.step(True, AHEAD, False) == Action.STOP
    assert c.started == 0


def test_it_moves_the_given_steps_toward_an_estimate_ahead_then_stops() -> None:
    c = CloseIn(steps=2)
    assert c.step(True, (1.2, 0.0), False) == Action.MOVE_FORWARD
    assert c.active and c.started == 1
    # the stop rule no longer matters once it is under way
    assert c.step(False, (0.95, 0.0), False) == Action.MOVE_FORWARD
    assert c.step(False, (0.7, 0.0), False) == Action.STOP


def test_it_turns_to_the_estimate_before_moving() -> None:
    c = CloseIn(steps=1)
    assert c.step(True, (1.0, math.radians(30)), False) == Action.TURN_LEFT
    assert c.step(False, (1.0, math.radians(15)), False) == Action.TURN_LEFT
    assert c.step(False, (1.0, math.radians(-20)), False) == Action.TURN_RIGHT
    assert c.step(False, (1.0, math.radians(3)), False) == Action.MOVE_FORWARD
    assert c.step(False, (0.75, math.radians(3)), False) == Action.STOP


def test_it_stops_at_once_without_an_estimate_on_one_behind_or_one_within_a_step() -> None:
    for rel in (None, (1.0, math.radians(120)), (0.2, 0.0)):
        c = CloseIn(steps=3)
        assert c.step(True, rel, False) == Action.STOP
        assert not c.active and c.started == 0


def test_min_m_stops_at_once_near_the_estimate_and_ends_the_approach_there() -> None:
    c = CloseIn(steps=2, min_m=0.5)
    assert c.step(True, (0.45, 0.0), False) == Action.STOP  # a step away, but within min_m: no approach
    assert c.started == 0
    assert c.step(True, (0.8, 0.0), False) == Action.MOVE_FORWARD
    assert c.step(False, (0.55, 0.0), False) == Action.MOVE_FORWARD
    c.reset()
    assert c.step(True, (0.7, 0.0), False) == Action.MOVE_FORWARD
    assert c.step(False, (0.48, 0.0), False) == Action.STOP  # one step was enough to come within min_m
    assert CloseIn(steps=2).step(True, (0.45, 0.0), False) == Action.MOVE_FORWARD  # the default: within a step


def test_a_blocked_move_or_a_lost_estimate_ends_it() -> None:
    c = CloseIn(steps=4)
    assert c.step(True, AHEAD, False) == Action.MOVE_FORWARD
    assert c.step(False, AHEAD, True) == Action.STOP
    c.reset()
    assert not c.active and c.started == 0
    assert c.step(True, AHEAD, False) == Action.MOVE_FORWARD
    assert c.step(False, None, False) == Action.STOP


@settings(max_examples=200, deadline=None)
@given(st.integers(1, 4), st.floats(0.3, 3.0), st.floats(-math.pi / 4, math.pi / 4))
def test_following_its_own_estimate_it_always_stops_within_a_bounded_number_of_actions(
        steps: int, dist: float, bearing: float) -> None:
    """Driven by a real GoalEstimate that its own actions move: it ends with STOP, after at most steps + MAX_TURNS actions,
    with at most ``steps`` forward moves, never farther from the estimated point than where it began."""
    g = GoalEstimate()
    g.measure(0.5, dist, 1.0)  # a sighting straight ahead; turning the pose puts it at the drawn bearing
    g.pose = (0.0, 0.0, -bearing)
    c = CloseIn(steps=steps)
    rel = g.relative()
    assert rel is not None
    start = rel[0]
    forward, actions, action = 0, 0, c.step(True, rel, False)
    while action != Action.STOP:
        actions += 1
        forward += action == Action.MOVE_FORWARD
        g.advance(action)
        action = c.step(False, g.relative(), False)
        assert actions <= steps + MAX_TURNS
    assert forward <= steps
    end = g.relative()
    assert end is not None and end[0] <= start + 1e-9


def test_ahead_it_closes_in_straight_on_where_no_estimate_leads() -> None:
    for rel in (None, (1.0, math.radians(120)), (0.2, 0.0)):
        c = CloseIn(steps=2, ahead=True)
        assert c.step(True, rel, False) == Action.MOVE_FORWARD  # no turn toward an estimate to the side
        assert c.active and c.started == 1
        assert c.step(False, rel, False) == Action.MOVE_FORWARD
        assert c.step(False, rel, False) == Action.STOP
    c = CloseIn(steps=3, ahead=True)
    assert c.step(True, None, False) == Action.MOVE_FORWARD
    assert c.step(False, None, True) == Action.STOP  # blocked


def test_ahead_a_usable_estimate_still_leads() -> None:
    c = CloseIn(steps=2, ahead=True)
    assert c.step(True, (1.0, math.radians(30)), False) == Action.TURN_LEFT
    assert c.step(False, (0.2, 0.0), False) == Action.STOP  # on it: the estimate's approach ends there


def test_the_committed_agent_at_the_goal_view_stops_or_closes_in_as_its_options_say() -> None:
    """Started on the goal pose (P(stop) fires on the first view, and no sighting places the goal point, which is at
    the camera): without closing in it stops at once, and so does the default (closing in on the estimate: there is
    none); closing in ahead moves twice."""
    from agent_worker.feudalnav.agent import make_agent
    from services.nav_types import Pose
    from sim_worker.evaluation.loop import run_episode
    from sim_worker.world.env import HouseEnv
    from tests.house_fixtures import apartment
    from tests.test_runner import _episode

    env = HouseEnv(apartment())
    try:
        ep = _episode(env, Pose(10.5, 3.2, 0.0), (10.5, 3.2))
        got = {}
        for name, opts in {"off": {"close_in_steps": 0}, "estimate": {},
                           "ahead": {"close_in_ahead": True}}.items():
            agent = make_agent(threads=1, **opts)
            run = run_episode(env, ep, agent, seed=1, max_steps=20)
            got[name] = ([r.action for r in run.trajectory[1:]], agent.episode_info()["close_ins"])
    finally:
        env.close()
    assert got["off"] == ([Action.STOP], 0)
    assert got["estimate"] == ([Action.STOP], 0)
    assert got["ahead"] == ([Action.MOVE_FORWARD, Action.MOVE_FORWARD, Action.STOP], 1)


def test_with_confirm_an_approach_whose_last_view_does_not_confirm_is_given_up() -> None:
    from agent_worker.feudalnav.close_in import MAX_UNCONFIRMED

    c = CloseIn(steps=1, confirm=True)
    assert c.step(True, AHEAD, False, confirmed=True) == Action.MOVE_FORWARD
    assert c.step(False, (0.75, 0.0), False, confirmed=True) == Action.STOP  # the second view agrees: stop
    c.reset()
    for k in range(MAX_UNCONFIRMED):
        assert c.step(True, AHEAD, False, confirmed=True) == Action.MOVE_FORWARD
        assert c.step(False, (0.75, 0.0), False, confirmed=False) is None  # it does not: the hierarchy goes on
        assert not c.active and c.unconfirmed == k + 1
    assert c.step(True, AHEAD, False) == Action.MOVE_FORWARD
    assert c.step(False, (0.75, 0.0), False, confirmed=False) == Action.STOP  # the episode's allowance is spent
    # without confirm the view at the end does not matter
    plain = CloseIn(steps=1)
    assert plain.step(True, AHEAD, False) == Action.MOVE_FORWARD
    assert plain.step(False, (0.75, 0.0), False, confirmed=False) == Action.STOP

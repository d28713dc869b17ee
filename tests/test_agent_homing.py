"""Homing on the goal point (agent_worker.feudalnav.homing): placements, dead reckoning, decay."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agent_worker.feudalnav.homing import GoalEstimate, LookAround, bearing_of_x, x_of_bearing
from agent_worker.training.goal import x_of_bearing as x_of_bearing_array
from services.nav_types import Action


@settings(max_examples=100, deadline=None)
@given(st.floats(-1.0, 1.0))
def test_column_and_bearing_are_inverse_and_agree_with_training(b: float) -> None:
    x = x_of_bearing(b)
    assert bearing_of_x(x) == pytest.approx(b, abs=1e-9)
    import numpy as np

    assert x == pytest.approx(float(x_of_bearing_array(np.array([b]))[0]), abs=1e-9)


def test_out_of_view_bearings_go_to_the_border_on_their_side() -> None:
    assert x_of_bearing(math.radians(100)) == 0.0  # left of the view
    assert x_of_bearing(math.radians(-170)) == 1.0


def test_a_sighting_ahead_then_walking_to_it() -> None:
    g = GoalEstimate()
    assert g.relative() is None
    g.measure(0.5, 1.0, 0.9)  # straight ahead, 1 m
    d, b = g.relative()  # type: ignore[misc]
    assert d == pytest.approx(1.0) and b == pytest.approx(0.0, abs=1e-9)
    g.advance(Action.MOVE_FORWARD)
    g.advance(Action.MOVE_FORWARD)
    assert g.relative()[0] == pytest.approx(0.5)  # type: ignore[index]
    for _ in range(6):  # turn 90 deg left: the point is now on the right
        g.advance(Action.TURN_LEFT)
    d, b = g.relative()  # type: ignore[misc]
    assert d == pytest.approx(0.5) and b == pytest.approx(-math.pi / 2)


def test_a_blocked_move_is_taken_back() -> None:
    g = GoalEstimate()
    g.measure(0.5, 2.0, 1.0)
    g.advance(Action.MOVE_FORWARD)
    g.undo_forward()
    assert g.relative()[0] == pytest.approx(2.0)  # type: ignore[index]


def test_sightings_are_weighted_and_the_estimate_expires() -> None:
    g = GoalEstimate(decay=1.0, max_age=3)
    g.measure(0.5, 1.0, 1.0)
    g.measure(0.5, 3.0, 3.0)  # three times as confident: the mean lies at 2.5 m
    assert g.relative()[0] == pytest.approx(2.5)  # type: ignore[index]
    assert g.sightings == 2
    for _ in range(3):
        g.advance(Action.TURN_LEFT)
    assert g.relative() is not None
    g.advance(Action.TURN_LEFT)
    assert g.relative() is None
    g.measure(0.5, float("nan"), 1.0)  # a head without range places nothing
    assert g.relative() is None


def test_reset_forgets_everything() -> None:
    g = GoalEstimate()
    g.measure(0.2, 1.5, 0.7)
    g.advance(Action.MOVE_FORWARD)
    g.reset()
    assert g.relative() is None and g.pose == (0.0, 0.0, 0.0) and g.sightings == 0


def test_look_around_turns_once_per_spot_where_the_goal_is_estimated_near() -> None:
    from agent_worker.feudalnav.homing import LookAround

    look = LookAround(near_m=0.75, turns=4, max_scans=2, spacing_m=1.0)
    assert look.step(None, (0.0, 0.0, 0.0)) is None  # no estimate
    assert look.step((2.0, 0.0), (0.0, 0.0, 0.0)) is None  # too far
    turns = [look.step((0.5, 0.3), (0.0, 0.0, 0.0)) for _ in range(4)]
    assert turns == [Action.TURN_LEFT] * 4 and not look.active
    assert look.step((0.5, 0.3), (0.4, 0.0, 0.0)) is None  # the same spot: no second scan
    assert look.step((0.5, 0.3), (1.5, 0.0, 0.0)) == Action.TURN_LEFT  # 1.5 m on: a second scan
    look.cancel()
    assert look.step((0.5, 0.3), (3.0, 0.0, 0.0)) is None  # max_scans reached
    assert look.scans == 2
    look.reset()
    assert look.scans == 0 and look.step((0.1, 0.0), (0.0, 0.0, 0.0)) == Action.TURN_LEFT
    assert LookAround(turns=0).step((0.1, 0.0), (0.0, 0.0, 0.0)) is None  # off


def test_look_around_scans_bound_the_scans_an_episode() -> None:
    look = LookAround(turns=2, max_scans=1, spacing_m=0.5)
    assert look.step((0.5, 0.0), (0.0, 0.0, 0.0)) == Action.TURN_LEFT
    assert look.step((0.5, 0.0), (0.0, 0.0, 0.0)) == Action.TURN_LEFT  # the scan's second turn
    assert look.step((0.5, 0.0), (5.0, 0.0, 0.0)) is None  # far from the first spot, but the one scan is spent
    assert look.scans == 1


def test_an_estimate_steers_once_its_weight_reaches_min_weight_and_until_it_is_dropped() -> None:
    g = GoalEstimate(min_weight=0.5)
    g.measure(0.5, 2.0, 0.3)
    assert g.xy is not None and g.relative() is None  # placed, not trusted yet
    g.advance(Action.TURN_LEFT)
    g.measure(0.5, 2.0, 0.3)  # 0.3 x 0.85 + 0.3 = 0.555
    assert g.relative() is not None
    for _ in range(5):
        g.advance(Action.TURN_LEFT)  # the weight decays below 0.5: still trusted
    assert g.weight < 0.5 and g.relative() is not None
    g.drop()
    g.measure(0.5, 2.0, 0.3)
    assert g.relative() is None  # a new estimate earns its trust again
    assert GoalEstimate().relative() is None
    first = GoalEstimate()
    first.measure(0.5, 2.0, 0.01)
    assert first.relative() is not None  # min_weight 0: from the first sighting, as before


def test_look_around_also_starts_where_the_stop_confidence_reaches_confidence_at() -> None:
    look = LookAround(turns=2, max_scans=2, spacing_m=1.0, confidence_at=0.6)
    assert look.step(None, (0.0, 0.0, 0.0), confidence=0.59) is None  # no estimate and below the value
    assert look.step(None, (0.0, 0.0, 0.0), confidence=0.6) == Action.TURN_LEFT  # no estimate needed
    assert look.step(None, (0.0, 0.0, 0.0), confidence=0.0) == Action.TURN_LEFT  # the scan goes on
    assert look.step(None, (0.3, 0.0, 0.0), confidence=0.9) is None  # the same spot: no second scan
    assert look.step(None, (2.0, 0.0, 0.0), confidence=0.9) == Action.TURN_LEFT
    assert LookAround(turns=2).step(None, (0.0, 0.0, 0.0), confidence=1.0) is None  # 0: off


def test_walk_scan_starts_a_look_around_every_so_many_metres_without_an_estimate() -> None:
    from agent_worker.feudalnav.start_scan import WalkScan

    w = WalkScan(every_m=1.0, max_scans=2)
    poses = [(0.25 * i, 0.0, 0.0) for i in range(20)]
    due = [w.due(p, estimate=False, scanning=False) for p in poses[:5]]
    assert due == [False, False, False, False, True]  # 1 m walked at the fifth pose
    assert not w.due(poses[5], estimate=True, scanning=False)  # an estimate steers: homing, no scan
    assert not w.due(poses[6], estimate=False, scanning=True)  # a look-around under way resets the count
    assert [w.due(p, False, False) for p in poses[7:11]] == [False, False, False, True]
    assert w.scans == 2 and not any(w.due(p, False, False) for p in poses[11:])  # max_scans reached
    w.reset()
    assert w.scans == 0 and not any(w.due((0.0, 0.0, 0.1 * k), False, False) for k in range(30))  # turning walks nowhere
    assert not any(WalkScan().due(p, False, False) for p in poses)  # every_m 0: off


def test_an_uncounted_look_around_leaves_the_episodes_scans_to_the_estimate() -> None:
    look = LookAround(max_scans=1)
    look.start((0.0, 0.0, 0.0), counted=False)
    assert look.active and look.scans == 0
    while look.active:
        assert look.step(None, (0.0, 0.0, 0.0)) == Action.TURN_LEFT
    assert look.step((0.5, 0.0), (3.0, 0.0, 0.0)) == Action.TURN_LEFT and look.scans == 1  # the estimate's own scan

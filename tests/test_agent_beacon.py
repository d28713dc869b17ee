"""agent_worker.feudalnav.beacon: a partner's "toward" click as a place to go (option feedback_beacon), the turn in
place on arrival, and the agent's intervene() wiring it to its landmark graph."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agent_worker.feudalnav.beacon import Beacon
from agent_worker.feudalnav.homing import LookAround
from agent_worker.feudalnav.landmarks import dead_reckon
from services.nav_types import Action


def test_no_target_no_steering_and_a_disabled_beacon_ignores_clicks() -> None:
    b = Beacon()
    assert b.steer((0.0, 0.0, 0.0)) is None and not b.arrived
    off = Beacon(enabled=False)
    off.point_to(3, (2.0, 0.0), (0.0, 0.0, 0.0))
    assert off.target is None and off.steer((0.0, 0.0, 0.0)) is None


@settings(max_examples=50, deadline=None)
@given(st.floats(-8, 8), st.floats(-8, 8), st.floats(-math.pi, math.pi))
def test_the_bearing_points_at_the_target_from_any_pose(x: float, y: float, yaw: float) -> None:
    b = Beacon(reach_m=0.5)
    b.point_to(1, (x, y), (0.0, 0.0, 0.0))
    got = b.steer((0.0, 0.0, yaw))
    if math.hypot(x, y) < 0.5:
        assert got is None and b.arrived
        return
    assert got is not None and -math.pi <= got[1] <= math.pi
    dist, bearing = got
    assert dist == pytest.approx(math.hypot(x, y))
    assert dist * math.cos(yaw + bearing) == pytest.approx(x, abs=1e-6)
    assert dist * math.sin(yaw + bearing) == pytest.approx(y, abs=1e-6)


def test_walking_to_the_target_arrives_once_and_drops_it() -> None:
    b = Beacon(reach_m=0.5)
    b.point_to(2, (2.0, 0.0), (0.0, 0.0, 0.0))
    pose = (0.0, 0.0, 0.0)
    arrivals = []
    for _ in range(10):
        got = b.steer(pose)
        arrivals.append(b.arrived)
        if got is not None:
            assert abs(got[1]) < 1e-9  # straight ahead
        pose = dead_reckon(pose, Action.MOVE_FORWARD)
    assert arrivals.count(True) == 1 and b.arrivals == 1 and b.target is None


def test_a_target_expires_a_newer_click_replaces_it_and_away_drops_it() -> None:
    b = Beacon(max_steps=3)
    b.point_to(1, (5.0, 0.0), (0.0, 0.0, 0.0))
    assert [b.steer((0.0, 0.0, 0.0)) is not None for _ in range(4)] == [True, True, True, False]
    assert b.target is None and b.arrivals == 0 and not b.arrived
    b.point_to(1, (5.0, 0.0), (0.0, 0.0, 0.0))
    b.point_to(2, (0.0, 5.0), (0.0, 0.0, 0.0))
    assert b.node_id == 2 and b.steer((0.0, 0.0, 0.0))[1] == pytest.approx(math.pi / 2)
    b.leave(1)  # another node: kept
    assert b.node_id == 2
    b.leave(2)
    assert b.target is None
    b.point_to(4, (1.0, 1.0), (0.0, 0.0, 0.0))
    b.reset()
    assert (b.target, b.arrivals, b.arrived) == (None, 0, False)


def test_the_node_is_placed_as_the_graph_shows_it_and_held_in_the_steering_frame() -> None:
    # the graph (blocked moves counted as made) thinks the agent is at (3, 0) facing +x, the node 2 m behind it;
    # the steering frame (blocked moves taken back) has the agent at (1, 0) facing +y: the node is 2 m behind there
    b = Beacon(reach_m=0.1)
    b.point_to(5, (1.0, 0.0), (3.0, 0.0, 0.0), (1.0, 0.0, math.pi / 2))
    assert b.target == pytest.approx((1.0, -2.0))
    dist, bearing = b.steer((1.0, 0.0, math.pi / 2))
    assert dist == pytest.approx(2.0) and abs(bearing) == pytest.approx(math.pi)


def test_a_forced_scan_turns_a_full_round_once_and_counts() -> None:
    look = LookAround(turns=4)
    look.start((0.0, 0.0, 0.0))
    look.start((0.0, 0.0, 0.0))  # already turning: not restarted
    assert [look.step(None, (0.0, 0.0, 0.0)) for _ in range(5)] == [Action.TURN_LEFT] * 4 + [None]
    assert look.scans == 1
    off = LookAround(turns=0)
    off.start((0.0, 0.0, 0.0))
    assert off.scans == 0 and off.step(None, (0.0, 0.0, 0.0)) is None

"""The landmark graph behind human feedback: dead reckoning, node creation from MPM positions, edges, lookups."""

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from agent_worker.feudalnav.landmarks import FORWARD_M, LandmarkGraph
from services.nav_types import Action


def test_dead_reckoning_follows_the_actions():
    g = LandmarkGraph(px_per_unit=40.0)
    for a in [Action.MOVE_FORWARD] * 4 + [Action.TURN_LEFT] * 6 + [Action.MOVE_FORWARD] * 2 + [Action.STOP]:
        g.advance(a)
    x, y, yaw = g.pose
    assert x == pytest.approx(4 * FORWARD_M) and y == pytest.approx(2 * FORWARD_M)  # 6 x 15 deg = a left turn
    assert yaw == pytest.approx(math.pi / 2)


def test_nodes_appear_for_new_mpm_regions_only():
    g = LandmarkGraph(px_per_unit=10.0, new_node_px=3.0)
    assert g.observe((0.0, 0.0)) is not None  # the first step always makes node 0
    g.advance(Action.MOVE_FORWARD)
    assert g.observe((0.2, 0.0)) is None  # 2 px away: still node 0
    g.advance(Action.MOVE_FORWARD)
    n1 = g.observe((1.0, 0.0))  # 10 px away: a new landmark where the robot is now
    assert n1 is not None and n1.node_id == 1 and n1.position_m == pytest.approx((2 * FORWARD_M, 0.0))
    g.observe((0.1, 0.0))  # back near node 0: an edge, no new node
    assert len(g.nodes) == 2 and g.edges == [(0, 1)] and g.current == 0
    d = g.to_dict()
    assert [n["node_id"] for n in d["nodes"]] == [0, 1] and d["edges"] == [[0, 1]]


def test_unknown_node_is_a_clear_error():
    g = LandmarkGraph(px_per_unit=10.0)
    with pytest.raises(ValueError, match="still empty"):
        g.node(0)
    g.observe((0.0, 0.0))
    with pytest.raises(ValueError, match=r"nodes 0\.\.0"):
        g.node(3)


@given(st.lists(st.tuples(st.floats(-3, 3), st.floats(-3, 3)), min_size=1, max_size=60))
def test_every_position_is_near_some_node(points):
    g = LandmarkGraph(px_per_unit=40.0, new_node_px=3.0)
    for p in points:
        g.observe(p)
    for p in points:
        assert min(math.dist(n.latent_xy, p) for n in g.nodes) * 40.0 <= 3.0 + 1e-9
    for a, b in g.edges:
        assert a != b and 0 <= a < len(g.nodes) and 0 <= b < len(g.nodes)

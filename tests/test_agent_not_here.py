"""A partner's "away" click on the node the agent is at as "the goal is not here" (option feedback_not_here,
agent_worker.feudalnav.not_here): no stop there, no goal estimate there, an approach given up."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from agent_worker.feudalnav.agent import make_agent
from agent_worker.feudalnav.close_in import CloseIn
from agent_worker.feudalnav.homing import GoalEstimate
from agent_worker.feudalnav.not_here import NotHere
from services.nav_types import Action, Observation


@settings(max_examples=100, deadline=None)
@given(st.floats(-5, 5), st.floats(-5, 5), st.floats(0.1, 3.0))
def test_a_place_rules_out_what_lies_within_its_radius_and_nothing_else(x: float, y: float, r: float) -> None:
    n = NotHere(radius_m=r)
    assert not n.covers((x, y))
    assert n.mark((1.0, -1.0))
    assert n.covers((x, y)) == (math.hypot(x - 1.0, y + 1.0) < r)
    n.reset()
    assert not n.covers((1.0, -1.0))


def test_disabled_it_marks_nothing() -> None:
    n = NotHere(enabled=False)
    assert not n.mark((0.0, 0.0)) and not n.covers((0.0, 0.0))


def test_a_vetoed_sighting_places_no_goal_point_and_drop_forgets_one() -> None:
    g = GoalEstimate()
    g.measure(0.5, 2.0, 0.9, veto=lambda pt: math.hypot(pt[0] - 2.0, pt[1]) < 1.0)  # straight ahead, 2 m: vetoed
    assert g.xy is None and g.sightings == 0
    g.measure(0.5, 2.0, 0.9, veto=lambda pt: False)
    assert g.xy is not None and g.sightings == 1
    g.drop()
    assert g.xy is None and g.relative() is None


def test_cancel_gives_up_an_approach_under_way() -> None:
    c = CloseIn(steps=2)
    assert c.step(True, (1.5, 0.0), False) == Action.MOVE_FORWARD and c.active
    c.cancel()
    assert not c.active and c.step(False, (1.25, 0.0), False) is None


def test_an_away_click_on_the_agents_node_holds_off_the_stop_there(tiny_weights: Path) -> None:
    rng = np.random.default_rng(0)
    obs = Observation(rng.integers(0, 255, (90, 120, 3), dtype=np.uint8), np.full((90, 120), 3.0, np.float32))
    got = {}
    for flag in (False, True):
        # alpha_m 0: every view passes the stop rule; no closing in, so the rule stops at once
        agent = make_agent(checkpoint=str(tiny_weights), backend="torch", alpha_m=0.0, close_in_steps=0,
                           feedback_not_here=flag)
        agent.reset(obs, seed=0)
        first = agent.act(obs)
        current = agent.landmarks.current
        assert first == Action.STOP and current is not None
        agent.intervene({"node_id": current, "kind": "away"})
        got[flag] = [agent.act(obs) for _ in range(3)]
        assert agent.not_here.places == ([agent.home.pose[:2]] if flag else [])
        assert agent.episode_info()["not_here"] == int(flag)
    assert got[False] == [Action.STOP] * 3
    assert Action.STOP not in got[True]  # turning in place: still within the ruled-out place
    # an "away" on another node is the MPM edit alone
    other = make_agent(checkpoint=str(tiny_weights), backend="torch", alpha_m=0.0, close_in_steps=0,
                       feedback_not_here=True)
    other.reset(obs, seed=0)
    other.act(obs)
    other.landmarks.current = None
    other.intervene({"node_id": 0, "kind": "away"})
    assert other.not_here.places == [] and other.act(obs) == Action.STOP


def test_a_look_around_reports_its_best_confidence_over_every_view_and_the_estimate_it_started_on() -> None:
    from agent_worker.feudalnav.homing import LookAround

    look = LookAround(turns=3, spacing_m=0.5)
    assert look.step((0.5, 0.0), (0.0, 0.0, 0.0), 0.1, (0.5, 0.0)) == Action.TURN_LEFT and look.finished is None
    assert [look.step((0.5, 0.0), (0.0, 0.0, 0.0), c, (9.0, 9.0)) for c in (0.4, 0.2)] == [Action.TURN_LEFT] * 2
    assert look.finished is None  # the view after the last turn is still to come
    assert look.step((0.5, 0.0), (0.0, 0.0, 0.0), 0.7) is None  # the same spot: no second scan
    assert look.finished == (0.7, (0.5, 0.0))  # the last view counts; the estimate is the one the scan started on
    assert look.step((0.5, 0.0), (0.0, 0.0, 0.0)) is None and look.finished is None  # reported once
    look.start((3.0, 0.0, 0.0))  # the partner's beacon: no estimate behind it
    for _ in range(3):
        look.step(None, (3.0, 0.0, 0.0))
    look.step(None, (3.0, 0.0, 0.0), 0.05)
    assert look.finished == (0.05, None)
    look.step((0.5, 0.0), (6.0, 0.0, 0.0), 0.0, (6.5, 0.0))
    look.cancel()
    assert look.step(None, (6.0, 0.0, 0.0)) is None and look.finished is None  # cut short: no verdict


@settings(max_examples=100, deadline=None)
@given(st.floats(0.0, 1.0), st.floats(0.01, 1.0), st.floats(-3, 3), st.floats(-3, 3))
def test_a_scan_below_rule_out_rules_its_estimate_out_for_sightings_but_not_for_stops(
        peak: float, rule_out: float, x: float, y: float) -> None:
    n = NotHere(rule_out=rule_out)
    dropped = n.after_scan((peak, (1.0, 1.0)), (x, y))
    ruled_out = peak < rule_out
    assert n.unseen == ([(1.0, 1.0)] if ruled_out else [])
    assert dropped == (ruled_out and math.hypot(x - 1.0, y - 1.0) < n.radius_m)
    assert n.covers_sighting((1.2, 0.9)) == ruled_out
    assert not n.covers((1.0, 1.0))  # the partner's places alone forbid a stop
    assert not n.after_scan(None, (1.0, 1.0)) and not n.after_scan((0.0, None), (1.0, 1.0))
    assert not NotHere().after_scan((0.0, (1.0, 1.0)), (1.0, 1.0))  # rule_out 0: never
    n.reset()
    assert n.unseen == [] and not n.covers_sighting((1.0, 1.0))


def test_look_rule_out_is_checked() -> None:
    import pytest

    with pytest.raises(ValueError, match="look_rule_out"):
        make_agent(look_rule_out=1.5)

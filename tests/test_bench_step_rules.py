"""bench/bench_step_rules.py: forward moves by rule around the arrival, look-around peaks by the spot's distance, and
the step tags themselves on a real agent."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from tests.test_service_support import ROOT

sys.path.insert(0, str(ROOT / "bench"))
import bench_step_rules  # noqa: E402


def _step(tags: list[str], p_stop: float = 0.0, estimate_m: float | None = None) -> dict:
    return {"tags": tags, "p_stop": p_stop, "estimate_m": estimate_m}


def test_moves_are_split_at_the_arrival_and_a_look_arounds_last_view_counts() -> None:
    # x from 3 m before the goal: waynet, homing, arrival (1 m), a 2-turn look-around, the worker on, the stop
    xs = [-3.0, -2.0, -1.0, -1.0, -1.0, -0.5, -0.5]
    actions = [-1, 1, 1, 2, 2, 1, 0]
    steps = [_step([]), _step([], estimate_m=2.0), _step(["look"], 0.05, 0.5), _step(["look"], 0.2, 0.5),
             _step([], 0.95, 0.5), _step(["close_in"], 1.0, 0.4)]
    row = {"episode_key": "h/e", "metrics": {"success": 1.0}, "agent_info": {"steps": steps},
           "trajectory": [[x, 0.0, 0.0, a, 0] for x, a in zip(xs, actions)]}
    f = bench_step_rules.figures([row, {**row, "episode_key": "h/e2", "metrics": {"success": 0.0}}],
                                 {"h/e": (0.0, 0.0), "h/e2": (10.0, 0.0)})
    assert f["successes"] == 1 and f["episodes"] == 2
    assert f["forward_moves"] == {"before": {"waynet": 1, "homing": 1}, "after": {"homing": 1}}
    assert f["metres_per_success"]["after"] == {"homing": pytest.approx(0.5)}
    # the view after the last turn (0.95) is the peak; the failed episode's goal lies 11 m from the same spot
    assert f["look_peaks"]["0.9-0.99"] == {"<=1m": 1, ">2m": 1} and f["look_peaks"]["0.0-0.1"] == {}


def test_every_step_of_a_real_agent_is_tagged(tiny_weights: Path) -> None:
    from agent_worker.feudalnav.agent import make_agent
    from services.nav_types import Observation

    agent = make_agent(checkpoint=str(tiny_weights), backend="torch")
    rng = np.random.default_rng(0)

    def obs() -> Observation:
        return Observation(rgb=rng.integers(0, 255, (90, 120, 3), dtype=np.uint8),
                           depth=rng.uniform(0.5, 3.0, (90, 120)).astype(np.float32))

    with bench_step_rules.tagged_steps(), bench_step_rules.tagged_steps():  # nested: wraps nothing twice
        agent.reset(obs(), seed=0)
        for _ in range(5):
            agent.act(obs())
        steps = agent.episode_info()["steps"]
    assert "steps" not in agent.episode_info()  # the class is restored on exit
    assert len(steps) == 5 and all(bench_step_rules.step_rule(s) in
                                   {"waynet", "homing", "close_in", "look", "escape", "clearance"} for s in steps)
    assert "step" not in agent.look.__dict__  # the wrappers are gone between steps

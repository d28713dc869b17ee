"""bench/bench_path_phases.py: a successful episode's path split at the goal's first sighting, and its revisits."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from tests.test_service_support import ROOT

sys.path.insert(0, str(ROOT / "bench"))
import bench_path_phases  # noqa: E402


def _row(success: float, xs: list[float], conf: list[float], shortest: float) -> dict:
    traj = [[x, 0.0, 0.0, 1 if i else -1, 0] for i, x in enumerate(xs)]
    return {"metrics": {"success": success, "length_shortest": shortest}, "trajectory": traj,
            "goal_trace": {"confidence": conf}}


def test_a_detour_before_the_sighting_is_what_perfect_exploration_removes() -> None:
    # out 2 m the wrong way and back, then 3 m to the goal, recognised 1 m before it
    xs = [0.0, -1.0, -2.0, -1.0, 0.0, 1.0, 2.0, 3.0]
    conf = [0.0] * 6 + [0.9, 0.9]
    geo = [3.0 - x for x in xs]
    ph = bench_path_phases.episode_phases(_row(1.0, xs, conf, 3.0), geo, 0.5)
    assert ph["before_m"] == pytest.approx(6.0) and ph["after_m"] == pytest.approx(1.0)
    assert ph["left_m"] == pytest.approx(1.0)
    assert ph["spl"] == pytest.approx(3.0 / 7.0)
    assert ph["perfect_exploration"] == pytest.approx(1.0) and ph["perfect_homing"] == pytest.approx(3.0 / 7.0)
    assert bench_path_phases.episode_phases(_row(0.0, xs, conf, 3.0), geo, 0.5) is None


def test_revisits_count_forward_moves_back_near_a_place_left_long_before() -> None:
    out_and_back = np.array([[float(x), 0.0] for x in list(range(0, 15)) + list(range(14, -1, -1))])
    hits, moves = bench_path_phases.revisit_share(out_and_back, list(range(1, len(out_and_back))))
    assert moves == len(out_and_back) - 1 and hits > 0
    straight = np.array([[float(x), 0.0] for x in range(30)])
    assert bench_path_phases.revisit_share(straight, list(range(1, 30))) == (0, 29)


def test_the_path_after_arrival_within_the_success_radius_and_the_spl_of_stopping_there() -> None:
    # 3 m straight to a goal at x = 3, into the radius at x = 2.0 (the step that begins there), on to x = 3.5, back
    xs = [0.0, 1.0, 2.0, 3.0, 3.5, 3.0]
    row = _row(1.0, xs, [0.0] * 6, 3.0)
    row["goal_trace"]["within"] = [0, 0, 1, 1, 1, 1]
    ph = bench_path_phases.episode_phases(row, [3.0 - x for x in xs], 0.5)
    assert ph["after_arrival_m"] == pytest.approx(2.0)  # 2 -> 3 -> 3.5 -> 3
    assert ph["spl"] == pytest.approx(3.0 / 4.0) and ph["stop_on_arrival"] == pytest.approx(1.0)
    row["goal_trace"]["within"] = []  # a record without the trace: nothing after arrival
    ph = bench_path_phases.episode_phases(row, [3.0 - x for x in xs], 0.5)
    assert ph["after_arrival_m"] == 0.0 and ph["stop_on_arrival"] == pytest.approx(ph["spl"])
    assert ph["walk_away"] == 0.0
    # in at x = 2, away to x = 5 and back: 5 m after arrival, a walk-away
    away = [0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 4.0, 3.0]
    row = _row(1.0, away, [0.0] * len(away), 3.0)
    row["goal_trace"]["within"] = [0, 0, 1, 1, 0, 0, 0, 1]
    ph = bench_path_phases.episode_phases(row, [abs(3.0 - x) for x in away], 0.5)
    assert ph["after_arrival_m"] == pytest.approx(5.0) and ph["walk_away"] == 1.0
    assert ph["stop_m"] == pytest.approx(0.0)  # stopped on the goal

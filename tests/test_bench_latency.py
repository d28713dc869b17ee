"""The latency bench's figures (bench/bench_latency.py, bench/service_tree.py): the steps/s while a job's episodes
waited in the queue, read from a real api database, and each round's ratio against the direct runs beside it."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

from bench_latency import shape_summary  # noqa: E402
from service_tree import while_queued  # noqa: E402

from api.scheduler import JobSpec  # noqa: E402
from tests.test_api_support import FakeClock, api_settings, make_scheduler, make_split, metrics  # noqa: E402


def test_while_queued_counts_the_steps_inside_the_window_from_first_to_last_lease(tmp_path: Path) -> None:
    settings = api_settings(tmp_path)
    make_split(settings.episodes_dir, per_cell=1)
    clock = FakeClock()
    s = make_scheduler(settings, clock)
    job = s.create_job(JobSpec(agent="random", split="test", max_episodes=3))
    a, b = s.request_lease("sim-1", ["agent-1"]), s.request_lease("sim-1", ["agent-1"])  # both at t = 0
    assert a is not None and b is not None
    clock.advance(10)
    assert s.report_result(a.lease_id, job, a.episode_key, metrics(num_steps=100), [[0, 0, 0]]).stored  # 0-10 s
    c = s.request_lease("sim-1", ["agent-1"])  # the last lease, at t = 10: the queue is empty after it
    assert c is not None
    clock.advance(10)
    assert s.report_result(b.lease_id, job, b.episode_key, metrics(num_steps=40), [[0, 0, 0]]).stored  # 0-20 s
    clock.advance(20)
    assert s.report_result(c.lease_id, job, c.episode_key, metrics(num_steps=80), [[0, 0, 0]]).stored  # 10-40 s
    got = while_queued(tmp_path / "feudalnav.sqlite", job)
    # in the window 0-10 s: all of a's 100 steps, half of b's 40, none of c's
    assert got == {"queued_window_s": pytest.approx(10.0), "queued_steps_per_s": pytest.approx(12.0), "tail_s": pytest.approx(30.0)}
    with pytest.raises(ValueError, match=f"job {job + 1} has no finished leased episode"):
        while_queued(tmp_path / "feudalnav.sqlite", job + 1)


def run(condition: str, n: int, rate: float, queued: float, tail: float = 1.0) -> dict[str, Any]:
    return {"condition": condition, "round": n, "steps_per_s": rate, "queued_steps_per_s": queued, "tail_s": tail,
            "most_in_flight_per_runner": None}


def test_each_round_is_set_against_the_direct_runs_on_either_side() -> None:
    runs = [run("direct", 0, 100, 110), run("proxy-0ms", 0, 95, 105), run("delayed", 0, 90, 99, tail=4.0),
            run("direct", 1, 200, 220), run("proxy-0ms", 1, 150, 160), run("delayed", 1, 120, 132, tail=6.0),
            run("direct", 2, 100, 110)]
    s = shape_summary(runs, (3, 2, 12))
    assert s["delayed_over_direct_rounds"] == pytest.approx([90 / 150, 120 / 150])
    assert s["queued_delayed_over_direct_rounds"] == pytest.approx([99 / 165, 132 / 165])
    assert s["delayed_over_direct"] == pytest.approx(105 / 150) and s["direct_steps_per_s"] == 100
    assert s["delayed_over_proxy_0ms"] == pytest.approx((90 / 95 + 120 / 150) / 2)
    assert s["tail_s"] == {"direct": 1.0, "delayed": 5.0} and s["rounds"] == 2

"""The leaderboard (api/leaderboard.py, GET /leaderboard, /dashboard/leaderboard): latest done job per agent,
variant and checkpoint; sorted by success; 95 % intervals; never two episode sets in one table."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from hypothesis import given, strategies as st

from api.app import create_app
from api.leaderboard import leaderboard
from api.scheduler import JobSpec, Scheduler
from services.metrics import mean_interval, wilson_interval
from tests.test_api_support import FakeClock, api_settings, make_scheduler, make_split, metrics


def run_job(s: Scheduler, clock: FakeClock, successes: list[float], **spec: object) -> int:
    """A job whose episodes, in lease order, succeed as `successes` says (SPL 0.8 x success)."""
    job = s.create_job(JobSpec(split="test", **spec))  # type: ignore[arg-type]
    for success in successes:
        grant = s.request_lease("sim-1", ["agent-1"])
        assert grant is not None and grant.job_id == job
        clock.advance(1)
        s.report_result(grant.lease_id, job, grant.episode_key, metrics(success=success, spl=0.8 * success), [[0, 0, 0]])
    assert s.request_lease("sim-1", ["agent-1"]) is None
    return job


@pytest.fixture
def board(tmp_path: Path) -> tuple[Scheduler, FakeClock, Path]:
    settings = api_settings(tmp_path)
    make_split(settings.episodes_dir, per_cell=2)  # 12 episodes
    clock = FakeClock()
    return make_scheduler(settings, clock), clock, tmp_path


def test_rows_rank_agents_by_success_with_the_latest_job_standing(board: tuple[Scheduler, FakeClock, Path]) -> None:
    s, clock, _ = board
    run_job(s, clock, [1.0] * 12, agent="oracle")
    old = run_job(s, clock, [0.0] * 12, agent="random")
    new = run_job(s, clock, [1.0] * 3 + [0.0] * 9, agent="random")
    variant = run_job(s, clock, [1.0] * 6 + [0.0] * 6, agent="random", variant={"stop_probability": 0.5})
    (table,) = leaderboard(s, "test", None)
    assert table.episodes == 12
    assert [(r.agent, r.job_id) for r in table.rows] == [("oracle", 1), ("random", variant), ("random", new)]
    assert old not in {r.job_id for r in table.rows}
    top, mid, low = table.rows
    assert (top.success, top.spl, top.episodes) == (100.0, pytest.approx(80.0), 12)
    assert top.averages == {"straight": {"success": 100.0, "spl": pytest.approx(80.0)}, "curved": {"success": 100.0, "spl": pytest.approx(80.0)}}
    assert low.success == 25.0
    lo, hi = wilson_interval(3, 12)
    assert low.success_ci == (pytest.approx(100 * lo), pytest.approx(100 * hi))
    assert 0.0 < low.success_ci[0] < 25.0 < low.success_ci[1] < 100.0
    assert top.success_ci[1] == 100.0 and top.success_ci[0] < 100.0  # not empty at 100 %
    assert mid.variant == {"stop_probability": 0.5}


def test_jobs_of_different_episode_sets_are_never_in_one_table(board: tuple[Scheduler, FakeClock, Path]) -> None:
    s, clock, _ = board
    run_job(s, clock, [1.0] * 12, agent="oracle")
    run_job(s, clock, [1.0] * 4, agent="random", max_episodes=4)
    run_job(s, clock, [0.0] * 6, agent="oracle", curvatures=["curved"])
    tables = leaderboard(s, "test", None)
    assert [(t.episodes, [r.agent for r in t.rows]) for t in tables] == [(12, ["oracle"]), (6, ["oracle"]), (4, ["random"])]
    assert len({t.episode_set for t in tables}) == 3
    assert leaderboard(s, "test", "smoke") == [] and leaderboard(s, "val", None) == []


def test_unfinished_and_cancelled_jobs_are_left_out(board: tuple[Scheduler, FakeClock, Path]) -> None:
    s, clock, _ = board
    s.create_job(JobSpec(agent="random", split="test"))
    cancelled = s.create_job(JobSpec(agent="oracle", split="test"))
    s.cancel_job(cancelled)
    assert leaderboard(s, "test", None) == []


@given(st.integers(0, 50), st.integers(1, 50))
def test_the_wilson_interval_holds_the_rate_inside_0_1(k: int, n: int) -> None:
    k = min(k, n)
    lo, hi = wilson_interval(k, n)
    assert 0.0 <= lo <= k / n <= hi <= 1.0 and hi - lo > 0


@given(st.lists(st.floats(0.0, 1.0), min_size=1, max_size=40))
def test_the_mean_interval_holds_the_mean(values: list[float]) -> None:
    mean, lo, hi = mean_interval(values)
    assert 0.0 <= lo <= mean + 1e-12 and mean - 1e-12 <= hi <= 1.0
    assert math.isclose(mean, sum(values) / len(values))


def test_rest_and_dashboard_show_the_same_table(tmp_path: Path) -> None:
    settings = api_settings(tmp_path)
    make_split(settings.episodes_dir, per_cell=2)
    with TestClient(create_app(settings)) as client:
        scheduler: Scheduler = client.app.state.scheduler  # type: ignore[attr-defined]
        clock = FakeClock()
        scheduler._clock = clock  # the jobs' order in time
        run_job(scheduler, clock, [1.0] * 12, agent="oracle", owner="alice")
        run_job(scheduler, clock, [1.0] * 3 + [0.0] * 9, agent="random", variant={"stop_probability": 0.1}, owner="bob")
        body = client.get("/leaderboard", params={"split": "test"}).json()
        (table,) = body["tables"]
        assert [(r["agent"], r["success"], r["job"], r["owner"]) for r in table["rows"]] == [
            ("oracle", 100.0, "/jobs/1", "alice"), ("random", 25.0, "/jobs/2", "bob")]
        assert table["rows"][1]["success_ci"][0] < 25.0 < table["rows"][1]["success_ci"][1]
        assert client.get("/leaderboard", params={"split": "../etc"}).status_code == 422
        assert client.get("/leaderboard").status_code == 422  # split is required
        page = client.get("/dashboard/leaderboard", params={"split": "test"}).text
        assert 'data-agent="oracle"' in page and 'data-agent="random"' in page and "stop_probability=0.1" in page
        assert '<td class="l" data-col="owner">alice</td>' in page and '<td class="l" data-col="owner">bob</td>' in page
        assert page.index('data-agent="oracle"') < page.index('data-agent="random"')
        assert client.get("/dashboard/leaderboard", params={"split": "a/b"}).status_code == 422
        assert "no job finished on val/all yet" in client.get("/dashboard/leaderboard", params={"split": "val"}).text
        assert "test/all" in client.get("/dashboard/leaderboard").text  # the boards there are


def test_jobs_on_other_default_weights_are_rows_of_their_own(board: tuple[Scheduler, FakeClock, Path]) -> None:
    from api.scheduler import AgentOffer

    s, clock, _ = board
    s.worker_alive("agent-1", "agent")
    s.worker_offers("agent-1", [AgentOffer("random", None, "", (), "weights-a")])
    run_job(s, clock, [1.0] * 6 + [0.0] * 6, agent="random")
    s.worker_offers("agent-1", [AgentOffer("random", None, "", (), "weights-b")])  # retrained, same name
    run_job(s, clock, [1.0] * 3 + [0.0] * 9, agent="random")
    (table,) = leaderboard(s, "test", None)
    assert [(r.agent, r.checkpoint_digest, r.success) for r in table.rows] == [("random", "weights-a", 50.0), ("random", "weights-b", 25.0)]

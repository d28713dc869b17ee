"""The scheduler without HTTP: leases, results, retries, fairness, cancellation, restart, episode selection."""

from __future__ import annotations

import dataclasses
import threading
from datetime import timedelta
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings as hyp_settings, strategies as st

from api.episode_selection import EpisodeSelection, SelectionError, StaleEpisodes, select_episodes
from api.scheduler import JobSpec, Scheduler, UnknownEpisode, UnknownJob
from services.episodes import GENERATOR_VERSION, read_episode_file, subset_size, write_episode_file
from tests.test_api_support import FakeClock, api_settings, make_scheduler, make_split, metrics


@pytest.fixture
def env(tmp_path: Path) -> tuple[Scheduler, FakeClock, Path]:
    settings = api_settings(tmp_path)
    make_split(settings.episodes_dir)
    clock = FakeClock()
    return make_scheduler(settings, clock), clock, tmp_path


def drain(s: Scheduler, sim: str = "sim-1", agents: list[str] | None = None) -> int:
    """Lease and finish everything runnable; returns how many results were stored."""
    stored = 0
    while (grant := s.request_lease(sim, agents if agents is not None else ["agent-1"])) is not None:
        stored += s.report_result(grant.lease_id, grant.job_id, grant.episode_key, metrics(), [[0, 0, 0]]).stored
    return stored


def test_lease_result_flow(env: tuple[Scheduler, FakeClock, Path]) -> None:
    s, clock, _ = env
    job = s.create_job(JobSpec(agent="random", split="test", variant={"stop_probability": 0.1}, seed=7))
    status = s.job_status(job)
    assert (status.state, status.total, status.counts["queued"], status.eta_s) == ("queued", 12, 12, None)

    grant = s.request_lease("sim-1", ["agent-1"])
    assert grant is not None
    assert (grant.job_id, grant.agent, grant.agent_worker_id, grant.attempt, grant.seed) == (job, "random", "agent-1", 1, 7)
    assert grant.agent_options == {"stop_probability": 0.1} and not grant.privileged
    assert grant.episode["scene_id"] + "/" + grant.episode["episode_id"] == grant.episode_key
    assert (grant.deadline - clock.now).total_seconds() == 60
    assert not s.is_cancelled(grant.lease_id)
    assert s.job_status(job).state == "running"

    clock.advance(10)
    ack = s.report_result(grant.lease_id, job, grant.episode_key, metrics(), [[0.0, 0.0, 0.0], [0.25, 0.0, 0.0]])
    assert ack.stored and not ack.duplicate and not ack.rejected
    assert s.is_cancelled(grant.lease_id)  # finished: no longer a current lease
    status = s.job_status(job)
    assert status.counts["done"] == 1 and status.counts["queued"] == 11
    assert status.eta_s == pytest.approx(11 * 10.0)  # one episode per 10 s so far
    assert drain(s) == 11
    status = s.job_status(job)
    assert (status.state, status.progress, status.eta_s) == ("done", 1.0, 0.0)
    assert len(s.result_rows(job)) == 12


def test_duplicate_result_changes_nothing(env: tuple[Scheduler, FakeClock, Path]) -> None:
    s, _, _ = env
    job = s.create_job(JobSpec(agent="random", split="test", max_episodes=1))
    grant = s.request_lease("sim-1", ["agent-1"])
    assert grant is not None
    assert s.report_result(grant.lease_id, job, grant.episode_key, metrics(success=1.0), [[1, 2, 3]]).stored
    again = s.report_result(grant.lease_id, job, grant.episode_key, metrics(success=0.0, spl=0.0), [])
    assert again.duplicate and not again.stored and not again.rejected
    rows = s.result_rows(job)
    assert len(rows) == 1 and rows[0]["success"] == 1.0 and rows[0]["spl"] == 0.8
    assert s.episode_detail(s.list_episodes(job).items[0].id).trajectory == [[1, 2, 3]]
    assert s.job_status(job).state == "done"


def test_fair_between_concurrent_jobs(env: tuple[Scheduler, FakeClock, Path]) -> None:
    s, _, _ = env
    a = s.create_job(JobSpec(agent="random", split="test"))
    b = s.create_job(JobSpec(agent="random", split="test", max_episodes=3))
    served = [s.request_lease("sim-1", ["agent-1"]) for _ in range(8)]
    jobs = [g.job_id for g in served if g is not None]
    assert jobs[:6] == [a, b, a, b, a, b]  # round robin while both have work
    assert jobs[6:] == [a, a]  # b has no more queued episodes
    # A later, higher-priority job goes first.
    c = s.create_job(JobSpec(agent="random", split="test", priority=5, max_episodes=1))
    grant = s.request_lease("sim-1", ["agent-1"])
    assert grant is not None and grant.job_id == c


def test_agent_worker_choice(env: tuple[Scheduler, FakeClock, Path]) -> None:
    s, _, _ = env
    s.create_job(JobSpec(agent="random", split="test"))
    assert s.request_lease("sim-1", []) is None  # a learned agent needs an agent worker
    picks = [s.request_lease("sim-1", ["agent-b", "agent-a"]) for _ in range(4)]
    assert [g.agent_worker_id for g in picks if g] == ["agent-a", "agent-b", "agent-a", "agent-b"]
    # None: the agent workers registered alive.
    s.worker_alive("agent-z", "agent")
    grant = s.request_lease("sim-2")
    assert grant is not None and grant.agent_worker_id == "agent-z"
    oracle = s.create_job(JobSpec(agent="oracle", split="test", max_episodes=1, priority=1))
    grant = s.request_lease("sim-1", [])
    assert grant is not None and grant.job_id == oracle and grant.privileged and grant.agent_worker_id is None
    workers = {w.id: w for w in s.list_workers()}
    assert workers["sim-1"].kind == "sim" and workers["sim-1"].alive and workers["sim-1"].leases == 5


def test_worker_gone_requeues_with_attempts(env: tuple[Scheduler, FakeClock, Path]) -> None:
    s, _, _ = env
    job = s.create_job(JobSpec(agent="random", split="test", max_episodes=2))
    s.worker_alive("agent-1", "agent")
    g1 = s.request_lease("sim-1", ["agent-1"])
    g2 = s.request_lease("sim-2", ["agent-1"])
    assert g1 and g2
    assert s.worker_gone("sim-1") == 1
    assert s.is_cancelled(g1.lease_id) and not s.is_cancelled(g2.lease_id)
    page = s.list_episodes(job, state="queued")
    assert [(e.episode_key, e.attempts, e.last_error) for e in page.items] == [
        (g1.episode_key, 1, "sim worker sim-1 disappeared")
    ]
    assert s.worker_gone("agent-1") == 1  # the other lease used that agent worker
    assert s.is_cancelled(g2.lease_id)
    retry = s.request_lease("sim-2", ["agent-2"])
    assert retry is not None and retry.episode_key == g1.episode_key and retry.attempt == 2
    assert not {w.id: w for w in s.list_workers()}["agent-1"].alive


def test_bounded_retries_then_failed_with_reason(env: tuple[Scheduler, FakeClock, Path]) -> None:
    s, _, _ = env
    job = s.create_job(JobSpec(agent="random", split="test", max_episodes=1))
    states = []
    for i in range(3):
        grant = s.request_lease("sim-1", ["agent-1"])
        assert grant is not None and grant.attempt == i + 1
        states.append(s.report_failure(grant.lease_id, f"pybullet crashed #{i}").task_state)
    assert states == ["queued", "queued", "failed"]
    assert s.request_lease("sim-1", ["agent-1"]) is None
    episode = s.list_episodes(job).items[0]
    assert (episode.state, episode.attempts, episode.last_error) == ("failed", 3, "pybullet crashed #2")
    assert s.job_status(job).state == "failed"
    assert not s.report_failure("no-such-lease", "x").current


def test_a_lease_handed_back_by_a_stopping_worker_uses_no_attempt(env: tuple[Scheduler, FakeClock, Path]) -> None:
    s, _, _ = env
    job = s.create_job(JobSpec(agent="random", split="test", max_episodes=1))
    for _ in range(5):  # more hand-backs than max_attempts: the episode is never failed for them
        grant = s.request_lease("sim-1", ["agent-1"])
        assert grant is not None and grant.attempt == 1
        ack = s.report_failure(grant.lease_id, "sim worker stopping", handed_back=True)
        assert ack.current and ack.task_state == "queued"
        assert s.is_cancelled(grant.lease_id)
    episode = s.list_episodes(job).items[0]
    assert (episode.state, episode.attempts, episode.last_error) == ("queued", 0, "sim worker stopping")
    assert not s.report_failure(grant.lease_id, "sim worker stopping", handed_back=True).current  # once only


def test_lease_timeout(env: tuple[Scheduler, FakeClock, Path]) -> None:
    s, clock, _ = env
    job = s.create_job(JobSpec(agent="random", split="test", max_episodes=2))
    g1 = s.request_lease("sim-1", ["agent-1"])
    clock.advance(30)
    g2 = s.request_lease("sim-1", ["agent-1"])
    assert g1 and g2
    assert s.renew_lease(g2.lease_id) == clock.now + timedelta(seconds=60)
    clock.advance(35)  # g1 is 65 s old, g2 was renewed 35 s ago
    assert s.expire_leases() == 1
    assert s.is_cancelled(g1.lease_id) and not s.is_cancelled(g2.lease_id)
    assert s.renew_lease(g1.lease_id) is None
    queued = s.list_episodes(job, state="queued").items
    assert len(queued) == 1 and queued[0].last_error is not None and "timed out" in queued[0].last_error


def test_cancel_keeps_results_and_stops_leases(env: tuple[Scheduler, FakeClock, Path]) -> None:
    s, _, _ = env
    job = s.create_job(JobSpec(agent="random", split="test", max_episodes=4))
    done = s.request_lease("sim-1", ["agent-1"])
    running = s.request_lease("sim-1", ["agent-1"])
    assert done and running
    assert s.report_result(done.lease_id, job, done.episode_key, metrics(), []).stored
    status = s.cancel_job(job)
    assert status.state == "cancelled"
    assert status.counts == {"queued": 0, "leased": 0, "done": 1, "failed": 0, "cancelled": 3}
    assert s.is_cancelled(running.lease_id)
    assert s.request_lease("sim-1", ["agent-1"]) is None
    # The running episode finished before it heard of the cancel: its result is kept, the job stays cancelled.
    late = s.report_result(running.lease_id, job, running.episode_key, metrics(success=0.0, spl=0.0), [])
    assert late.stored
    status = s.job_status(job)
    assert status.state == "cancelled" and status.counts["done"] == 2 and len(s.result_rows(job)) == 2
    with pytest.raises(UnknownJob):
        s.cancel_job(999)


def test_restart_resumes_unfinished_jobs(tmp_path: Path) -> None:
    settings = api_settings(tmp_path)
    make_split(settings.episodes_dir)
    first = make_scheduler(settings)
    job = first.create_job(JobSpec(agent="random", split="test", max_episodes=5))
    g1 = first.request_lease("sim-1", ["agent-1"])
    g2 = first.request_lease("sim-1", ["agent-1"])
    assert g1 and g2
    assert first.report_result(g1.lease_id, job, g1.episode_key, metrics(), []).stored
    del first  # the api dies with g2 outstanding

    second = make_scheduler(settings)
    assert not second.is_cancelled(g2.lease_id)  # still current until resume() runs
    assert second.resume() == 1
    assert second.is_cancelled(g2.lease_id)
    episode = next(e for e in second.list_episodes(job).items if e.episode_key == g2.episode_key)
    assert (episode.state, episode.attempts) == ("queued", 0)  # the api's death costs no attempt
    assert drain(second) == 4
    # g2's worker, reconnected, still resends its result: acknowledged as a duplicate.
    assert second.report_result(g2.lease_id, job, g2.episode_key, metrics(), []).duplicate
    status = second.job_status(job)
    assert status.state == "done" and status.counts["done"] == 5 and len(second.result_rows(job)) == 5


def test_late_result_from_superseded_lease(env: tuple[Scheduler, FakeClock, Path]) -> None:
    s, clock, _ = env
    job = s.create_job(JobSpec(agent="random", split="test", max_episodes=1))
    old = s.request_lease("sim-1", ["agent-1"])
    clock.advance(61)
    assert s.expire_leases() == 1
    new = s.request_lease("sim-2", ["agent-1"])
    assert old and new and new.episode_key == old.episode_key
    assert s.report_result(old.lease_id, job, old.episode_key, metrics(), []).stored
    assert s.is_cancelled(new.lease_id)  # the episode is done: the newer run stops
    assert s.report_result(new.lease_id, job, new.episode_key, metrics(), []).duplicate
    assert s.job_status(job).state == "done"


def test_a_result_for_a_lease_never_granted_is_refused(env: tuple[Scheduler, FakeClock, Path], caplog: pytest.LogCaptureFixture) -> None:
    s, _, _ = env
    job = s.create_job(JobSpec(agent="random", split="test", max_episodes=2))
    a = s.request_lease("sim-1", ["agent-1"])
    b = s.request_lease("sim-1", ["agent-1"])
    assert a and b
    forged = s.report_result("f" * 32, job, a.episode_key, metrics(), [], sim_worker_id="sim-1")
    assert forged.rejected and not forged.stored and not forged.duplicate and "not granted" in (forged.reason or "")
    # a real lease, but granted for the other episode
    crossed = s.report_result(b.lease_id, job, a.episode_key, metrics(), [], sim_worker_id="sim-1")
    assert crossed.rejected and not crossed.stored
    # forged ids without a worker id (an old caller) are refused too, and a forged invalid result releases nothing
    assert s.report_result("f" * 32, job, a.episode_key, metrics(), []).rejected
    assert s.report_result("f" * 32, job, a.episode_key, {"success": 1.0}, []).rejected
    assert s.result_rows(job) == [] and not s.is_cancelled(a.lease_id) and not s.is_cancelled(b.lease_id)
    assert {e.state for e in s.list_episodes(job).items} == {"leased"}
    assert "never granted" in caplog.text
    assert s.report_result(a.lease_id, job, a.episode_key, metrics(), [], sim_worker_id="sim-1").stored


def test_a_result_from_a_worker_not_holding_the_lease_is_refused(
    env: tuple[Scheduler, FakeClock, Path], caplog: pytest.LogCaptureFixture
) -> None:
    s, _, _ = env
    job = s.create_job(JobSpec(agent="random", split="test", max_episodes=1))
    grant = s.request_lease("sim-1", ["agent-1"])
    assert grant is not None
    foreign = s.report_result(grant.lease_id, job, grant.episode_key, metrics(), [], sim_worker_id="sim-evil")
    assert foreign.rejected and not foreign.stored and "sim-evil" in (foreign.reason or "")
    bad = s.report_result(grant.lease_id, job, grant.episode_key, {"success": 1.0}, [], sim_worker_id="sim-evil")
    assert bad.rejected and "invalid" not in (bad.reason or "")  # refused before its metrics are read
    assert s.result_rows(job) == [] and not s.is_cancelled(grant.lease_id)  # the holder's lease stands
    episode = s.list_episodes(job).items[0]
    assert (episode.state, episode.attempts, episode.last_error) == ("leased", 1, None)
    assert "went to sim-1, not sim-evil" in caplog.text
    held = s.report_result(grant.lease_id, job, grant.episode_key, metrics(success=0.0, spl=0.0), [[1, 2, 3]],
                           sim_worker_id="sim-1")
    assert held.stored
    rows = s.result_rows(job)
    assert len(rows) == 1 and rows[0]["success"] == 0.0 and rows[0]["sim_worker"] == "sim-1"


def test_a_failure_from_a_worker_not_holding_the_lease_is_refused(
    env: tuple[Scheduler, FakeClock, Path], caplog: pytest.LogCaptureFixture
) -> None:
    import argparse

    from api.bus_bridge import BusBridge
    from services import messages as m

    s, _, _ = env
    job = s.create_job(JobSpec(agent="random", split="test", max_episodes=1))
    grant = s.request_lease("sim-1", ["agent-1"])
    assert grant is not None
    for handed_back in (False, True):  # neither fails the episode nor hands it back
        foreign = s.report_failure(grant.lease_id, "made up", handed_back=handed_back, sim_worker_id="sim-evil")
        assert foreign.rejected and "sim-evil" in (foreign.reason or "") and foreign.task_state == "leased"
    assert not s.is_cancelled(grant.lease_id)
    episode = s.list_episodes(job).items[0]
    assert (episode.state, episode.attempts, episode.last_error) == ("leased", 1, None)  # no attempt used
    assert "failure refused: lease %s is held by sim-1, not sim-evil" % grant.lease_id in caplog.text
    # through the bus bridge: a rejected ack (the sender stops resending), and the lease stays tracked for cancels
    bridge = BusBridge(s, argparse.Namespace(zenoh_listen=["tcp/127.0.0.1:7447"], zenoh_connect=[]))
    bridge._leases[grant.lease_id] = object()  # type: ignore[assignment]
    report = m.FailureReport(lease_id=grant.lease_id, job_id=job, episode_key=grant.episode_key, sim_worker_id="sim-evil",
                             reason="made up")
    ack = bridge._failure(report)
    assert ack.rejected and not ack.stored and grant.lease_id in bridge._leases
    assert s.list_episodes(job).items[0].state == "leased"
    # the holder's own report is taken (without a worker id, as an old caller, too)
    ack = bridge._failure(report.model_copy(update={"sim_worker_id": "sim-1", "reason": "pybullet crashed"}))
    assert ack.stored and not ack.rejected and grant.lease_id not in bridge._leases
    episode = s.list_episodes(job).items[0]
    assert (episode.state, episode.last_error) == ("queued", "pybullet crashed")
    again = s.request_lease("sim-2", ["agent-1"])
    assert again is not None and s.report_failure(again.lease_id, "x").task_state == "queued"


def test_a_lease_asked_for_by_a_sim_worker_whose_token_went_is_handed_back(env: tuple[Scheduler, FakeClock, Path]) -> None:
    """A lease request still on its way when its sim worker died, answered after the api saw the token go, must not
    leave the episode leased to nobody until lease_timeout_s (found by bench/bench_netns_cut.py's SIGKILL turns)."""
    import argparse

    from api.bus_bridge import BusBridge
    from services import bus
    from services import messages as m

    s, _, _ = env
    job = s.create_job(JobSpec(agent="random", split="test", max_episodes=1))
    bridge = BusBridge(s, argparse.Namespace(zenoh_listen=["tcp/127.0.0.1:7447"], zenoh_connect=[]))
    bridge._on_worker(bus.WorkerEvent("agent", "agent-1", True))
    for alive in (True, False):  # the watcher reports sim-1 joining, then leaving: the scheduler requeues its leases
        bridge._on_worker(bus.WorkerEvent("sim", "sim-1", alive))
    late = bridge._lease(m.LeaseRequest(sim_worker_id="sim-1"))  # the request it sent just before it died
    assert late.lease_id is None and late.retry_after_s
    episode = s.list_episodes(job).items[0]
    assert (episode.state, episode.attempts) == ("queued", 0)  # handed back: no attempt used
    assert "sim-1 gone when the lease was granted" in (episode.last_error or "")
    other = bridge._lease(m.LeaseRequest(sim_worker_id="sim-2"))  # another worker gets it (no token seen: as before)
    assert other.lease_id and s.report_failure(other.lease_id, "x", handed_back=True).task_state == "queued"
    bridge._on_worker(bus.WorkerEvent("sim", "sim-1", True))  # the worker comes back (a link restored): served again
    assert bridge._lease(m.LeaseRequest(sim_worker_id="sim-1")).lease_id


def test_a_late_result_is_accepted_only_from_the_worker_its_lease_went_to(env: tuple[Scheduler, FakeClock, Path]) -> None:
    s, clock, _ = env
    job = s.create_job(JobSpec(agent="random", split="test", max_episodes=1))
    old = s.request_lease("sim-1", ["agent-1"])
    clock.advance(61)
    assert s.expire_leases() == 1
    new = s.request_lease("sim-2", ["agent-1"])
    assert old and new
    # the new holder cannot pass its result off under the old lease, nor another worker under either
    assert s.report_result(old.lease_id, job, old.episode_key, metrics(), [], sim_worker_id="sim-2").rejected
    assert s.report_result(new.lease_id, job, new.episode_key, metrics(), [], sim_worker_id="sim-1").rejected
    assert s.result_rows(job) == [] and not s.is_cancelled(new.lease_id)
    # the expired lease's own worker: its late result is stored, as documented
    assert s.report_result(old.lease_id, job, old.episode_key, metrics(), [], sim_worker_id="sim-1").stored
    assert s.is_cancelled(new.lease_id)
    assert s.report_result(new.lease_id, job, new.episode_key, metrics(), [], sim_worker_id="sim-2").duplicate
    assert len(s.result_rows(job)) == 1 and s.job_status(job).state == "done"


def test_a_late_result_from_before_an_api_restart_is_checked_against_its_grant(tmp_path: Path) -> None:
    settings = api_settings(tmp_path)
    make_split(settings.episodes_dir)
    first = make_scheduler(settings)
    job = first.create_job(JobSpec(agent="random", split="test", max_episodes=1))
    grant = first.request_lease("sim-1", ["agent-1"])
    assert grant is not None
    del first
    second = make_scheduler(settings)
    assert second.resume() == 1  # the grants outlive the api: they are in the database
    assert second.report_result(grant.lease_id, job, grant.episode_key, metrics(), [], sim_worker_id="sim-x").rejected
    assert second.report_result(grant.lease_id, job, grant.episode_key, metrics(), [], sim_worker_id="sim-1").stored
    assert second.job_status(job).state == "done"


def test_rejected_results(env: tuple[Scheduler, FakeClock, Path]) -> None:
    s, _, _ = env
    job = s.create_job(JobSpec(agent="random", split="test", max_episodes=1))
    grant = s.request_lease("sim-1", ["agent-1"])
    assert grant is not None
    unknown = s.report_result(grant.lease_id, job, "nope/0", metrics(), [])
    assert unknown.rejected and unknown.reason is not None and "nope/0" in unknown.reason
    bad = dict(metrics())
    del bad["spl"]
    ack = s.report_result(grant.lease_id, job, grant.episode_key, bad, [])
    assert ack.rejected and not ack.stored and ack.reason is not None and "metrics.spl" in ack.reason
    episode = s.list_episodes(job).items[0]
    assert episode.state == "queued" and episode.last_error is not None and "metrics.spl" in episode.last_error
    inf = s.request_lease("sim-1", ["agent-1"])
    assert inf is not None
    assert s.report_result(inf.lease_id, job, inf.episode_key, metrics(distance_to_goal=float("inf")), []).stored
    assert s.result_rows(job)[0]["distance_to_goal"] == float("inf")


def test_interventions(env: tuple[Scheduler, FakeClock, Path]) -> None:
    s, _, _ = env
    job = s.create_job(JobSpec(agent="random", split="test", max_episodes=2, hf_mode="human"))
    heard: list[tuple[int, str | None]] = []
    s.add_intervention_listener(lambda note, lease: heard.append((note.node_id, lease)))
    grant = s.request_lease("sim-1", ["agent-1"])
    assert grant is not None
    note = s.add_intervention(job, grant.episode_key, 4, "toward")
    s.add_intervention(job, grant.episode_key, 9, "away", source="simulated")
    assert heard == [(4, grant.lease_id), (9, grant.lease_id)]
    pending = s.pending_interventions(grant.lease_id)
    assert [(p.node_id, p.kind, p.source) for p in pending] == [(4, "toward", "human"), (9, "away", "simulated")]
    assert pending[0].id == note.id
    assert s.pending_interventions(grant.lease_id) == []  # delivered once
    with pytest.raises(UnknownEpisode):
        s.add_intervention(job, "no/such", 1, "toward")
    with pytest.raises(ValueError, match="kind"):
        s.add_intervention(job, grant.episode_key, 1, "sideways")


def test_interventions_go_only_to_the_current_lease_of_their_episode(env: tuple[Scheduler, FakeClock, Path]) -> None:
    s, clock, _ = env
    job = s.create_job(JobSpec(agent="random", split="test", max_episodes=2, hf_mode="human"))
    a = s.request_lease("sim-1", ["agent-1"])
    b = s.request_lease("sim-2", ["agent-1"])
    assert a and b
    heard: list[tuple[str, str | None]] = []
    s.add_intervention_listener(lambda note, lease: heard.append((note.episode_key, lease)))
    s.add_intervention(job, a.episode_key, 4, "toward")
    s.add_intervention(job, b.episode_key, 7, "away")
    assert heard == [(a.episode_key, a.lease_id), (b.episode_key, b.lease_id)]  # each on its own lease's key
    assert s.pending_interventions("f" * 32) == []  # a forged lease reads nothing, marks nothing
    assert [n.node_id for n in s.pending_interventions(b.lease_id)] == [7]  # only its own episode's
    clock.advance(61)
    assert s.expire_leases() == 2
    assert s.pending_interventions(a.lease_id) == []  # an expired lease reads nothing either
    again = s.request_lease("sim-1", ["agent-1"])
    assert again is not None and again.episode_key == a.episode_key
    assert [n.node_id for n in s.pending_interventions(again.lease_id)] == [4]  # still undelivered for the new lease


def test_simulated_interventions_are_stored_with_the_result(env: tuple[Scheduler, FakeClock, Path]) -> None:
    s, _, _ = env
    job = s.create_job(JobSpec(agent="random", split="test", max_episodes=2, hf_mode="simulated"))
    grant = s.request_lease("sim-1", ["agent-1"])
    assert grant is not None
    bad = s.report_result(grant.lease_id, job, grant.episode_key, metrics(), [], [{"node_id": -1, "kind": "toward"}])
    assert bad.rejected and "interventions[0].node_id" in (bad.reason or "")
    grant = s.request_lease("sim-1", ["agent-1"])  # the rejected result sent the episode back to the queue
    assert grant is not None
    bad = s.report_result(grant.lease_id, job, grant.episode_key, metrics(), [], [{"node_id": 2, "kind": "left"}])
    assert bad.rejected and "interventions[0].kind" in (bad.reason or "")
    grant = s.request_lease("sim-1", ["agent-1"])
    assert grant is not None
    log = [{"step": 40, "node_id": 3, "kind": "toward"}, {"step": 40, "node_id": 0, "kind": "away"}]
    assert s.report_result(grant.lease_id, job, grant.episode_key, metrics(), [], log).stored
    assert s.report_result(grant.lease_id, job, grant.episode_key, metrics(), [], log).duplicate
    task = next(e for e in s.list_episodes(job, None, 10, 0).items if e.episode_key == grant.episode_key)
    notes = s.episode_detail(task.id).interventions
    assert [(n.node_id, n.kind, n.source, n.delivered) for n in notes] == [(3, "toward", "simulated", True), (0, "away", "simulated", True)]


def test_failures_of_reruns_only_the_failed_episodes(env: tuple[Scheduler, FakeClock, Path]) -> None:
    s, _, _ = env
    first = s.create_job(JobSpec(agent="random", split="test", max_episodes=6))
    failed = []
    while (g := s.request_lease("sim-1", ["agent-1"])) is not None:
        ok = len(failed) >= 2  # the first two episodes fail, the rest succeed
        if not ok:
            failed.append(g.episode_key)
        assert s.report_result(g.lease_id, g.job_id, g.episode_key, metrics(success=1.0 if ok else 0.0, spl=0.8 if ok else 0.0), []).stored
    rerun = s.create_job(JobSpec(agent="random", split="test", hf_mode="simulated", failures_of=first))
    keys = [e.episode_key for e in s.list_episodes(rerun, None, 50, 0).items]
    assert sorted(keys) == sorted(failed)
    assert s.job_status(rerun).filters["failures_of"] == first
    capped = s.create_job(JobSpec(agent="random", split="test", failures_of=first, max_episodes=1))
    assert s.job_status(capped).total == 1
    with pytest.raises(SelectionError, match="failures_of: no job 999"):
        s.create_job(JobSpec(agent="random", split="test", failures_of=999))
    with pytest.raises(SelectionError, match="failed none"):
        s.create_job(JobSpec(agent="random", split="test", failures_of=first, difficulties=["hard"], curvatures=["curved"]))


def test_concurrent_leases_never_share_an_episode(env: tuple[Scheduler, FakeClock, Path]) -> None:
    s, _, _ = env
    s.create_job(JobSpec(agent="random", split="test"))
    s.create_job(JobSpec(agent="oracle", split="test"))
    grants: list[tuple[int, str]] = []
    lock = threading.Lock()

    def worker(name: str) -> None:
        while (g := s.request_lease(name, ["agent-1"])) is not None:
            with lock:
                grants.append((g.job_id, g.episode_key))
            s.report_result(g.lease_id, g.job_id, g.episode_key, metrics(), [])

    threads = [threading.Thread(target=worker, args=(f"sim-{i}",)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    assert len(grants) == 24 and len(set(grants)) == 24


# ---- episode selection -----------------------------------------------------------------------------------


def test_selection_filters_subset_and_cap(tmp_path: Path) -> None:
    make_split(tmp_path, per_cell=3, subsets={"picked": ["sceneA/se0", "sceneB/ch1", "sceneA/ch2"]})
    keys = [e.key for e in select_episodes(tmp_path, EpisodeSelection("test", max_episodes=4))]
    assert keys == ["sceneA/se0", "sceneB/se1", "sceneA/se2", "sceneA/sm0"]  # cell by cell, first n
    chosen = select_episodes(tmp_path, EpisodeSelection("test", curvatures=["curved"], difficulties=["hard", "easy"]))
    assert [(e.curvature, e.difficulty) for e in chosen] == [("curved", "easy")] * 3 + [("curved", "hard")] * 3
    picked = select_episodes(tmp_path, EpisodeSelection("test", subset="picked"))
    assert [e.key for e in picked] == ["sceneA/se0", "sceneB/ch1", "sceneA/ch2"]
    smoke = select_episodes(tmp_path, EpisodeSelection("test", subset="smoke"))  # cut: first 2 per cell
    assert len(smoke) == 12 and all(e.episode_id[-1] in "01" for e in smoke)
    # A subset's own files win over the cut.
    make_split(tmp_path / "test" / "subsets", split="smoke", per_cell=1, cells=[("straight", "hard")])
    assert [e.key for e in select_episodes(tmp_path, EpisodeSelection("test", subset="smoke"))] == ["sceneA/sh0"]


def test_selection_matches_the_in_process_evaluator(tmp_path: Path) -> None:
    splits = pytest.importorskip("sim_worker.episodes.splits")
    make_split(tmp_path, per_cell=3)
    make_split(tmp_path, split="val", per_cell=12)
    for split, subset, curvatures, difficulties in [
        ("test", None, None, None),
        ("test", "smoke", None, None),
        ("test", None, ["curved"], ["hard", "easy"]),
        ("val", "dev", None, None),
        ("val", "dev", ["straight"], ["medium"]),
        ("val", "smoke", None, None),
    ]:
        ours = select_episodes(tmp_path, EpisodeSelection(split, subset, curvatures, difficulties))
        theirs = splits.load_episodes(split, subset, curvatures, difficulties, episodes_dir=tmp_path)
        assert [e.key for e in ours] == [e.key for e in theirs]
    assert len(select_episodes(tmp_path, EpisodeSelection("val", "dev"))) == 6 * subset_size("val", "dev")


def _restamp(directory: Path, version: int | None, only: str | None = None) -> None:
    """Rewrite the cell files of `directory` (or the one named `only`) as made by episode generator `version`."""
    for path in sorted(directory.glob("*.json.gz")):
        if only is None or path.name.startswith(only):
            info = {} if version is None else {"generator_version": version}
            write_episode_file(path, [dataclasses.replace(e, info=info) for e in read_episode_file(path)])


def test_val_dev_from_the_full_files_or_from_its_own(tmp_path: Path) -> None:
    full = make_split(tmp_path, split="val", per_cell=12)
    cut = [e.key for e in select_episodes(tmp_path, EpisodeSelection("val", "dev"))]
    assert cut == [e.key for i in range(0, 72, 12) for e in full[i : i + 10]]  # the first 10 of each cell
    only_dev = tmp_path / "only_dev"
    make_split(only_dev / "val" / "subsets", split="dev", per_cell=10)  # `feudalnav episodes --split val --subset dev`
    own = select_episodes(only_dev, EpisodeSelection("val", "dev"))
    assert len(own) == 60 and [e.key for e in own] == cut


def test_a_subset_of_another_split_is_refused_naming_this_splits_subsets(tmp_path: Path) -> None:
    make_split(tmp_path, split="test", per_cell=2, subsets={"picked": ["sceneA/se0"]})
    make_split(tmp_path / "test" / "subsets", split="dev", per_cell=1)  # even where such files exist
    make_split(tmp_path, split="val", per_cell=2)
    with pytest.raises(SelectionError) as err:
        select_episodes(tmp_path, EpisodeSelection("test", subset="dev"))
    assert err.value.field == "subset" and err.value.status_code == 422
    assert "['picked', 'smoke', 'standard']" in err.value.message and "`dev` is a subset of val only" in err.value.message
    with pytest.raises(SelectionError) as err:
        select_episodes(tmp_path, EpisodeSelection("val", subset="tuning"))
    assert "unknown subset 'tuning' of split 'val': expected one of ['dev', 'smoke', 'standard']" in err.value.message


@pytest.mark.parametrize(
    ("subset", "stale_dir", "command"),
    [
        (None, "val", "feudalnav episodes --split val`"),
        ("dev", "val", "feudalnav episodes --split val --subset dev`"),  # cut from stale full files
        ("dev", "val/subsets/dev", "feudalnav episodes --split val --subset dev`"),  # its own stale files
        ("picked", "val", "feudalnav episodes --split val`"),  # a key list of the full files
    ],
)
def test_stale_episode_files_are_refused_with_the_command_that_rebuilds_them(
    tmp_path: Path, subset: str | None, stale_dir: str, command: str
) -> None:
    make_split(tmp_path, split="val", per_cell=12, subsets={"picked": ["sceneA/se0", "sceneB/ch1"]})
    if stale_dir != "val":
        make_split(tmp_path / "val" / "subsets", split="dev", per_cell=10)
    _restamp(tmp_path / "val", GENERATOR_VERSION)  # fresh files pass
    _restamp(tmp_path / stale_dir, GENERATOR_VERSION)
    assert select_episodes(tmp_path, EpisodeSelection("val", subset))
    _restamp(tmp_path / stale_dir, GENERATOR_VERSION - 1, only="curved_hard")
    with pytest.raises(StaleEpisodes) as err:
        select_episodes(tmp_path, EpisodeSelection("val", subset))
    assert err.value.status_code == 409 and err.value.field == ("split" if subset in (None, "picked") else "subset")
    assert f"generator version {GENERATOR_VERSION - 1}, this checkout's is {GENERATOR_VERSION}" in err.value.message
    assert command in err.value.message and "curved_hard.json.gz" in err.value.message
    # the cells a job does not select are not read; files that record no version (hand-made) are taken as they are
    assert select_episodes(tmp_path, EpisodeSelection("val", subset, curvatures=["straight"]))
    _restamp(tmp_path / stale_dir, None)
    assert select_episodes(tmp_path, EpisodeSelection("val", subset))


@pytest.mark.parametrize(
    ("selection", "field", "text"),
    [
        (EpisodeSelection("nope"), "split", "unknown split 'nope'"),
        (EpisodeSelection("../etc"), "split", "not a valid name"),
        (EpisodeSelection("test", subset="missing"), "subset", "unknown subset 'missing'"),
        (EpisodeSelection("test", curvatures=["wiggly"]), "curvatures", "wiggly"),
        (EpisodeSelection("test", curvatures=["curved"]), "curvatures", "no episode file for 'curved'"),
        (EpisodeSelection("test", curvatures=["straight"], difficulties=["hard"]), "difficulties", "'hard'"),
        (EpisodeSelection("test", max_episodes=0), "max_episodes", ">= 1"),
        (EpisodeSelection("empty"), "split", "no episode files"),
    ],
)
def test_selection_errors_name_the_field(tmp_path: Path, selection: EpisodeSelection, field: str, text: str) -> None:
    make_split(tmp_path, cells=[("straight", "easy")])
    (tmp_path / "empty").mkdir()
    with pytest.raises(SelectionError) as err:
        select_episodes(tmp_path, selection)
    assert err.value.field == field and text in err.value.message


def test_create_job_rejects_unknown_agent(env: tuple[Scheduler, FakeClock, Path]) -> None:
    s, _, _ = env
    with pytest.raises(SelectionError) as err:
        s.create_job(JobSpec(agent="wizard", split="test"))
    assert err.value.field == "agent" and "random" in err.value.message


# ---- property: any interleaving keeps one result per episode and loses none ---------------------------------

OPS = st.lists(
    st.one_of(
        st.tuples(st.just("lease"), st.sampled_from(["sim-1", "sim-2"]), st.sampled_from(["agent-1", "agent-2"])),
        st.tuples(st.just("result"), st.integers(0, 20), st.booleans()),
        st.tuples(st.just("fail"), st.integers(0, 20)),
        st.tuples(st.just("gone"), st.sampled_from(["sim-1", "sim-2", "agent-1", "agent-2"])),
        st.tuples(st.just("expire"), st.integers(1, 90)),
        st.tuples(st.just("restart")),
        st.tuples(st.just("cancel"), st.integers(0, 1)),
    ),
    max_size=40,
)


@hyp_settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(ops=OPS)
def test_any_interleaving_keeps_one_result_per_episode(tmp_path_factory: pytest.TempPathFactory, ops: list[tuple]) -> None:
    data_dir = tmp_path_factory.mktemp("prop")
    settings = api_settings(data_dir, database_url="sqlite://", max_attempts=2)
    make_split(settings.episodes_dir, per_cell=1, cells=[("straight", "easy"), ("curved", "hard")], scenes=("a", "b", "c"))
    clock = FakeClock()
    s = make_scheduler(settings, clock, migrate=False)
    sessions = s._sessions  # noqa: SLF001 - a restart reopens the same in-memory database
    jobs = [s.create_job(JobSpec(agent="random", split="test")), s.create_job(JobSpec(agent="oracle", split="test"))]
    grants = []
    cancelled: set[int] = set()
    for op in ops:
        if op[0] == "lease":
            grant = s.request_lease(op[1], [op[2]])
            if grant is not None:
                grants.append(grant)
        elif op[0] == "result" and grants:
            g = grants[op[1] % len(grants)]
            ack = s.report_result(g.lease_id, g.job_id, g.episode_key, metrics(success=float(op[2])), [])
            assert ack.stored or ack.duplicate
        elif op[0] == "fail" and grants:
            s.report_failure(grants[op[1] % len(grants)].lease_id, "boom")
        elif op[0] == "gone":
            s.worker_gone(op[1])
        elif op[0] == "expire":
            clock.advance(op[1])
            s.expire_leases()
        elif op[0] == "restart":
            s = Scheduler(sessions, settings, clock=clock)
            s.resume()
        elif op[0] == "cancel":
            # a job that has already finished stays as it ended (cancel_job leaves terminal jobs alone)
            if s.cancel_job(jobs[op[1]]).state == "cancelled":
                cancelled.add(jobs[op[1]])
    # Then the silent leases time out and the workers run everything left to completion.
    clock.advance(settings.lease_timeout_s + 1)
    s.expire_leases()
    for _ in range(100):
        grant = s.request_lease("sim-9", ["agent-9"])
        if grant is None:
            break
        assert s.report_result(grant.lease_id, grant.job_id, grant.episode_key, metrics(), []).stored
    for job in jobs:
        status = s.job_status(job)
        episodes = s.list_episodes(job, limit=100).items
        results = s.result_rows(job)
        assert status.total == len(episodes) == 2  # no task lost
        assert len({r["episode_key"] for r in results}) == len(results)  # at most one result each
        assert {e.episode_key for e in episodes if e.state == "done"} == {r["episode_key"] for r in results}
        if job in cancelled:
            assert status.state == "cancelled" and all(e.state in ("done", "failed", "cancelled") for e in episodes)
        else:
            assert all(e.state in ("done", "failed") for e in episodes)
            assert status.state == ("failed" if any(e.state == "failed" for e in episodes) else "done")


def test_failed_commit_leaves_no_phantom_lease(env: tuple[Scheduler, FakeClock, Path]) -> None:
    from sqlalchemy import event

    s, _, _ = env
    s.create_job(JobSpec(agent="random", split="test", max_episodes=1))
    fail = {"once": True}

    def boom(session: object) -> None:
        if fail.pop("once", False):
            raise RuntimeError("disk full")

    event.listen(s._sessions, "before_commit", boom)  # noqa: SLF001
    with pytest.raises(RuntimeError, match="disk full"):
        s.request_lease("sim-1", ["agent-1"])
    assert s._active == {}  # noqa: SLF001 - the lease it was about to grant was rolled back
    grant = s.request_lease("sim-1", ["agent-1"])
    assert grant is not None and grant.attempt == 1 and not s.is_cancelled(grant.lease_id)


def test_diagnostics_are_stored_and_validated(env: tuple[Scheduler, FakeClock, Path]) -> None:
    """Reach, closest approach and the goal trace are stored with the result; a bad trace or reach is refused
    naming it; a sim worker that reports no diagnostics (older than them) is stored with them unknown."""
    from services.metrics import pooled_goal_auc, summarize

    s, _, _ = env
    job = s.create_job(JobSpec(agent="random", split="test", max_episodes=3))
    trace = {"confidence": [0.25, None, 0.75], "within": [0, 0, 1]}
    first = s.request_lease("sim-1", ["agent-1"])
    assert first is not None
    for bad, text in (({"confidence": [0.1], "within": [0, 1]}, "goal_trace"), ({"confidence": ["x"], "within": [1]}, "goal_trace.confidence[0]")):
        ack = s.report_result(first.lease_id, job, first.episode_key, metrics(), [], goal_trace=bad)
        assert ack.rejected and ack.reason is not None and text in ack.reason
    ack = s.report_result(first.lease_id, job, first.episode_key, metrics(reach=2.0), [])
    assert ack.rejected and ack.reason is not None and "metrics.reach" in ack.reason
    first = s.request_lease("sim-1", ["agent-1"])  # the first rejection put the episode back in the queue
    assert first is not None
    assert s.report_result(first.lease_id, job, first.episode_key, metrics(stopped=False, reach=0.0, min_euclidean_to_goal=1.5,
                                                                           euclidean_to_goal=2.0), [], goal_trace=trace).stored
    second = s.request_lease("sim-1", ["agent-1"])
    assert second is not None
    old = {k: v for k, v in metrics(euclidean_to_goal=3.0).items() if k not in ("reach", "min_euclidean_to_goal")}
    assert s.report_result(second.lease_id, job, second.episode_key, old, []).stored
    third = s.request_lease("sim-1", ["agent-1"])
    assert third is not None
    assert s.report_result(third.lease_id, job, third.episode_key, metrics(reach=None, min_euclidean_to_goal=None), []).stored
    rows = {r["episode_key"]: r for r in s.result_rows(job)}
    assert rows[first.episode_key]["goal_trace"] == trace and rows[first.episode_key]["reach"] == 0.0
    assert rows[first.episode_key]["min_euclidean_to_goal"] == 1.5
    assert rows[second.episode_key]["reach"] is None and rows[second.episode_key]["goal_trace"] is None
    detail = s.episode_detail(s.list_episodes(job).items[0].id)
    assert detail.goal_trace == trace and detail.metrics is not None and detail.metrics["reach"] == 0.0
    assert pooled_goal_auc(rows.values()) == (1.0, 2)  # the None confidence is not pooled
    cells = summarize(rows.values())
    assert sum(c.stops for c in cells if c.difficulty != "average") == 2 and sum(c.goal_steps for c in cells if c.difficulty != "average") == 2

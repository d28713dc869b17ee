"""Failures with real processes on loopback: SIGKILLed workers, a restarted api, malformed messages.

Every episode must end with exactly one result, equal to the in-process result, none lost, none duplicated.
The sim workers render and send every image (--always-render) although the random agent ignores them, so that
the faults hit the full step protocol and the episodes last long enough to be hit mid-way.
"""

from __future__ import annotations

import os
import re
import signal
import time
from pathlib import Path

import pytest
import zenoh

from services import bus
from services import messages as m
from tests.test_service_support import Service, in_process_results, make_data, wait_for

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory):
    d = tmp_path_factory.mktemp("svc-faults")
    # one house, 8 episodes: enough for a kill to land mid-job with episodes done, running and still queued
    episodes = make_data(d, houses=1, per_cell=2)
    return d, episodes, in_process_results(d, episodes, "random", seed=1)


@pytest.fixture
def service(data, tmp_path: Path):
    svc = Service(data_dir=data[0], log_dir=tmp_path)
    try:
        yield svc
    finally:
        svc.stop()


def check_exactly_once(svc: Service, job_id: int, reference: dict) -> None:
    rows = svc.episodes(job_id)
    assert sorted(r["episode_key"] for r in rows) == sorted(reference)
    assert all(r["state"] == "done" for r in rows), [(r["episode_key"], r["state"], r["last_error"]) for r in rows]
    with svc.client() as c:
        results = c.get(f"/jobs/{job_id}/results").json()
        csv_rows = c.get(f"/jobs/{job_id}/results.csv").text.strip().splitlines()[1:]
    assert results["episodes"] == len(reference)  # one result per episode: nothing lost, nothing twice
    assert len(csv_rows) == len(reference)
    for r in rows:
        detail = svc.episode_detail(r["id"])
        assert detail["trajectory"] == reference[r["episode_key"]]["trajectory"], r["episode_key"]


def running(svc: Service, job_id: int, min_done: int = 1) -> bool:
    counts = svc.job(job_id)["counts"]
    return counts["done"] >= min_done and counts["leased"] >= 1


def test_sigkill_sim_worker_mid_job(data, service: Service) -> None:
    _, _, reference = data
    service.start_api()
    service.start_agent()
    victim = service.start_sim("sim-victim", 2, "--always-render")
    job = service.submit(agent="random", seed=1)
    wait_for(lambda: running(service, job["id"]), 120, "the job to be under way", service)
    victim.signal(signal.SIGKILL)
    service.start_sim("sim-survivor", 2, "--always-render")
    done = service.wait_job(job["id"], timeout=240)
    assert done["state"] == "done", service.logs()
    check_exactly_once(service, job["id"], reference)
    assert "sim worker sim-victim left" in service.procs["api"].log()
    assert any(r["attempts"] >= 2 for r in service.episodes(job["id"])), "the kill hit no running episode"


def test_sigkill_agent_worker_mid_job(data, service: Service) -> None:
    _, _, reference = data
    service.start_api()
    victim = service.start_agent("agent-victim")
    service.start_sim("sim-0", 2, "--always-render")
    job = service.submit(agent="random", seed=1)
    wait_for(lambda: running(service, job["id"]), 120, "the job to be under way", service)
    victim.signal(signal.SIGKILL)
    service.start_agent("agent-survivor")
    done = service.wait_job(job["id"], timeout=240)
    assert done["state"] == "done", service.logs()
    check_exactly_once(service, job["id"], reference)
    assert "agent worker agent-victim left" in service.procs["api"].log()
    assert any(r["attempts"] >= 2 for r in service.episodes(job["id"])), "the kill hit no running episode"


def test_api_restart_mid_job(data, service: Service) -> None:
    _, _, reference = data
    service.start_api()
    service.start_agent()
    service.start_sim("sim-0", 2, "--always-render")
    job = service.submit(agent="random", seed=1)
    wait_for(lambda: running(service, job["id"]), 120, "the job to be under way", service)
    service.procs["api"].signal(signal.SIGKILL)
    service.procs["api"].proc.wait(timeout=10)
    time.sleep(1.0)  # results reported meanwhile wait for the api's acknowledgement
    service.start_api()
    done = service.wait_job(job["id"], timeout=240)
    assert done["state"] == "done", service.logs()
    check_exactly_once(service, job["id"], reference)
    assert "outstanding leases back in the queue" in service.procs["api"].log()  # the restart hit running episodes


def test_malformed_messages_on_every_key_are_rejected_and_workers_keep_serving(data, service: Service) -> None:
    _, _, reference = data
    service.start_api()
    service.start_agent("agent-0", "--batch-window-ms", "0")
    sim = service.start_sim("sim-0", 1, "--always-render")
    job = service.submit(agent="random", seed=1)
    lease = wait_for(lambda: re.findall(r"lease ([0-9a-f]{32}) episode", sim.log()), 120, "a lease", service)[-1]
    junk = [b"", b"\x00garbage", m.encode(m.Cancel(lease_id="someone-else")), m.encode(m.StepReply(lease_id="x", step_index=0, action=1))]
    with zenoh.open(bus.client_config([service.endpoint])) as s:
        # the queryables: the api's lease/result/failure keys and the agent worker's step key answer with an error
        api_keys = [bus.Keys.api_key(verb, "sim-0") for verb in bus.Keys.API_VERBS]
        for key in (*api_keys, bus.Keys.agent_step("agent-0", "sim-0")):
            for payload in junk[:2]:
                replies = list(s.get(key, payload=payload, timeout=5.0))
                assert len(replies) == 1, key
                if replies[0].ok is not None:  # the agent worker answers a StepReply naming the error
                    assert m.decode(replies[0].ok.payload.to_bytes(), m.StepReply).error, key
                else:
                    assert "malformed" in replies[0].err.payload.to_string(), key
        # the subscriptions: the sim worker's episode keys (a Cancel for another lease must not stop this one);
        # retried with a newer lease if the episode ended before the messages came
        for _ in range(10):
            for key in (bus.Keys.episode_cancel("sim-0", lease), bus.Keys.episode_intervention("sim-0", lease)):
                for payload in junk:
                    s.put(key, payload)
            time.sleep(0.5)
            if f"rejected cancel for lease someone-else on the key of lease {lease}" in sim.log():
                break
            lease = re.findall(r"lease ([0-9a-f]{32}) episode", sim.log())[-1]
        # the api's live-view subscription (human-feedback episodes)
        for payload in junk:
            s.put(bus.Keys.live_view("sim-0", lease), payload)
    done = service.wait_job(job["id"], timeout=240)
    assert done["state"] == "done", service.logs()
    check_exactly_once(service, job["id"], reference)
    api_log, agent_log, sim_log = (service.procs[n].log() for n in ("api", "agent-0", "sim-0"))
    for key in api_keys:
        assert f"rejected malformed message on {key}" in api_log
    assert api_log.count(f"rejected malformed message on {bus.Keys.live_view('sim-0', lease)}") == len(junk)
    assert "rejected malformed step request" in agent_log
    assert sim_log.count(f"rejected message on feudalnav/episode/sim-0/{lease}/") >= 5
    assert f"rejected cancel for lease someone-else on the key of lease {lease}" in sim_log


def _children(pid: int) -> list[int]:
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:  # field 4 of /proc/PID/stat: the parent's pid
            out.append(int(stat.parent.name))
    return out


def test_runner_processes_serve_and_a_killed_runner_is_replaced(data, service: Service) -> None:
    _, _, reference = data
    service.start_api()
    service.start_agent()
    sim = service.start_sim("sim-multi", 1, "--always-render", "--processes", "2")

    def runners() -> set[str]:
        with service.client() as c:
            return {w["id"] for w in c.get("/workers").json() if w["alive"] and w["kind"] == "sim"}

    assert wait_for(lambda: runners() == {"sim-multi.0", "sim-multi.1"}, 60, "two runner processes", service)
    job = service.submit(agent="random", seed=1)
    wait_for(lambda: running(service, job["id"]), 120, "the job to be under way", service)
    # spawned runners run "from multiprocessing.spawn import spawn_main"; the resource tracker, if any, does not
    runner_pids = [p for p in _children(sim.proc.pid) if b"spawn_main" in Path(f"/proc/{p}/cmdline").read_bytes()]
    assert len(runner_pids) == 2, runner_pids
    os.kill(runner_pids[0], signal.SIGKILL)
    done = service.wait_job(job["id"], timeout=240)
    assert done["state"] == "done", service.logs()
    check_exactly_once(service, job["id"], reference)
    assert "restarting it" in sim.log()
    assert wait_for(lambda: runners() == {"sim-multi.0", "sim-multi.1"}, 60, "the runner to be back", service)

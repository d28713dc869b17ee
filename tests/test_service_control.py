"""Cancelling a running job and sending interventions, through REST, the bridge and the bus to the workers."""

from __future__ import annotations

import re
import time

import pytest

from tests.test_service_support import Service, make_data

pytestmark = pytest.mark.slow


# a human partner needs time to look (200 ms per step by default); the intervention below needs only a running
# episode, so human-feedback episodes are paced at a few ms per step
HUMAN_STEP_MS = "10"


@pytest.fixture(scope="module")
def shared_service(tmp_path_factory: pytest.TempPathFactory):
    """One api and agent worker for the module's tests (they kill nothing); each test starts its own sim worker."""
    data = tmp_path_factory.mktemp("svc-control")
    make_data(data, houses=2, per_cell=2)
    svc = Service(data_dir=data, log_dir=tmp_path_factory.mktemp("svc-control-logs"))
    try:
        svc.start_api(60.0, "--human-step-ms", HUMAN_STEP_MS)
        svc.start_agent()
        yield svc
    finally:
        svc.stop()


@pytest.fixture
def service(shared_service: Service):
    with shared_service.workers_of_one_test() as svc:
        yield svc


def wait_log(proc, pattern: str, timeout: float, svc: Service) -> list[str]:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        found = re.findall(pattern, proc.log())
        if found:
            return found
        time.sleep(0.1)
    raise AssertionError(f"{pattern!r} not in the log\n{svc.logs()}")


def test_cancel_stops_running_episodes_and_keeps_stored_results(service: Service) -> None:
    sim = service.start_sim("sim-cancel", 2, "--always-render")
    job = service.submit(agent="random", seed=2)
    wait_log(sim, r"lease [0-9a-f]{32} episode", 60, service)
    with service.client() as c:
        r = c.delete(f"/jobs/{job['id']}")
        assert r.status_code == 200, r.text
    assert service.wait_job(job["id"], timeout=30)["state"] == "cancelled"
    wait_log(sim, r"lease [0-9a-f]{32} cancelled", 30, service)  # the running episodes heard the cancel
    time.sleep(2.0)
    n_leases = len(re.findall(r"lease [0-9a-f]{32} episode", sim.log()))
    time.sleep(2.0)
    assert len(re.findall(r"lease [0-9a-f]{32} episode", sim.log())) == n_leases  # nothing more leased
    rows = service.episodes(job["id"])
    done = [r for r in rows if r["state"] == "done"]
    with service.client() as c:
        assert c.get(f"/jobs/{job['id']}/results").json()["episodes"] == len(done)


def test_intervention_reaches_the_agent_worker(service: Service) -> None:
    sim = service.start_sim("sim-hf", 1, "--always-render")
    job = service.submit(agent="random", seed=2, hf_mode="human", max_episodes=8)  # as many as the tries below
    # the random agent takes no interventions: the agent worker says so, for this episode. Retried on a newer
    # lease when the episode ended before the intervention arrived.
    for _ in range(8):
        lease, key = wait_log(sim, r"lease ([0-9a-f]{32}) episode (\S+) agent", 60, service)[-1]
        with service.client() as c:
            r = c.post(f"/jobs/{job['id']}/interventions", json={"episode_key": key, "node_id": 3, "kind": "toward"})
            assert r.status_code in (200, 201), r.text
            note_id = r.json()["id"]
        pattern = rf"agent of episode {lease} takes no interventions; ignoring {note_id}\b"
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline and not re.search(pattern, service.procs["agent-0"].log()):
            time.sleep(0.1)
        if re.search(pattern, service.procs["agent-0"].log()):
            break
    else:
        raise AssertionError(f"no intervention reached the agent worker\n{service.logs()}")
    assert len(re.findall(pattern, service.procs["agent-0"].log())) == 1  # republished copies are dropped
    assert service.wait_job(job["id"], timeout=240)["state"] == "done"

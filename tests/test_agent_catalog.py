"""Workers say what they serve (api.scheduler.catalog): an agent worker's catalog, leases only with a worker that
serves the job's agent, a visible wait while none does, and jobs of agents only a worker has installed."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from agent_worker.serve.worker import AgentServer, catalog, served_agents
from api.app import create_app
from api.episode_selection import SelectionError
from api.scheduler import AgentOffer, JobSpec, Scheduler
from api.scheduler.catalog import offers_of
from services import messages as m
from services.agent_options import OptionSpec, option_from_json, option_json
from services.agent_registry import agent_spec
from tests.test_api_support import TOKEN, FakeClock, api_settings, make_scheduler, make_split

AUTH = {"Authorization": f"Bearer {TOKEN}"}
OUTSIDER = AgentOffer("outsider", "2.1", "installed on the workers only",
                      (OptionSpec("speed", float, 1.0, "how fast", minimum=0.0, maximum=2.0),))


@pytest.fixture
def sched(tmp_path: Path) -> Scheduler:
    settings = api_settings(tmp_path)
    make_split(settings.episodes_dir)
    return make_scheduler(settings, FakeClock())


def test_a_job_waits_visibly_until_a_worker_that_serves_its_agent_is_alive(sched: Scheduler) -> None:
    sched.worker_alive("agent-bc", "agent")
    sched.worker_offers("agent-bc", [AgentOffer("bc", "0.1.0", "", ())])
    job = sched.create_job(JobSpec(agent="random", split="test"))
    assert sched.request_lease("sim-1", ["agent-bc"]) is None
    assert sched.job_status(job).waiting_for == "waiting for a worker that serves random"

    sched.worker_alive("agent-any", "agent")  # no catalog yet: taken to serve the built-ins
    grant = sched.request_lease("sim-1", ["agent-bc", "agent-any"])
    assert grant is not None and grant.agent_worker_id == "agent-any"
    assert sched.job_status(job).waiting_for is None
    sched.worker_offers("agent-any", [])  # its catalog arrives: it serves nothing
    assert sched.request_lease("sim-1", ["agent-bc", "agent-any"]) is None
    assert sched.job_status(job).waiting_for == "waiting for a worker that serves random"


def test_privileged_jobs_never_wait_for_an_agent_worker(sched: Scheduler) -> None:
    job = sched.create_job(JobSpec(agent="oracle", split="test"))
    assert sched.job_status(job).waiting_for is None
    grant = sched.request_lease("sim-1", [])
    assert grant is not None and grant.privileged and grant.agent_worker_id is None


def test_an_agent_only_a_worker_has_installed_takes_jobs_checked_against_its_offer(sched: Scheduler) -> None:
    with pytest.raises(SelectionError, match="unknown agent 'outsider'") as err:
        sched.agent_spec("outsider")
    assert err.value.field == "agent"
    sched.worker_alive("agent-x", "agent")
    sched.worker_offers("agent-x", [OUTSIDER])
    spec = sched.agent_spec("outsider")
    assert (spec.version, spec.privileged) == ("2.1", False)
    with pytest.raises(ValueError, match=r"variant.speed: expected a finite number in \[0, 2\], got 3"):
        spec.check_options({"speed": 3})
    job = sched.create_job(JobSpec(agent="outsider", split="test", variant={"speed": 0.5}))
    grant = sched.request_lease("sim-1", ["agent-x"])
    assert grant is not None and (grant.job_id, grant.agent, grant.agent_worker_id) == (job, "outsider", "agent-x")
    listing = {a.spec.name: a for a in sched.agent_listing()}
    assert listing["outsider"].served_by == ("agent-x",) and not listing["outsider"].installed
    assert listing["random"].installed and listing["random"].served_by == ()
    sched.worker_gone("agent-x")  # its offers go with it
    with pytest.raises(SelectionError, match="unknown agent 'outsider'"):
        sched.agent_spec("outsider")
    assert sched.job_status(job).waiting_for == "waiting for a worker that serves outsider"


def test_rest_lists_agents_and_checks_an_offered_agents_options(tmp_path: Path) -> None:
    settings = api_settings(tmp_path)
    make_split(settings.episodes_dir)
    with TestClient(create_app(settings)) as client:
        scheduler = client.app.state.scheduler  # type: ignore[attr-defined]
        body = {"agent": "outsider", "split": "test", "variant": {"speed": 9}}
        refused = client.post("/jobs", json=body, headers=AUTH)
        assert refused.status_code == 422 and refused.json()["detail"][0]["loc"] == ["body", "agent"], refused.text
        scheduler.worker_alive("agent-x", "agent")
        scheduler.worker_offers("agent-x", [OUTSIDER])
        agents = {a["name"]: a for a in client.get("/agents").json()}
        assert agents["outsider"]["served_by"] == ["agent-x"] and agents["outsider"]["options"][0]["name"] == "speed"
        assert agents["feudalnav"]["installed"] and agents["oracle"]["privileged"]
        refused = client.post("/jobs", json=body, headers=AUTH)
        assert refused.status_code == 422 and refused.json()["detail"][0]["loc"] == ["body", "variant", "speed"], refused.text
        body["variant"] = {"speed": 1.5}
        created = client.post("/jobs", json=body, headers=AUTH)
        assert created.status_code == 201, created.text
        assert created.json()["waiting_for"] is None
        scheduler.worker_gone("agent-x")
        assert client.get(f"/jobs/{created.json()['id']}").json()["waiting_for"] == "waiting for a worker that serves outsider"
        page = client.get("/dashboard").text
        assert "waiting for a worker that serves outsider" in page


def test_the_catalog_message_round_trips_as_version_4_and_older_versions_are_refused() -> None:
    msg = catalog("agent-1", served_agents(["random", "feudalnav"]))
    data = m.encode(msg)
    assert int.from_bytes(bytes(data[4:6]), "little") == 4
    back = m.decode(data, m.AgentCatalog)
    assert back == msg
    offers = {o.name: o for o in offers_of(back)}
    assert offers["feudalnav"].options == agent_spec("feudalnav").options  # options survive JSON exactly
    downgraded = bytearray(data)
    downgraded[4:6] = (3).to_bytes(2, "little")
    with pytest.raises(m.MessageError, match="needs schema version 4"):
        m.decode(bytes(downgraded))


def test_every_built_in_option_survives_its_json_form() -> None:
    for name in ("random", "oracle", "feudalnav", "bc"):
        for spec in agent_spec(name).options:
            assert option_from_json(option_json(spec)) == spec


def test_an_agent_worker_serves_only_what_it_announces() -> None:
    with pytest.raises(ValueError, match="needs ground truth: the sim workers run it"):
        served_agents(["oracle"])
    with pytest.raises(ValueError, match="unknown agent 'nope'"):
        served_agents(["nope"])
    served = [s.name for s in served_agents()]
    assert {"bc", "feudalnav", "random"} <= set(served) and "oracle" not in served
    server = AgentServer(served=["bc"])
    reset = m.encode(m.StepRequest(op="reset", lease_id="l1", step_index=-1, agent_name="random"))
    reply = m.decode(server.handle([bytes(reset)])[0], m.StepReply)
    assert "this agent worker does not serve agent 'random' (it serves ['bc'])" in reply.error  # type: ignore[attr-defined]


def test_a_job_keeps_to_the_weights_it_started_on(sched: Scheduler) -> None:
    old, new = AgentOffer("random", None, "", (), "aaaa"), AgentOffer("random", None, "", (), "bbbb")
    sched.worker_alive("agent-old", "agent")
    sched.worker_offers("agent-old", [old])
    job = sched.create_job(JobSpec(agent="random", split="test"))
    first = sched.request_lease("sim-1", ["agent-old"])
    assert first is not None and sched.job_status(job).checkpoint_digest == "aaaa"
    sched.worker_gone("agent-old")
    sched.worker_alive("agent-new", "agent")
    sched.worker_offers("agent-new", [new])  # other default weights: not the same job's agent
    assert sched.request_lease("sim-1", ["agent-new"]) is None
    assert sched.job_status(job).waiting_for == "waiting for a worker that serves random with the weights aaaa it started on"
    other = sched.create_job(JobSpec(agent="random", split="test"))
    grant = sched.request_lease("sim-1", ["agent-new"])
    assert grant is not None and grant.job_id == other and sched.job_status(other).checkpoint_digest == "bbbb"
    with_path = sched.create_job(JobSpec(agent="random", split="test", checkpoint="/weights/mine", priority=5))
    assert sched.request_lease("sim-1", ["agent-new"]).job_id == with_path  # type: ignore[union-attr]
    assert sched.job_status(with_path).checkpoint_digest is None  # a path of its own: no default weights' digest


def test_the_default_weights_digest_is_announced_without_importing_torch() -> None:
    import subprocess
    import sys

    code = ("import json, sys; from agent_worker.serve.worker import catalog, served_agents; c = catalog('a', served_agents()); "
            "print(json.dumps({o.name: o.checkpoint_digest for o in c.agents})); print('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.splitlines()
    digests = json.loads(out[0])
    assert len(digests["feudalnav"]) == 16 and len(digests["bc"]) == 16 and digests["random"] is None
    assert out[1] == "False"

"""The REST api against a temp SQLite file: submission, progress, results (Table 1 and CSV), paging, auth, errors."""

from __future__ import annotations

import csv
import dataclasses
import io
import os
import re
import stat
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from api.app import create_app
from api.scheduler import Scheduler
from api.settings import ApiSettings, ensure_api_token
from services.episodes import GENERATOR_VERSION, episode_file_name, read_episode_file, write_episode_file
from tests.test_api_support import TOKEN, api_settings, make_scheduler, make_split, metrics

AUTH = {"Authorization": f"Bearer {TOKEN}"}


@pytest.fixture
def settings(tmp_path: Path) -> ApiSettings:
    s = api_settings(tmp_path)
    make_split(s.episodes_dir, per_cell=2, subsets={"pair": ["sceneA/se0", "sceneB/ch1"]})
    return s


@pytest.fixture
def client(settings: ApiSettings) -> Iterator[TestClient]:
    with TestClient(create_app(settings)) as c:
        yield c


def scheduler_of(client: TestClient) -> Scheduler:
    return client.app.state.scheduler  # type: ignore[attr-defined]


def submit(client: TestClient, **body: Any) -> dict[str, Any]:
    response = client.post("/jobs", json={"agent": "random", "split": "test", **body}, headers=AUTH)
    assert response.status_code == 201, response.text
    return response.json()


def run_all(s: Scheduler, success: float = 1.0) -> int:
    n = 0
    while (g := s.request_lease("sim-1", ["agent-1"])) is not None:
        m = metrics(success=success, spl=0.5 * success, num_steps=10 + n, distance_to_goal=float("inf") if n == 0 else 0.5)
        assert s.report_result(g.lease_id, g.job_id, g.episode_key, m, [[0, 0, 0], [n, 0, 0]]).stored
        n += 1
    return n


def test_submit_follow_and_read_results(client: TestClient) -> None:
    job = submit(client, variant={"stop_probability": 0.05}, seed=3)
    assert client.get("/jobs/{}".format(job["id"])).json()["state"] == "queued"
    assert job["total"] == 12 and job["counts"]["queued"] == 12 and job["variant"] == {"stop_probability": 0.05}
    assert run_all(scheduler_of(client)) == 12

    status = client.get(f"/jobs/{job['id']}").json()
    assert status["state"] == "done" and status["progress"] == 1.0 and status["counts"]["done"] == 12
    assert [j["id"] for j in client.get("/jobs").json()] == [job["id"]]
    assert client.get("/jobs", params={"state": "running"}).json() == []

    results = client.get(f"/jobs/{job['id']}/results").json()
    assert results["episodes"] == 12 and results["state"] == "done"
    cells = [(c["curvature"], c["difficulty"]) for c in results["table"]]
    assert cells == [
        ("straight", "easy"), ("straight", "medium"), ("straight", "hard"), ("straight", "average"),
        ("curved", "easy"), ("curved", "medium"), ("curved", "hard"), ("curved", "average"),
    ]  # fmt: skip
    first = results["table"][0]
    assert first["episodes"] == 2 and first["success"] == 100.0 and first["spl"] == 50.0
    assert first["distance_to_goal"] == 0.5  # the unreachable (infinite) one is left out of the mean
    assert "Straight" in results["text"] and "Succ" in results["text"]
    assert first["reach"] == 100.0 and first["stop_precision"] == 100.0 and first["false_stop_rate"] == 0.0
    assert first["goal_auc"] is None and results["goal_auc"] is None  # no goal confidence reported: no AUC
    assert "Reach" in results["text"] and "FStop" in results["text"]

    hard = client.get(f"/jobs/{job['id']}/results", params={"curvature": "curved", "difficulty": ["hard"]}).json()
    assert hard["episodes"] == 2 and [c["difficulty"] for c in hard["table"]] == ["hard", "average"]
    scene = client.get(f"/jobs/{job['id']}/results", params={"scene": "sceneB"}).json()
    assert scene["episodes"] == 6


def test_results_csv(client: TestClient) -> None:
    job = submit(client, curvatures=["straight"], difficulties=["easy"])
    run_all(scheduler_of(client))
    for url, params in ((f"/jobs/{job['id']}/results", {"format": "csv"}), (f"/jobs/{job['id']}/results.csv", {})):
        response = client.get(url, params=params)
        assert response.status_code == 200 and response.headers["content-type"].startswith("text/csv")
        rows = list(csv.DictReader(io.StringIO(response.text)))
        assert [r["episode_key"] for r in rows] == ["sceneA/se0", "sceneB/se1"]
        assert rows[0]["distance_to_goal"] == "inf" and rows[1]["num_steps"] == "11" and rows[1]["stopped"] == "True"
        assert rows[0]["sim_worker"] == "sim-1" and rows[0]["agent_worker"] == "agent-1"
        # the diagnostics per episode: reach, closest approach, a stop within 1 m, no goal confidence
        assert (rows[0]["reach"], rows[0]["min_euclidean_to_goal"], rows[0]["stop_precision"], rows[0]["false_stop_rate"]) == (
            "1.0", "0.4", "1.0", "0.0")
        assert rows[0]["goal_auc"] == "" and rows[0]["goal_steps"] == "0"


def test_results_carry_the_diagnostics(client: TestClient) -> None:
    """Table 1 JSON, its text and the CSV carry reach, stop precision, false-stop rate and the pooled goal AUC."""
    job = submit(client, curvatures=["curved"], difficulties=["hard"])
    s = scheduler_of(client)
    traces = [{"confidence": [0.9, 0.2, 0.6], "within": [1, 0, 0]}, {"confidence": [0.5, 0.3], "within": [1, 0]}]
    finals = [(True, 0.5), (True, 2.5)]  # a good stop, a false stop
    for trace, (stopped, final) in zip(traces, finals):
        g = s.request_lease("sim-1", ["agent-1"])
        assert g is not None
        m = metrics(success=float(final <= 1.0), euclidean_to_goal=final, min_euclidean_to_goal=0.3, stopped=stopped)
        assert s.report_result(g.lease_id, g.job_id, g.episode_key, m, [], goal_trace=trace).stored
    results = client.get(f"/jobs/{job['id']}/results").json()
    hard, avg = results["table"]
    assert hard["difficulty"] == "hard" and avg["difficulty"] == "average"
    assert (hard["reach"], hard["stop_precision"], hard["false_stop_rate"], hard["stops"]) == (100.0, 50.0, 50.0, 2)
    assert hard["goal_steps"] == 5 and hard["goal_auc"] == pytest.approx(5 / 6)  # pooled: 0.5 ranks below 0.6; alone each episode separates
    assert avg["goal_auc"] == hard["goal_auc"] and results["goal_auc"] == hard["goal_auc"] and results["goal_steps"] == 5
    assert "StopPr" in results["text"] and "0.833" in results["text"]
    rows = list(csv.DictReader(io.StringIO(client.get(f"/jobs/{job['id']}/results.csv").text)))
    assert [r["false_stop_rate"] for r in rows] == ["0.0", "1.0"] and [r["goal_steps"] for r in rows] == ["3", "2"]
    assert float(rows[0]["goal_auc"]) == 1.0 and float(rows[1]["goal_auc"]) == 1.0  # each episode alone separates
    detail = client.get(f"/episodes/{s.list_episodes(job['id']).items[0].id}").json()
    assert detail["goal_trace"] == traces[0] and detail["metrics"]["reach"] == 1.0
    page = client.get(f"/dashboard/jobs/{job['id']}").text
    assert "FalseStop" in page and "0.833" in page


def test_episodes_paged_and_detail(client: TestClient) -> None:
    job = submit(client)
    s = scheduler_of(client)
    grant = s.request_lease("sim-1", ["agent-1"])
    assert grant is not None
    s.report_result(grant.lease_id, grant.job_id, grant.episode_key, metrics(), [[0.0, 0.0, 0.0], [0.25, 0.0, 0.0]])
    seen: list[str] = []
    offset: int | None = 0
    while offset is not None:
        page = client.get(f"/jobs/{job['id']}/episodes", params={"limit": 5, "offset": offset}).json()
        assert page["total"] == 12 and len(page["items"]) <= 5
        seen += [e["episode_key"] for e in page["items"]]
        offset = page["next_offset"]
    assert len(seen) == len(set(seen)) == 12 and seen[0] == grant.episode_key
    done = client.get(f"/jobs/{job['id']}/episodes", params={"state": "done"}).json()
    assert done["total"] == 1 and done["items"][0]["success"] == 1.0
    detail = client.get(f"/episodes/{done['items'][0]['id']}").json()
    assert detail["metrics"]["spl"] == 0.8 and detail["trajectory"] == [[0.0, 0.0, 0.0], [0.25, 0.0, 0.0]]
    assert detail["record"]["scene_id"] == "sceneA" and detail["episode"]["state"] == "done"
    queued = client.get(f"/episodes/{done['items'][0]['id'] + 1}").json()
    assert queued["metrics"] is None and queued["trajectory"] is None
    assert client.get("/episodes/99999").status_code == 404
    assert client.get(f"/jobs/{job['id']}/episodes", params={"state": "sleeping"}).status_code == 422


def test_cancel_keeps_results(client: TestClient) -> None:
    job = submit(client, max_episodes=3)
    s = scheduler_of(client)
    g1, g2 = s.request_lease("sim-1", ["agent-1"]), s.request_lease("sim-1", ["agent-1"])
    assert g1 and g2
    s.report_result(g1.lease_id, g1.job_id, g1.episode_key, metrics(), [])
    response = client.delete(f"/jobs/{job['id']}", headers=AUTH)
    assert response.status_code == 200
    assert response.json()["state"] == "cancelled" and response.json()["counts"]["cancelled"] == 2
    assert s.is_cancelled(g2.lease_id)
    assert client.get(f"/jobs/{job['id']}/results").json()["episodes"] == 1
    assert client.delete("/jobs/4242", headers=AUTH).status_code == 404


def test_workers_and_health(client: TestClient) -> None:
    s = scheduler_of(client)
    s.worker_alive("agent-1", "agent", host="box")
    submit(client)
    s.request_lease("sim-1")
    workers = {w["id"]: w for w in client.get("/workers").json()}
    assert workers["agent-1"]["host"] == "box" and workers["agent-1"]["leases"] == 1
    assert workers["sim-1"]["kind"] == "sim" and workers["sim-1"]["alive"]
    assert client.get("/health").json() == {"status": "ok", "database": "ok", "bridge": "none"}
    assert "/jobs/{job_id}/results" in client.get("/openapi.json").json()["paths"]


def test_interventions(client: TestClient) -> None:
    job = submit(client, hf_mode="human", max_episodes=1)
    s = scheduler_of(client)
    grant = s.request_lease("sim-1", ["agent-1"])
    assert grant is not None
    body = {"episode_key": grant.episode_key, "node_id": 3, "kind": "toward"}
    assert client.post(f"/jobs/{job['id']}/interventions", json=body).status_code == 401
    response = client.post(f"/jobs/{job['id']}/interventions", json=body, headers=AUTH)
    assert response.status_code == 201 and response.json()["node_id"] == 3 and not response.json()["delivered"]
    assert [n.node_id for n in s.pending_interventions(grant.lease_id)] == [3]
    bad = client.post(f"/jobs/{job['id']}/interventions", json={**body, "kind": "sideways"}, headers=AUTH)
    assert bad.status_code == 422 and "kind" in bad.json()["message"]
    missing = client.post(f"/jobs/{job['id']}/interventions", json={**body, "episode_key": "x/y"}, headers=AUTH)
    assert missing.status_code == 404 and "x/y" in missing.json()["message"]
    plain = submit(client, max_episodes=1)
    refused = client.post(f"/jobs/{plain['id']}/interventions", json=body, headers=AUTH)
    assert refused.status_code == 409 and refused.json()["message"].startswith("hf_mode")


def test_auth_missing_and_wrong_token(client: TestClient) -> None:
    body = {"agent": "random", "split": "test"}
    missing = client.post("/jobs", json=body)
    assert missing.status_code == 401 and missing.headers["www-authenticate"] == "Bearer"
    wrong = client.post("/jobs", json=body, headers={"Authorization": "Bearer nope"})
    assert wrong.status_code == 401 and wrong.json()["message"] == "invalid bearer token: unknown token"
    assert wrong.headers["www-authenticate"] == 'Bearer error="invalid_token"'
    not_bearer = client.post("/jobs", json=body, headers={"Authorization": f"Basic {TOKEN}"})
    assert not_bearer.status_code == 401
    assert client.delete("/jobs/1").status_code == 401
    assert client.get("/jobs").status_code == 200  # reading needs no token
    assert client.get("/jobs").json() == []  # nothing was created by the refused requests


@pytest.mark.parametrize(
    ("body", "field", "text"),
    [
        ({"agent": "wizard"}, "agent", "unknown agent 'wizard'"),
        ({"curvatures": ["wiggly"]}, "curvatures", "straight"),
        ({"curvatures": []}, "curvatures", "at least 1"),
        ({"max_episodes": -1}, "max_episodes", "greater than or equal to 1"),
        ({"max_episodes": "many"}, "max_episodes", "integer"),
        ({"hf_mode": "maybe"}, "hf_mode", "none"),
        ({"split": "nope"}, "split", "unknown split 'nope'"),
        ({"split": "../../etc"}, "split", "pattern"),
        ({"split": "nofiles"}, "split", "no episode files"),
        ({"subset": "missing"}, "subset", "unknown subset 'missing'"),
        ({"subset": "dev"}, "subset", "expected one of ['pair', 'smoke', 'standard'] (`dev` is a subset of val only)"),
        ({"difficulties": ["hard"], "split": "partial"}, "difficulties", "no episode file for 'hard'"),
        ({"colour": "red"}, "colour", "Extra inputs"),
        ({"agent": None}, "agent", "string"),
        ({"partner": {"check_every": 5}}, "partner", "need hf_mode 'simulated', got 'none'"),
        ({"partner": {"patience": 3}, "hf_mode": "simulated"}, "partner", "has no parameter 'patience'; its parameters are: check_every"),
        ({"partner": {"not_here_confidence": 1.5}, "hf_mode": "simulated"}, "partner", "expected a finite number in [0, 1], got 1.5"),
        ({"partner": {"check_every": 0}, "hf_mode": "simulated"}, "partner", "expected an integer in [1, 100000], got 0"),
        ({"partner": {"not_here": "yes"}, "hf_mode": "simulated"}, "partner", "not_here.bool: Input should be a valid boolean"),
    ],
)
def test_bad_inputs_name_the_field(
    client: TestClient, settings: ApiSettings, body: dict[str, Any], field: str, text: str
) -> None:
    (settings.episodes_dir / "nofiles").mkdir()
    make_split(settings.episodes_dir, split="partial", cells=[("straight", "easy")])
    response = client.post("/jobs", json={"agent": "random", "split": "test", **body}, headers=AUTH)
    assert response.status_code == 422, response.text
    message = response.json()["message"]
    assert re.match(rf"{field}[.:]", message) and text in message, message  # e.g. "curvatures.0: ..."
    assert any(field in [str(p) for p in d["loc"]] for d in response.json()["detail"])


@pytest.mark.parametrize("layout", ["full", "subset"])
def test_val_dev_job_from_the_full_files_or_the_subset_files(tmp_path: Path, layout: str) -> None:
    s = api_settings(tmp_path)
    if layout == "full":  # `feudalnav episodes --split val`: dev is the first 10 of each cell
        make_split(s.episodes_dir, split="val", per_cell=12)
    else:  # `feudalnav episodes --split val --subset dev` alone
        make_split(s.episodes_dir / "val" / "subsets", split="dev", per_cell=10)
    with TestClient(create_app(s)) as c:
        response = c.post("/jobs", json={"agent": "random", "split": "val", "subset": "dev"}, headers=AUTH)
        assert response.status_code == 201, response.text
        assert (response.json()["total"], response.json()["subset"]) == (60, "dev")
        bad = c.post("/jobs", json={"agent": "random", "split": "val", "subset": "tuning"}, headers=AUTH)
        assert bad.status_code == 422
        assert "expected one of ['dev', 'smoke', 'standard']" in bad.json()["message"], bad.json()


def test_stale_episode_files_are_refused_with_409(tmp_path: Path) -> None:
    s = api_settings(tmp_path)
    make_split(s.episodes_dir, split="val", per_cell=12)
    path = s.episodes_dir / "val" / episode_file_name("curved", "easy")
    write_episode_file(path, [dataclasses.replace(e, info={"generator_version": GENERATOR_VERSION - 1}) for e in read_episode_file(path)])
    with TestClient(create_app(s)) as c:
        response = c.post("/jobs", json={"agent": "random", "split": "val", "subset": "dev"}, headers=AUTH)
        assert response.status_code == 409, response.text
        message = response.json()["message"]
        assert message.startswith("subset: ") and str(path) in message
        assert f"generator version {GENERATOR_VERSION - 1}" in message
        assert "rebuild with `feudalnav episodes --split val --subset dev`" in message
        assert c.get("/jobs").json() == []  # nothing stored
        ok = c.post("/jobs", json={"agent": "random", "split": "val", "subset": "dev", "curvatures": ["straight"]}, headers=AUTH)
        assert ok.status_code == 201 and ok.json()["total"] == 30  # the stale cell is not selected


def test_unknown_job_is_404(client: TestClient) -> None:
    for url in ("/jobs/77", "/jobs/77/results", "/jobs/77/results.csv", "/jobs/77/episodes"):
        response = client.get(url)
        assert response.status_code == 404 and "77" in response.json()["message"], url
    assert client.get("/jobs/0").status_code == 422


def test_restart_resumes_jobs(settings: ApiSettings) -> None:
    with TestClient(create_app(settings)) as first:
        job = submit(first, max_episodes=4)
        s = scheduler_of(first)
        g1, g2 = s.request_lease("sim-1", ["agent-1"]), s.request_lease("sim-1", ["agent-1"])
        assert g1 and g2
        s.report_result(g1.lease_id, g1.job_id, g1.episode_key, metrics(), [])
    # A new process on the same database: the outstanding lease is back in the queue, the job finishes.
    with TestClient(create_app(settings)) as second:
        status = second.get(f"/jobs/{job['id']}").json()
        assert status["state"] == "running" and status["counts"] == {
            "queued": 3, "leased": 0, "done": 1, "failed": 0, "cancelled": 0
        }  # fmt: skip
        assert run_all(scheduler_of(second)) == 3
        assert second.get(f"/jobs/{job['id']}").json()["state"] == "done"
        assert second.get(f"/jobs/{job['id']}/results").json()["episodes"] == 4


def test_bridge_hooks_start_and_stop(settings: ApiSettings) -> None:
    events: list[str] = []

    class FakeBridge:
        def __init__(self, scheduler: Scheduler, api_settings: ApiSettings) -> None:
            events.append(f"built {type(scheduler).__name__} {api_settings.max_attempts}")

        def start(self) -> None:
            events.append("start")

        def stop(self) -> None:
            events.append("stop")

    app = create_app(
        settings,
        make_scheduler(settings),
        bridge_factory=FakeBridge,
        on_startup=[lambda app: events.append("startup")],
        on_shutdown=[lambda app: events.append("shutdown")],
    )
    with TestClient(app) as c:
        assert c.get("/health").json()["bridge"] == "running"
    assert events == ["startup", "built Scheduler 3", "start", "stop", "shutdown"]


def test_generated_token_file(tmp_path: Path) -> None:
    s = api_settings(tmp_path, api_token=None)
    token, path = ensure_api_token(s)
    assert path == tmp_path / "api_token" and path.read_text().strip() == token and len(token) >= 32
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o600
    assert ensure_api_token(s) == (token, path)  # reused across restarts
    make_split(s.episodes_dir, per_cell=1, cells=[("straight", "easy")])
    with TestClient(create_app(s)) as c:
        body = {"agent": "random", "split": "test"}
        assert c.post("/jobs", json=body, headers={"Authorization": f"Bearer {token}"}).status_code == 201
        assert c.post("/jobs", json=body, headers=AUTH).status_code == 401


def test_background_sweep_requeues_expired_leases(tmp_path: Path) -> None:
    settings = api_settings(tmp_path, lease_timeout_s=0.05, lease_check_interval_s=0.05)
    make_split(settings.episodes_dir, per_cell=1, cells=[("straight", "easy")])
    with TestClient(create_app(settings)) as c:
        job = submit(c)
        grant = scheduler_of(c).request_lease("sim-1", ["agent-1"])
        assert grant is not None
        deadline = time.monotonic() + 10
        while not scheduler_of(c).is_cancelled(grant.lease_id):
            assert time.monotonic() < deadline, "the lease never expired"
            time.sleep(0.05)
        episode = c.get(f"/jobs/{job['id']}/episodes").json()["items"][0]
        assert episode["state"] == "queued" and "timed out" in episode["last_error"]


def test_what_the_fuzzer_found_is_refused_cleanly(client: TestClient) -> None:
    # tests/test_api_fuzz.py found these: integers past the database's range were a 500, a body that is not UTF-8
    # a 400 the schema did not document and whose reply had no `message`
    huge = 2**63
    for url in (f"/jobs/{huge}", f"/episodes/{huge}", f"/jobs?offset={huge}", f"/jobs/1/episodes?offset={huge}"):
        r = client.get(url)
        assert r.status_code == 422 and "less than or equal to 9223372036854775807" in r.json()["message"], (url, r.text)
    r = client.post("/jobs", json={"agent": "random", "split": "test", "failures_of": huge}, headers=AUTH)
    assert r.status_code == 422 and r.json()["message"].startswith("failures_of: "), r.text
    r = client.post("/jobs", content=b":\xff", headers={**AUTH, "Content-Type": "application/json"})
    assert r.status_code == 400 and r.json()["message"] == "There was an error parsing the body", r.text
    responses = client.get("/openapi.json").json()["paths"]["/jobs"]["post"]["responses"]
    assert "400" in responses
    r = client.post("/jobs", json={"agent": "random", "split": "test"})
    assert r.status_code == 401 and r.json()["message"].startswith("missing bearer token") and r.headers["WWW-Authenticate"] == "Bearer"


def test_a_simulated_partners_parameters_are_listed_stored_and_leased(client: TestClient) -> None:
    listed = client.get("/partner", headers=AUTH).json()
    assert {p["name"]: p["default"] for p in listed}["not_here_confidence"] == 0.9
    job = submit(client, hf_mode="simulated", partner={"not_here_confidence": 0.5, "check_every": 10})
    assert job["partner"] == {"not_here_confidence": 0.5, "check_every": 10}
    assert client.get(f"/jobs/{job['id']}", headers=AUTH).json()["partner"] == job["partner"]
    assert submit(client)["partner"] == {}
    grant = scheduler_of(client).request_lease("sim-1", ["agent-1"])
    assert grant is not None and grant.job_id == job["id"] and grant.partner == job["partner"]

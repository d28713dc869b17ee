"""The human partner's live view: the sim side publishes it, the api's bridge keeps the newest, REST and the
dashboard show it, and an intervention must name a node of the graph the partner sees."""

from __future__ import annotations

import base64
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

from api.app import create_app
from api.bus_bridge import BusBridge
from api.scheduler import Scheduler
from services import bus
from services import messages as m
from services.agents import Capabilities
from services.nav_types import Observation
from sim_worker.service.live_view import LivePublisher, jpeg_b64
from tests.test_api_support import TOKEN, api_settings, make_scheduler, make_split, metrics

AUTH = {"Authorization": f"Bearer {TOKEN}"}
JPEG = jpeg_b64(np.full((6, 8, 3), 128, np.uint8))


def view(lease_id: str, step: int = 0, nodes: int = 2, confidence: float | None = None) -> bytes:
    return bytes(m.encode(m.LiveView(lease_id=lease_id, step_index=step, landmarks=[[float(i), 0.5 * i, 0.0] for i in range(nodes)],
                                     landmark_current=nodes - 1, view_jpeg=JPEG, goal_jpeg=JPEG, goal_confidence=confidence)))


class QuietBridge(BusBridge):
    """The real bridge's live-view store, without a Zenoh session."""

    def start(self) -> "QuietBridge":
        return self

    def stop(self) -> None:
        pass


def test_bridge_keeps_the_newest_view_and_rejects_bad_ones(caplog: pytest.LogCaptureFixture) -> None:
    bridge = QuietBridge(object(), object())
    bridge.track("l1", "sim-1", "human")
    bridge.track("l2", "sim-2", "human")
    assert bridge.store_live(bus.Keys.live_view("sim-1", "l1"), view("l1", step=0))
    assert bridge.store_live(bus.Keys.live_view("sim-1", "l1"), view("l1", step=4, nodes=3))
    age, got = bridge.live_view("l1")  # type: ignore[misc]
    assert got.step_index == 4 and len(got.landmarks) == 3 and got.landmark_current == 2 and age >= 0
    assert not bridge.store_live(bus.Keys.live_view("sim-2", "l2"), b"FNAV junk")
    assert not bridge.store_live(bus.Keys.live_view("sim-2", "l2"), view("l1"))  # a view for another lease's key
    assert not bridge.store_live(bus.Keys.live_view("sim-2", "l2"), bytes(m.encode(m.Cancel(lease_id="l2"))))
    assert not bridge.store_live(bus.Keys.live_view("sim-1", "l2"), view("l2"))  # from a worker that does not hold it
    assert not bridge.store_live(bus.Keys.live_view("sim-1", "l3"), view("l3"))  # a lease this api did not grant
    assert not bridge.store_live("feudalnav/live/l2", view("l2"))  # the key names no sim worker
    assert bridge.rejected == 6 and bridge.live_view("l2") is None and bridge.live_view("l3") is None
    assert "rejected live view of lease l2 from sim worker sim-1: held by sim-2" in caplog.text
    bridge._forget("l1")  # the lease ended: its view goes with it
    assert bridge.live_view("l1") is None


def test_live_endpoint_dashboard_and_node_check(tmp_path: Path) -> None:
    settings = api_settings(tmp_path)
    make_split(settings.episodes_dir, per_cell=1)
    holder: dict[str, QuietBridge] = {}

    def factory(scheduler: Scheduler, api_settings: Any) -> QuietBridge:
        holder["bridge"] = QuietBridge(scheduler, api_settings)
        return holder["bridge"]

    with TestClient(create_app(settings, make_scheduler(settings), bridge_factory=factory)) as client:
        s: Scheduler = client.app.state.scheduler  # type: ignore[attr-defined]
        job = client.post("/jobs", json={"agent": "random", "split": "test", "hf_mode": "human", "max_episodes": 1}, headers=AUTH).json()
        plain = client.post("/jobs", json={"agent": "random", "split": "test", "max_episodes": 1}, headers=AUTH).json()
        episode = client.get(f"/jobs/{job['id']}/episodes").json()["items"][0]
        other = client.get(f"/jobs/{plain['id']}/episodes").json()["items"][0]
        assert client.get(f"/episodes/{other['id']}/live").status_code == 409
        queued = client.get(f"/episodes/{episode['id']}/live")
        assert queued.status_code == 409 and "not running" in queued.json()["message"]
        assert "live-graph" in client.get(f"/dashboard/episodes/{episode['id']}").text  # the panel waits for the start
        grant = s.request_lease("sim-1", ["agent-1"])
        assert grant is not None and grant.job_id == job["id"]
        assert client.get(f"/episodes/{episode['id']}/live").status_code == 404  # running, no view yet
        holder["bridge"].track(grant.lease_id, "sim-1", "human")  # as the bridge does when it grants a lease over the bus
        assert holder["bridge"].store_live(bus.Keys.live_view("sim-1", grant.lease_id), view(grant.lease_id, step=7, nodes=2, confidence=0.5))
        live = client.get(f"/episodes/{episode['id']}/live").json()
        assert live["step_index"] == 7 and [n["node_id"] for n in live["landmarks"]] == [0, 1] and live["current_node"] == 1
        assert live["goal_confidence"] == 0.5
        img = cv2.imdecode(np.frombuffer(base64.b64decode(live["view_jpeg"]), np.uint8), cv2.IMREAD_COLOR)
        assert img.shape == (6, 8, 3)
        body = {"episode_key": grant.episode_key, "kind": "away"}
        missing = client.post(f"/jobs/{job['id']}/interventions", json={**body, "node_id": 5}, headers=AUTH)
        assert missing.status_code == 422 and "node_id" in missing.json()["message"] and "[0, 1]" in missing.json()["message"]
        assert client.post(f"/jobs/{job['id']}/interventions", json={**body, "node_id": 1}, headers=AUTH).status_code == 201
        assert s.report_result(grant.lease_id, grant.job_id, grant.episode_key, metrics(), [[0, 0, 0]]).stored
        holder["bridge"]._forget(grant.lease_id)
        assert client.get(f"/episodes/{episode['id']}/live").status_code == 409
        assert "live-graph" not in client.get(f"/dashboard/episodes/{episode['id']}").text


class FakeSession:
    def __init__(self) -> None:
        self.puts: list[tuple[str, bytes]] = []

    def put(self, key: str, payload: Any) -> None:
        self.puts.append((key, bytes(payload)))


class GraphAgent:
    capabilities = Capabilities(landmarks=True)

    def __init__(self) -> None:
        self.nodes = {0: (0.0, 0.0)}

    def landmark_view(self) -> tuple[dict[int, tuple[float, float]], int | None]:
        return dict(self.nodes), max(self.nodes)


def test_publisher_sends_views_and_paces_the_episode() -> None:
    rng = np.random.default_rng(0)
    obs = Observation(rng.integers(0, 255, (24, 32, 3), dtype=np.uint8), np.ones((24, 32), np.float32))
    session, agent = FakeSession(), GraphAgent()
    pub = LivePublisher(session, "sim-9", "lease-9", obs, agent, step_s=0.05)
    t0 = time.monotonic()
    for step in range(3):
        pub.on_step(step, obs)
        agent.nodes[step + 1] = (0.25 * (step + 1), 0.0)
    assert time.monotonic() - t0 >= 0.1  # three steps: two waits of at least step_s
    pub.on_step(3, None)  # nothing rendered: nothing to show, still paced
    assert pub.published == 3 and {k for k, _ in session.puts} == {bus.Keys.live_view("sim-9", "lease-9")}
    views = [m.decode(p, m.LiveView) for _, p in session.puts]
    assert [v.step_index for v in views] == [0, 1, 2]
    assert [len(v.landmarks) for v in views] == [1, 2, 3] and views[-1].landmark_current == 2
    img = cv2.imdecode(np.frombuffer(base64.b64decode(views[0].view_jpeg), np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (24, 32, 3)


class ConfidentAgent(GraphAgent):
    capabilities = Capabilities(landmarks=True, goal_confidence=True)
    last_goal_confidence: float | None = 0.93


def test_the_goal_confidence_travels_as_schema_5_only_where_the_api_reads_it() -> None:
    obs = Observation(np.zeros((6, 8, 3), np.uint8), np.ones((6, 8), np.float32))
    session, agent = FakeSession(), ConfidentAgent()
    LivePublisher(session, "s", "l", obs, agent, step_s=0.0, with_confidence=True).on_step(0, obs)
    LivePublisher(session, "s", "l", obs, agent, step_s=0.0).on_step(1, obs)  # an api that does not read it
    agent.last_goal_confidence = float("nan")  # not a number: shown as none
    LivePublisher(session, "s", "l", obs, agent, step_s=0.0, with_confidence=True).on_step(2, obs)
    versions = [int.from_bytes(p[4:6], "little") for _, p in session.puts]
    views = [m.decode(p, m.LiveView) for _, p in session.puts]
    assert versions == [5, 2, 2] and [v.goal_confidence for v in views] == [0.93, None, None]
    # an older peer's version cannot carry it, and the field takes finite numbers only
    downgraded = bytearray(session.puts[0][1])
    downgraded[4:6] = (4).to_bytes(2, "little")
    with pytest.raises(m.MessageError, match="goal_confidence.*need schema version 5"):
        m.decode(bytes(downgraded), m.LiveView)
    with pytest.raises(ValueError):
        m.LiveView(lease_id="l", step_index=0, view_jpeg=JPEG, goal_jpeg=JPEG, goal_confidence=float("inf"))
    assert m.RunOptions.from_options({"live_extras": True}).live_extras is True
    with pytest.raises(m.MessageError, match="live_extras"):
        m.RunOptions(live_extras="yes")  # type: ignore[arg-type]

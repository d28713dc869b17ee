"""The episode page's replay data: first-person frames kept by the sim worker (evenly spaced, bounded memory, JPEG),
the agent's waypoint asked for over the bus (schema 3, compatible with schema-2 peers), landmark nodes placed at
world poses, and the api's storage of both under the per-job byte cap."""

from __future__ import annotations

import base64
import struct
import types
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from agent_worker.serve.worker import AgentServer
from api.bus_bridge import BusBridge
from api.scheduler import JobSpec
from api.scheduler.frames import parse_frames, parse_landmarks
from services import messages as m
from services.agents import Capabilities, RandomAgent
from services.nav_types import Observation
from sim_worker.service.frames import FRAME_WIDTH, FrameKeeper, landmark_nodes
from sim_worker.service.worker import AgentWorkerError, RemoteAgent
from tests.test_api_support import api_settings, make_scheduler, make_split, metrics


def view(i: int, h: int = 120, w: int = 160) -> Observation:
    rgb = np.zeros((h, w, 3), np.uint8)
    rgb[:, : (i * 7) % w] = (i % 256, 90, 200)
    return Observation(rgb=rgb, depth=np.ones((h, w), np.float32))


class Pointing:
    """An agent stand-in with a waypoint that moves with the step."""

    capabilities = Capabilities(waypoint=True)

    def __init__(self) -> None:
        self.last_waypoint: tuple[float, float] | None = None


# ------------------------------------------------------------------------------------------------ the sim side
@pytest.mark.parametrize("steps, keep", [(500, 8), (37, 8), (5, 8), (64, 1), (300, 32)])
def test_frame_keeper_keeps_evenly_spaced_frames_with_bounded_memory(steps: int, keep: int) -> None:
    agent = Pointing()
    keeper = FrameKeeper(keep, agent)
    held = 0
    for i in range(steps):
        agent.last_waypoint = (i / steps, 0.5)
        keeper.after_act(i, view(i, 240, 320))
        held = max(held, len(keeper.frames))
    keeper.after_act(steps, None)  # an agent that ignores images: nothing to keep
    chosen = keeper.chosen()
    assert len(chosen) == min(keep, steps) and held < 2 * keep + 1
    got = [f.step for f in chosen]
    assert got == sorted(set(got)) and got[-1] == steps - 1 and (keep == 1 or got[0] == 0)
    if keep > 2 and steps > 4 * keep:  # evenly spaced: no gap over twice the even one
        assert max(b - a for a, b in zip(got, got[1:])) <= 2 * steps / (keep - 1) + 1
    report = keeper.report()
    assert [r["step"] for r in report] == got
    for r, f in zip(report, chosen):
        img = cv2.imdecode(np.frombuffer(base64.b64decode(r["jpeg"]), np.uint8), cv2.IMREAD_COLOR)
        assert img.shape == (r["h"], r["w"], 3) == (FRAME_WIDTH * 3 // 4, FRAME_WIDTH, 3)
        assert r["waypoint"] == [round(f.step / steps, 4), 0.5]
    size = sum(len(base64.b64decode(r["jpeg"])) for r in report)
    assert size < 6000 * len(report)  # a few kB a frame


def test_frame_keeper_refuses_a_bad_count() -> None:
    for bad in (0, m.MAX_KEEP_FRAMES + 1):
        with pytest.raises(ValueError, match="keep_frames"):
            FrameKeeper(bad, Pointing())


def test_landmark_nodes_sit_at_the_world_pose_of_their_step() -> None:
    trajectory = [[1.0, 2.0, 0.0, -1, 0], [1.25, 2.0, 0.0, 1, 0], [1.25, 2.0, 0.26, 2, 0], [1.5, 2.1, 0.26, 1, 0]]
    graph_caps = Capabilities(landmarks=True)
    remote = types.SimpleNamespace(capabilities=graph_caps, landmark_steps=lambda: {0: 0, 1: 2, 2: 9})
    assert landmark_nodes(remote, trajectory) == [[0, 0, 1.0, 2.0], [1, 2, 1.25, 2.0], [2, 9, 1.5, 2.1]]  # past the end: last
    from agent_worker.feudalnav.landmarks import LandmarkGraph

    graph = LandmarkGraph(px_per_unit=10.0)
    for x in (0.0, 0.05, 5.0):  # steps 0 and 2 make nodes
        graph.observe((x, 0.0))
    in_process = types.SimpleNamespace(capabilities=graph_caps, landmark_steps=lambda: {n.node_id: n.step for n in graph.nodes})
    assert landmark_nodes(in_process, trajectory) == [[0, 0, 1.0, 2.0], [1, 2, 1.25, 2.0]]
    assert landmark_nodes(RandomAgent(), trajectory) is None  # no landmarks capability
    assert landmark_nodes(types.SimpleNamespace(capabilities=graph_caps, landmark_steps=dict), trajectory) is None  # a remote agent without a graph


# ------------------------------------------------------------------------------------------------ the wire
def _version(data: bytes | bytearray) -> int:
    return struct.unpack_from("<4sHI", bytes(data))[1]


def test_messages_use_schema_3_only_for_its_fields() -> None:
    plain = m.StepReply(lease_id="l", step_index=0, action=1)
    assert _version(m.encode(plain)) == 2 and m.decode(m.encode(plain)) == plain
    pointed = m.StepReply(lease_id="l", step_index=0, action=1, waypoint=[0.25, 0.5])
    assert _version(m.encode(pointed)) == 3 and m.decode(m.encode(pointed)) == pointed
    asking = m.StepRequest(op="reset", lease_id="l", step_index=-1, agent_name="random", want_waypoint=True)
    assert _version(m.encode(asking)) == 3 and m.decode(m.encode(asking)) == asking
    report = m.ResultReport(lease_id="l", job_id=1, episode_key="a/1", sim_worker_id="s", metrics={}, trajectory=[],
                            landmarks=[[0, 0, 1.0, 2.0]], frames=[{"step": 0, "w": 1, "h": 1, "jpeg": "x", "waypoint": None}])
    assert _version(m.encode(report)) == 3 and m.decode(m.encode(report)) == report
    old = m.encode(report.model_copy(update={"landmarks": None, "frames": None}))
    assert _version(old) == 2 and b"landmarks" not in bytes(old)  # what a schema-2 api reads
    head = b'{"type":"step_reply","lease_id":"l","step_index":0,"action":1,"waypoint":[0.1,0.2]}'
    with pytest.raises(m.MessageError, match="need schema version 3"):
        m.decode(struct.pack("<4sHI", m.MAGIC, 2, len(head)) + head)
    with pytest.raises(m.MessageError, match="keep_frames"):
        m.RunOptions(keep_frames=m.MAX_KEEP_FRAMES + 1)
    assert m.RunOptions.from_options({"keep_frames": 4, "result_extras": True, "newer": 1}).keep_frames == 4


def test_agent_worker_sends_the_waypoint_only_when_the_reset_asked() -> None:
    class Aiming(RandomAgent):
        capabilities = Capabilities(observes=False, waypoint=True)
        last_waypoint = (0.3, 0.6)

    server = AgentServer(factory=lambda name, options: Aiming())

    def reset(lease: str, want: bool) -> None:
        server.handle([m.encode(m.StepRequest(op="reset", lease_id=lease, step_index=-1, agent_name="random",
                                              observation=view(99), want_waypoint=want))])

    reset("a", True)
    reset("b", False)
    got = [m.decode(r) for r in server.handle([m.encode(m.StepRequest(op="step", lease_id=k, step_index=0, observation=view(0)))
                                               for k in ("a", "b")])]
    assert [g.waypoint for g in got] == [[0.3, 0.6], None]  # type: ignore[attr-defined]


def test_remote_agent_resets_again_without_waypoints_for_a_schema_2_agent_worker() -> None:
    agent = RemoteAgent(None, "aw", "lease", "feudalnav", {}, caller_id="sw")  # type: ignore[arg-type]
    sent: list[m.StepRequest] = []

    def old_worker(req: m.StepRequest) -> m.StepReply:
        sent.append(req)
        if req.want_waypoint:
            raise AgentWorkerError("agent worker aw: malformed step request: unsupported schema version 3")
        return m.StepReply(lease_id="lease", step_index=-1)

    agent._call = old_worker  # type: ignore[method-assign]
    agent.want_waypoint = True
    agent.reset(None, seed=1)
    assert [r.want_waypoint for r in sent] == [True, False] and agent.want_waypoint is False


# ------------------------------------------------------------------------------------------------ the api
def _frame(step: int, jpeg: bytes, waypoint: list[float] | None = None) -> dict[str, Any]:
    return {"step": step, "w": 16, "h": 12, "jpeg": base64.b64encode(jpeg).decode("ascii"), "waypoint": waypoint}


JPEG = cv2.imencode(".jpg", np.full((12, 16, 3), 128, np.uint8))[1].tobytes()


def test_reported_frames_and_landmarks_are_checked() -> None:
    assert parse_landmarks(None, 5) is None
    assert parse_landmarks([[0, 0, 1, 2.5]], 5) == [[0, 0, 1.0, 2.5]]
    for bad, what in (([[0, 9, 0, 0]], r"landmarks\[0\].step"), ([[0, 1, float("nan"), 0]], "finite"), ([[0, 1]], "node_id, step")):
        with pytest.raises(ValueError, match=what):
            parse_landmarks(bad, 5)
    assert [f.step for f in parse_frames([_frame(3, JPEG, [0.5, 0.5])], 5)] == [3]
    for bad, what in (([_frame(0, b"not a jpeg")], "base64 JPEG"), ([_frame(0, JPEG, [1.5, 0])], "waypoint"),
                      ([{"step": 0}], "an object with"), ([_frame(0, JPEG)] * (m.MAX_KEEP_FRAMES + 1), "at most")):
        with pytest.raises(ValueError, match=what):
            parse_frames(bad, 5)


def test_frames_are_stored_up_to_the_job_cap_and_bad_ones_refused(tmp_path: Path) -> None:
    settings = api_settings(tmp_path, frames_max_bytes_per_job=3 * len(JPEG))
    make_split(settings.episodes_dir)
    s = make_scheduler(settings)
    job = s.create_job(JobSpec(agent="random", split="test", keep_frames=2, max_episodes=3))
    grants = [s.request_lease("sim-1", ["agent-1"]) for _ in range(3)]
    assert all(g is not None and g.keep_frames == 2 for g in grants)
    g0, g1, g2 = grants  # type: ignore[misc]
    bad = s.report_result(g0.lease_id, job, g0.episode_key, metrics(), [[0, 0, 0]], frames=[_frame(0, b"xx")])
    assert bad.rejected and "frames[0].jpeg" in (bad.reason or "")
    g0 = s.request_lease("sim-1", ["agent-1"])  # the refused result put the episode back in the queue
    assert g0 is not None
    for g in (g0, g1, g2):  # two frames each: 3 fit under the cap, the other 3 are kept without their image
        assert s.report_result(g.lease_id, job, g.episode_key, metrics(), [[0, 0, 0]], landmarks=[[0, 0, 0.5, 0.5]],
                               frames=[_frame(1, JPEG, [0.1, 0.9]), _frame(0, JPEG)]).stored
    details = [s.episode_detail(e.id) for e in s.list_episodes(job, None, 10, 0).items]
    frames = [f for d in details for f in d.frames]
    assert [f.step for f in details[0].frames] == [0, 1] and details[0].frames[1].waypoint == [0.1, 0.9]
    assert sum(f.jpeg is not None for f in frames) == 3 and sum(f.jpeg is None for f in frames) == 3
    assert all(d.landmarks == [[0, 0, 0.5, 0.5]] and d.keep_frames == 2 for d in details)
    with pytest.raises(Exception, match="keep_frames"):
        s.create_job(JobSpec(agent="random", split="test", keep_frames=-1))


def test_the_lease_tells_the_sim_worker_what_the_api_stores(tmp_path: Path) -> None:
    settings = api_settings(tmp_path)
    make_split(settings.episodes_dir)
    s = make_scheduler(settings)
    s.create_job(JobSpec(agent="random", split="test", keep_frames=5, max_episodes=1))
    s.create_job(JobSpec(agent="random", split="test", max_episodes=1))
    bridge = BusBridge(s, settings, run_options=m.RunOptions(width=64))
    bridge.watcher = types.SimpleNamespace(alive=lambda kind: ["agent-1"])  # type: ignore[assignment]
    first = bridge._lease(m.LeaseRequest(sim_worker_id="sim-1"))
    second = bridge._lease(m.LeaseRequest(sim_worker_id="sim-1"))
    assert first.options == {"width": 64, "result_extras": True, "live_extras": True, "keep_frames": 5}
    assert second.options == {"width": 64, "result_extras": True, "live_extras": True}

"""Message codec: round trips are exact, anything else is rejected with a reason."""

from __future__ import annotations

import json
import re
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services import messages as m
from services.nav_types import Action, Observation


def _obs(h: int = 12, w: int = 16, seed: int = 0) -> Observation:
    rng = np.random.default_rng(seed)
    depth = rng.uniform(0, 10, size=(h, w)).astype(np.float32)
    depth[0, 0] = np.float32(1.0) + np.float32(1e-7)  # a value float16 would not keep
    return Observation(rgb=rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8), depth=depth)


def test_step_request_round_trip_is_bit_exact() -> None:
    obs = _obs()
    req = m.StepRequest(op="step", lease_id="lease-1", step_index=3, observation=obs)
    back = m.decode(m.encode(req), m.StepRequest)
    assert isinstance(back, m.StepRequest)
    assert back.op == "step" and back.lease_id == "lease-1" and back.step_index == 3
    assert back.observation is not None
    assert back.observation.rgb.dtype == np.uint8 and back.observation.depth.dtype == np.float32
    assert np.array_equal(back.observation.rgb, obs.rgb)
    assert back.observation.depth.tobytes() == obs.depth.tobytes()
    back.observation.rgb[0, 0, 0] ^= 1  # the agent gets writable arrays, as in-process


@settings(max_examples=30, deadline=None)
@given(st.integers(1, 40), st.integers(1, 40), st.integers(0, 2**31 - 1))
def test_observation_round_trip_any_shape(h: int, w: int, seed: int) -> None:
    obs = _obs(h, w, seed)
    back = m.decode(m.encode(m.StepRequest(op="reset", lease_id="e", step_index=-1, agent_name="random", seed=seed, observation=obs)))
    assert back.observation.rgb.tobytes() == obs.rgb.tobytes()
    assert back.observation.depth.tobytes() == obs.depth.tobytes()
    assert back.seed == seed and back.agent_name == "random"


@pytest.mark.parametrize(
    "msg",
    [
        m.LeaseRequest(sim_worker_id="s1"),
        m.LeaseReply(lease_id="l", job_id=3, episode_key="a/1", episode={"x": 1}, agent_name="random", agent_worker_id="a1", seed=4),
        m.LeaseReply(retry_after_s=1.0),
        m.ResultReport(lease_id="l", job_id=3, episode_key="a/1", sim_worker_id="s", metrics={"spl": 0.5}, trajectory=[{"x": 1.0}]),
        m.FailureReport(lease_id="l", sim_worker_id="s", reason="agent worker a1 vanished"),
        m.ResultAck(lease_id="l", stored=True, duplicate=True),
        m.Intervention(lease_id="l", intervention_id="i1", node_id=2, kind="away"),
        m.Cancel(lease_id="l"),
        m.LiveView(lease_id="l", step_index=3, landmarks=[[0.0, 0.0, 0.0], [1.0, 1.25, -0.5]], landmark_current=1,
                   view_jpeg="/9j/4AAQ", goal_jpeg="/9j/4AAQ"),
        m.StepReply(lease_id="l", step_index=0, action=int(Action.TURN_LEFT)),
        m.StepReply(lease_id="l", step_index=0, error="boom"),
        m.StepReply(lease_id="l", step_index=3, action=int(Action.STOP), goal_confidence=0.8125),
        m.ResultReport(lease_id="l", job_id=3, episode_key="a/1", sim_worker_id="s", metrics={"reach": 1.0}, trajectory=[],
                       goal_trace={"confidence": [0.5, None], "within": [1, 0]}),
    ],
)
def test_round_trip_every_kind(msg: m.Message) -> None:
    back = m.decode(m.encode(msg), type(msg))
    assert back == msg


def test_step_reply_action() -> None:
    assert m.StepReply(lease_id="e", step_index=1, action=1).to_action() is Action.MOVE_FORWARD
    with pytest.raises(m.MessageError, match="boom"):
        m.StepReply(lease_id="e", step_index=1, error="boom").to_action()


def _raw(header: dict, body: bytes = b"", version: int = m.SCHEMA_VERSION, magic: bytes = m.MAGIC) -> bytes:
    head = json.dumps(header).encode()
    return struct.pack("<4sHI", magic, version, len(head)) + head + body


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b"", "too short"),
        (b"hello world, not a message", "not a feudalnav message"),
        (_raw({"type": "cancel", "lease_id": "l"}, version=99), "unsupported schema version 99"),
        (_raw({"type": "launch_missiles"}), "unknown message kind"),
        (_raw({"lease_id": "l"}), "unknown message kind None"),
        (_raw({"type": "cancel"}), "field lease_id"),
        (_raw({"type": "cancel", "lease_id": "l", "bogus": 1}), "field bogus"),
        (_raw({"type": "step_request", "op": "fly", "lease_id": "e", "step_index": 0}), "field op"),
        (_raw({"type": "step_request", "op": "step", "lease_id": "e", "step_index": 0, "obs": {"h": 2, "w": 2, "rgb": "u1", "depth": "<f4"}}, b"\0" * 5), "body is 5 bytes"),
        (_raw({"type": "step_request", "op": "step", "lease_id": "e", "step_index": 0, "obs": {"h": 2, "w": 2, "rgb": "u1", "depth": "<f2"}}, b"\0" * 20), "unsupported dtypes"),
        (_raw({"type": "cancel", "lease_id": "l"}, b"xx"), "unexpected body"),
        (struct.pack("<4sHI", m.MAGIC, m.SCHEMA_VERSION, 1000) + b"{}", "exceeds the payload"),
        (struct.pack("<4sHI", m.MAGIC, m.SCHEMA_VERSION, 3) + b"{{{", "not JSON"),
    ],
)
def test_rejects_with_reason(payload: bytes, reason: str) -> None:
    with pytest.raises(m.MessageError, match=reason):
        m.decode(payload)


def test_rejects_unexpected_kind() -> None:
    with pytest.raises(m.MessageError, match="unexpected message kind 'cancel'"):
        m.decode(m.encode(m.Cancel(lease_id="l")), m.StepRequest)


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=300))
def test_garbage_never_crashes(data: bytes) -> None:
    try:
        m.decode(data)
    except m.MessageError:
        pass


def test_run_options_round_trip_ignore_unknown_and_name_bad_values() -> None:
    options = m.RunOptions(width=64, height=48, human_step_ms=10.0)
    reply = m.decode(m.encode(m.LeaseReply(lease_id="l", options=options.as_options())), m.LeaseReply)
    assert isinstance(reply, m.LeaseReply) and m.RunOptions.from_options(reply.options) == options
    assert m.RunOptions().as_options() == {}  # unset: the sim worker's own settings
    assert m.RunOptions.from_options({"width": 64, "from_a_newer_api": 1}) == m.RunOptions(width=64)
    partner = m.RunOptions(partner={"not_here_confidence": 0.5, "check_every": 10})
    assert m.RunOptions.from_options(partner.as_options()) == partner
    for bad, text in (({"patience": 3}, "partner.patience: the simulated partner has no parameter"),
                      ({"check_every": 0}, "partner.check_every: expected an integer in [1, 100000]"), ([1], "must be an object")):
        with pytest.raises(m.MessageError, match=re.escape(text)):
            m.RunOptions(partner=bad)  # type: ignore[arg-type]
    with pytest.raises(m.MessageError, match="width"):
        m.RunOptions.from_options({"width": "wide"})
    with pytest.raises(m.MessageError, match="human_step_ms"):
        m.RunOptions(human_step_ms=-1.0)

"""Keyspace, Zenoh configuration and liveliness, on loopback in one process."""

from __future__ import annotations

import json
import socket
import time

import pytest
import zenoh

from services import bus


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_keys() -> None:
    assert bus.Keys.agent_step("a1", "s1.0") == "feudalnav/agent/a1/step/s1.0"
    assert bus.Keys.agent_serve("a1") == "feudalnav/agent/a1/step/*"
    assert bus.Keys.parse_agent_step("feudalnav/agent/a1/step/s1.0") == ("a1", "s1.0")
    for other in ("feudalnav/agent/a1/step/*", "feudalnav/agent/a1/step", "feudalnav/agent/a1/step/s1/x", "feudalnav/api/a1/step/s1"):
        assert bus.Keys.parse_agent_step(other) is None, other
    assert bus.Keys.episode_intervention("s1", "L1") == "feudalnav/episode/s1/L1/intervention"
    assert bus.Keys.episode_cancel("s1", "L1") == "feudalnav/episode/s1/L1/cancel"
    assert bus.Keys.live_view("s1", "L1") == "feudalnav/live/s1/L1"
    assert bus.Keys.parse_live("feudalnav/live/s1/L1") == ("s1", "L1")
    for other in ("feudalnav/live/L1", "feudalnav/live/*/L1", "feudalnav/live/s1/L1/x"):
        assert bus.Keys.parse_live(other) is None, other
    assert bus.Keys.liveliness("sim", "s1") == "feudalnav/liveliness/sim/s1"
    assert bus.Keys.parse_liveliness("feudalnav/liveliness/agent/x") == ("agent", "x")
    assert bus.Keys.parse_liveliness("feudalnav/liveliness/robot/x") is None
    assert bus.Keys.parse_episode("feudalnav/episode/s1/L1/cancel") == ("s1", "L1", "cancel")
    assert bus.Keys.parse_episode("feudalnav/episode/L1/cancel") is None
    for bad in ("", "a/b", "*", "a b", "x$", "q?"):
        for key in (lambda v: bus.Keys.agent_step(v, "s1"), lambda v: bus.Keys.agent_step("a1", v),
                    lambda v: bus.Keys.episode_all(v, "L1"), lambda v: bus.Keys.live_view("s1", v)):
            with pytest.raises(ValueError, match="must be 1-128 characters"):
                key(bad)
    with pytest.raises(ValueError, match="worker kind"):
        bus.Keys.liveliness("robot", "x")
    assert bus.Keys.api_key("lease", "s1.0") == "feudalnav/api/s1.0/lease"
    assert bus.Keys.parse_api("feudalnav/api/s1.0/result") == ("s1.0", "result")
    for other in ("feudalnav/api/*/lease", "feudalnav/api/s1/lease/x", "feudalnav/api/s1/steal", "feudalnav/agent/s1/lease"):
        assert bus.Keys.parse_api(other) is None, other
    with pytest.raises(ValueError, match="api verb"):
        bus.Keys.api_key("steal", "s1")
    with pytest.raises(ValueError, match="sim worker id"):
        bus.Keys.api_key("lease", "*")
    keys = [bus.Keys.api_key(v, "s") for v in bus.Keys.API_VERBS] + [bus.Keys.api_all(v) for v in bus.Keys.API_VERBS]
    for key in (*keys, bus.Keys.agent_step("a", "s"), bus.Keys.agent_serve("a"), bus.Keys.episode_all("s", "l"), bus.Keys.LIVE_ALL):
        zenoh.KeyExpr(key)  # valid key expressions


def test_configs() -> None:
    def get(conf: zenoh.Config, key: str):
        return json.loads(conf.get_json(key))

    r = bus.router_config(["tcp/127.0.0.1:7447"])
    assert get(r, "mode") == "router"
    assert get(r, "listen/endpoints") == ["tcp/127.0.0.1:7447"]
    assert get(r, "scouting/multicast/enabled") is False
    c = bus.client_config(["tcp/10.0.0.2:7447"])
    assert get(c, "mode") == "client" and get(c, "connect/endpoints") == ["tcp/10.0.0.2:7447"]
    assert get(c, "scouting/multicast/enabled") is False
    # the link lease: Zenoh's own unless set, in milliseconds in its config; a setting of every bus process
    assert get(c, "transport/link/tx/lease") == get(zenoh.Config(), "transport/link/tx/lease") == 10000
    assert get(bus.client_config(["tcp/10.0.0.2:7447"], lease_s=2.5), "transport/link/tx/lease") == 2500
    assert get(bus.router_config(["tcp/127.0.0.1:7447"], lease_s=4), "transport/link/tx/lease") == 4000
    assert bus.BusSettings(_env_file=None).zenoh_lease_s == 10.0
    with pytest.raises(ValueError, match="zenoh_lease_s"):
        bus.BusSettings(_env_file=None, zenoh_lease_s=0.2)
    with pytest.raises(ValueError, match="at least one endpoint"):
        bus.client_config([])
    with pytest.raises(ValueError, match="must look like tcp/HOST:PORT"):
        bus.client_config(["localhost:7447"])


def _wait(pred, timeout: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.02)
    return pred()


def test_a_session_opened_without_a_lease_takes_the_environments(monkeypatch: pytest.MonkeyPatch) -> None:
    """A bench's or a user's own session (bus.client_config without lease_s) announces the same lease as the
    service's workers started with FEUDALNAV_ZENOH_LEASE_S; an explicit lease_s still wins; a bad value is refused."""

    def lease(conf: zenoh.Config) -> int:
        return json.loads(conf.get_json("transport/link/tx/lease"))

    monkeypatch.setenv("FEUDALNAV_ZENOH_LEASE_S", "4")
    assert lease(bus.client_config(["tcp/10.0.0.2:7447"])) == lease(bus.router_config(["tcp/127.0.0.1:7447"])) == 4000
    assert lease(bus.client_config(["tcp/10.0.0.2:7447"], lease_s=2.5)) == 2500
    monkeypatch.setenv("FEUDALNAV_ZENOH_LEASE_S", "0.1")
    with pytest.raises(ValueError, match="zenoh_lease_s"):
        bus.client_config(["tcp/10.0.0.2:7447"])
    monkeypatch.delenv("FEUDALNAV_ZENOH_LEASE_S")
    assert lease(bus.client_config(["tcp/10.0.0.2:7447"])) == 10000


def test_liveliness_watcher_sees_workers_come_and_go() -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    events: list[bus.WorkerEvent] = []
    with zenoh.open(bus.router_config([ep])) as router:
        with zenoh.open(bus.client_config([ep])) as early:
            token = bus.declare_worker_token(early, "agent", "early")
            time.sleep(0.2)
            with bus.watching(router, events.append) as watcher:  # history=True: the early token is reported
                assert _wait(lambda: watcher.alive("agent") == ["early"])
                with zenoh.open(bus.client_config([ep])) as late:
                    late_token = bus.declare_worker_token(late, "sim", "late")  # noqa: F841 (a dropped token is undeclared)
                    assert _wait(lambda: watcher.alive("sim") == ["late"])
                assert _wait(lambda: watcher.alive("sim") == [])  # session closed: token gone
                token.undeclare()
                assert _wait(lambda: watcher.alive("agent") == [])
    assert [(e.kind, e.worker_id, e.alive) for e in events] == [
        ("agent", "early", True), ("sim", "late", True), ("sim", "late", False), ("agent", "early", False),
    ]


def test_get_one_and_shared_memory_payloads() -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    with zenoh.open(bus.router_config([ep])) as router, zenoh.open(bus.client_config([ep])) as client:
        callback, inbox = bus.queue_handler()
        q = router.declare_queryable("test/echo", callback)
        import threading

        stop = threading.Event()

        def serve() -> None:
            while not stop.is_set():
                try:
                    query = inbox.get(timeout=0.1)
                except Exception:
                    continue
                with query:
                    data = query.payload.to_bytes()
                    if data == b"fail":
                        query.reply_err("no")
                    else:
                        query.reply("test/echo", data[::-1])

        t = threading.Thread(target=serve, daemon=True)
        t.start()
        try:
            writer = bus.ShmWriter(pool_bytes=8 << 20, threshold=1024)
            big = bytes(range(256)) * 4096
            assert bus.get_one(client, "test/echo", writer.payload(big), 5.0) == big[::-1]
            assert bus.get_one(client, "test/echo", writer.payload(b"abc"), 5.0) == b"cba"
            assert bus.get_one(client, "test/echo", b"fail", 5.0) is None
            assert bus.get_one(client, "test/nobody", b"x", 1.0) is None
        finally:
            stop.set()
            t.join()
            q.undeclare()

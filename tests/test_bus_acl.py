"""Worker ids bound to Zenoh users (services/bus_acl.py; docs/service.md, Security).

On a real router made by bus.router_config with a dictionary and `bind_worker_ids`, credentialed sessions of
three users show that each can do what its own worker does and nothing under another worker's id: ask the api on
its own keys only, ask for steps only on its own step keys and serve steps only on its own agent key, hold only
its own liveliness token, hear only its own leases' cancels and publish nothing on an episode's keys; wildcards
widen nothing. The real-process test runs a job with bound ids through the api.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from services import bus, bus_acl
from services import messages as m
from services.bus_acl import access_control, check_user, own_ids
from services.bus_auth import BusAuth, BusAuthSettings, dictionary_users
from services.cli import main as cli_main
from tests.test_api_support import metrics
from tests.test_service_support import Service, free_port, make_data

USERS = {"sim-a": "pw-a", "sim-b": "pw-b", "agent-a": "pw-c"}


def write_dictionary(path: Path, users: dict[str, str]) -> Path:
    path.write_text("".join(f"{u}:{p}\n" for u, p in users.items()))
    return path


# ------------------------------------------------------------------------------------------- the rules
def test_the_rules_name_each_users_own_keys_and_match_the_keys_the_bus_spells() -> None:
    acl = access_control(["sim-a", "agent-a"], api_user="api")
    assert acl["enabled"] and acl["default_permission"] == "deny"
    rules = {r["id"]: r for r in acl["rules"]}
    assert {p["id"] for p in acl["policies"]} == {"worker:sim-a", "worker:agent-a", "api"}
    assert {s["id"]: s["usernames"] for s in acl["subjects"]} == {"user:sim-a": ["sim-a"], "user:agent-a": ["agent-a"], "api:api": ["api"]}

    def allowed(user: str, message: str, flow: str, key: str) -> bool:
        policy = next(p for p in acl["policies"] if p["subjects"] == [f"user:{user}"])
        return any(message in rules[r]["messages"] and flow in rules[r]["flows"]
                   and any(zenoh.KeyExpr(k).includes(zenoh.KeyExpr(key)) for k in rules[r]["key_exprs"])
                   for r in policy["rules"])

    for verb in bus.Keys.API_VERBS:
        assert allowed("sim-a", "query", "ingress", bus.Keys.api_key(verb, "sim-a"))
        assert allowed("sim-a", "query", "ingress", bus.Keys.api_key(verb, "sim-a.3"))  # its runner processes
        assert not allowed("sim-a", "query", "ingress", bus.Keys.api_key(verb, "agent-a"))
        assert not allowed("sim-a", "query", "ingress", bus.Keys.api_key(verb, "sim-ab"))
    assert allowed("sim-a", "query", "ingress", bus.Keys.agent_step("agent-a", "sim-a"))
    assert allowed("sim-a", "query", "ingress", bus.Keys.agent_step("agent-a", "sim-a.1"))
    assert not allowed("sim-a", "query", "ingress", bus.Keys.agent_step("agent-a", "sim-b"))
    assert not allowed("sim-a", "query", "ingress", bus.Keys.agent_serve("agent-a"))
    assert allowed("agent-a", "declare_queryable", "ingress", bus.Keys.agent_serve("agent-a"))
    assert allowed("agent-a", "query", "egress", bus.Keys.agent_step("agent-a", "sim-a"))
    assert not allowed("sim-a", "declare_queryable", "ingress", bus.Keys.agent_serve("agent-a"))
    assert allowed("agent-a", "liveliness_token", "ingress", bus.Keys.liveliness("agent", "agent-a"))
    assert not allowed("agent-a", "liveliness_token", "ingress", bus.Keys.liveliness("sim", "sim-a"))
    assert allowed("sim-a", "declare_subscriber", "ingress", bus.Keys.episode_all("sim-a.0", "0" * 32))
    assert not allowed("sim-a", "declare_subscriber", "ingress", bus.Keys.episode_all("sim-b", "0" * 32))
    assert not allowed("sim-a", "declare_subscriber", "ingress", "feudalnav/episode/*/*/*")
    assert allowed("sim-a", "put", "egress", bus.Keys.episode_cancel("sim-a", "0" * 32))
    assert allowed("sim-a", "put", "ingress", bus.Keys.live_view("sim-a", "0" * 32))
    assert not allowed("sim-a", "put", "ingress", bus.Keys.live_view("sim-b", "0" * 32))
    assert not allowed("sim-a", "put", "ingress", bus.Keys.episode_cancel("sim-a", "0" * 32))
    assert own_ids("u") == ["u", "u.$*"]
    # bus_acl spells the keys' root and verbs itself (services.bus imports bus_auth, which imports bus_acl)
    assert (bus_acl.ROOT, bus_acl.API_VERBS) == (bus.ROOT, bus.Keys.API_VERBS)


def test_user_names_that_cannot_be_worker_ids_are_refused_naming_them(tmp_path: Path) -> None:
    for bad in ("a.b", "a*", "", "a b"):
        with pytest.raises(ValueError, match="cannot be bound to worker ids"):
            check_user(bad, "test")
    dictionary = write_dictionary(tmp_path / "d", {"sim.1": "x"})
    with pytest.raises(ValueError, match=r"zenoh auth dictionary .*d: user 'sim.1' cannot be bound"):
        BusAuth.from_settings(BusAuthSettings(zenoh_auth_dictionary=dictionary, zenoh_bind_worker_ids=True))
    unbound = BusAuth.from_settings(BusAuthSettings(zenoh_bind_worker_ids=True))  # a worker's settings may carry it
    bus.client_config(["tcp/127.0.0.1:7447"], auth=unbound)
    with pytest.raises(ValueError, match="give zenoh_auth_dictionary"):
        bus.router_config(["tcp/127.0.0.1:0"], auth=unbound)
    from api.bus_bridge import BusBridge

    for settings, what in ((BusAuthSettings(zenoh_bind_worker_ids=True), "give zenoh_auth_dictionary"),
                           (argparse.Namespace(zenoh_bind_worker_ids=True, zenoh_auth_dictionary=tmp_path / "g",
                                               zenoh_connect=["tcp/10.0.0.1:7447"]), "external router")):
        write_dictionary(tmp_path / "g", USERS)
        with pytest.raises(ValueError, match=what):
            BusBridge(object(), settings)
    good = write_dictionary(tmp_path / "g", USERS)
    assert dictionary_users(good) == sorted(USERS)
    auth = BusAuth.from_settings(BusAuthSettings(zenoh_auth_dictionary=good, zenoh_bind_worker_ids=True))
    conf = bus.router_config(["tcp/127.0.0.1:0"], auth=auth)
    inserted = json.loads(conf.get_json("access_control"))
    assert inserted["enabled"] is True and inserted["default_permission"] == "deny"
    assert sorted(p["id"] for p in inserted["policies"]) == sorted(f"worker:{u}" for u in USERS)
    assert json.loads(bus.router_config(["tcp/127.0.0.1:0"], auth=BusAuth(dictionary_file=good)).get_json("access_control/enabled")) is False


def test_the_api_flag_without_a_dictionary_stops_at_start_naming_what_is_missing(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                                                monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("FEUDALNAV_ZENOH_AUTH_DICTIONARY", raising=False)
    monkeypatch.setenv("FEUDALNAV_ZENOH_BIND_WORKER_IDS", "0")  # recorded, so that the flag's export is undone
    assert cli_main(["api", "--data-dir", str(tmp_path), "--zenoh-bind-worker-ids"]) == 2
    assert "feudalnav api: error: --zenoh-bind-worker-ids binds worker ids to the users of a dictionary" in capsys.readouterr().err


def test_zenoh_acl_command_prints_the_rules_for_an_external_router(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    dictionary = write_dictionary(tmp_path / "d", USERS)
    assert cli_main(["zenoh-acl", str(dictionary), "--api-user", "api"]) == 0
    printed = json.loads(capsys.readouterr().out)["access_control"]
    assert printed == access_control(sorted(USERS), api_user="api")
    assert cli_main(["zenoh-acl", str(write_dictionary(tmp_path / "bad", {"a.b": "x"}))]) == 2
    assert "user 'a.b' cannot be bound to worker ids" in capsys.readouterr().err


# ------------------------------------------------------------------------------------ a real router
@pytest.fixture
def router(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[tuple[zenoh.Session, str]]:
    for var in [v for v in os.environ if v.startswith("FEUDALNAV_ZENOH_")]:
        monkeypatch.delenv(var)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    auth = BusAuth(dictionary_file=write_dictionary(tmp_path / "dictionary", USERS), bind_worker_ids=True)
    with zenoh.open(bus.router_config([endpoint], auth=auth, shared_memory=False)) as session:
        yield session, endpoint


def client(endpoint: str, user: str) -> zenoh.Session:
    return zenoh.open(bus.client_config([endpoint], auth=BusAuth(user, USERS[user]), shared_memory=False))


def answers(session: zenoh.Session, key: str, timeout: float = 1.5, payload: bytes | None = None) -> list[bytes]:
    """The payloads of the ok replies to a get (an error reply is an answer too: b"error")."""
    return [r.ok.payload.to_bytes() if r.ok is not None else b"error" for r in session.get(key, payload=payload, timeout=timeout)]


def test_each_user_acts_only_as_its_own_worker_on_a_bound_router(router: tuple[zenoh.Session, str]) -> None:
    api, endpoint = router  # the router's own session stands for the api (the api embeds the router)
    asked: list[str] = []

    def on_api(query: Any) -> None:
        asked.append(str(query.key_expr))
        query.reply(query.key_expr, b"api")

    live: list[str] = []
    tokens: list[str] = []
    queryables = [api.declare_queryable(bus.Keys.api_all(v), on_api) for v in bus.Keys.API_VERBS]
    live_sub = api.declare_subscriber(bus.Keys.LIVE_ALL, lambda s: live.append(str(s.key_expr)))
    token_sub = api.liveliness().declare_subscriber(bus.Keys.LIVELINESS_ALL, lambda s: tokens.append(str(s.key_expr)), history=True)
    sim_a, sim_b, agent_a = (client(endpoint, u) for u in ("sim-a", "sim-b", "agent-a"))
    try:
        time.sleep(0.5)
        # the api: on its own keys (and its runners'), never on another worker's nor through a wildcard
        assert answers(sim_a, bus.Keys.api_key("lease", "sim-a")) == [b"api"]
        assert answers(sim_a, bus.Keys.api_key("result", "sim-a.1")) == [b"api"]
        assert answers(sim_a, bus.Keys.api_key("lease", "sim-b")) == []
        assert answers(sim_a, bus.Keys.api_key("failure", "sim-b.0")) == []
        assert answers(sim_a, bus.Keys.api_all("lease")) == []
        assert asked == [bus.Keys.api_key("lease", "sim-a"), bus.Keys.api_key("result", "sim-a.1")]

        # steps: only agent-a serves agent-a's key; a pose on it, or on every agent's, is never asked; a sim worker
        # asks on its own step key only, never on another's or through a wildcard
        served: list[str] = []
        posed: list[str] = []
        real = agent_a.declare_queryable(bus.Keys.agent_serve("agent-a"), lambda q: (served.append(str(q.key_expr)), q.reply(q.key_expr, b"real")))
        fakes = [sim_b.declare_queryable(k, lambda q: (posed.append(str(q.key_expr)), q.reply(q.key_expr, b"fake")))
                 for k in (bus.Keys.agent_serve("agent-a"), "feudalnav/agent/*/step/*", "feudalnav/agent/**")]
        time.sleep(0.5)
        assert answers(sim_a, bus.Keys.agent_step("agent-a", "sim-a")) == [b"real"]
        assert answers(sim_a, bus.Keys.agent_step("agent-a", "sim-a.2")) == [b"real"]
        assert answers(sim_a, bus.Keys.agent_step("agent-a", "sim-b")) == []
        assert answers(sim_a, bus.Keys.agent_serve("agent-a")) == []
        assert served == [bus.Keys.agent_step("agent-a", "sim-a"), bus.Keys.agent_step("agent-a", "sim-a.2")] and posed == []

        # liveliness: only one's own token is seen
        own = agent_a.liveliness().declare_token(bus.Keys.liveliness("agent", "agent-a"))
        forged = [sim_b.liveliness().declare_token(bus.Keys.liveliness("agent", w)) for w in ("agent-a", "agent-b")]
        mine = sim_b.liveliness().declare_token(bus.Keys.liveliness("sim", "sim-b"))
        time.sleep(0.5)
        assert sorted(tokens) == [bus.Keys.liveliness("agent", "agent-a"), bus.Keys.liveliness("sim", "sim-b")]

        # an episode's keys: the api's cancel reaches the worker that holds the lease, and no other (not through a
        # wildcard either); a worker's own puts there go nowhere; live views reach the api from their own keys only
        heard: list[bytes] = []
        overheard: list[str] = []
        lease = "c" * 32
        sub = sim_a.declare_subscriber(bus.Keys.episode_all("sim-a", lease), lambda s: heard.append(s.payload.to_bytes()))
        spies = [agent_a.declare_subscriber(k, lambda s: overheard.append(f"{s.key_expr}: {s.payload.to_string()}"))
                 for k in (bus.Keys.episode_all("sim-a", lease), "feudalnav/episode/**", "feudalnav/**")]
        time.sleep(0.3)
        api.put(bus.Keys.episode_cancel("sim-a", lease), b"from the api")
        sim_b.put(bus.Keys.episode_cancel("sim-a", lease), b"from sim-b")
        sim_b.put(bus.Keys.episode_intervention("sim-a", lease), b"from sim-b")
        sim_a.put(bus.Keys.live_view("sim-a", lease), b"view")
        sim_b.put(bus.Keys.live_view("sim-a", lease), b"posed view")
        time.sleep(0.5)
        assert heard == [b"from the api"] and live == [bus.Keys.live_view("sim-a", lease)] and overheard == []
        sub.undeclare()
        for spy in spies:
            spy.undeclare()
        for d in (real, *fakes, own, *forged, mine):
            d.undeclare()
    finally:
        for s in (sim_a, sim_b, agent_a):
            s.close()
        for d in (*queryables, live_sub, token_sub):
            d.undeclare()


# --------------------------------------------------------------------------------------- real processes
def test_a_job_runs_with_bound_ids_and_another_user_cannot_lease_or_report_for_a_worker(tmp_path: Path,
                                                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    for var in [v for v in os.environ if v.startswith("FEUDALNAV_ZENOH_")]:
        monkeypatch.delenv(var)
    data_dir, logs = tmp_path / "data", tmp_path / "logs"
    logs.mkdir()
    make_data(data_dir, houses=1, per_cell=1)
    users = {"sim-0": "s3cret-sim", "agent-0": "s3cret-agent", "mallory": "s3cret-m"}
    dictionary = write_dictionary(tmp_path / "dictionary", users)
    creds = {u: write_dictionary(tmp_path / f"{u}.cred", {u: p}) for u, p in users.items()}
    service = Service(data_dir, logs)
    try:
        service.start_api(60.0, "--zenoh-auth-dictionary", str(dictionary), "--zenoh-bind-worker-ids", "--max-steps", "40")
        service.start_agent("agent-0", "--zenoh-credentials", str(creds["agent-0"]))
        service.start_sim("sim-0", 1, "--zenoh-credentials", str(creds["sim-0"]), "--processes", "2")  # sim-0.0, sim-0.1
        job = service.submit(agent="random", seed=5, max_episodes=3)
        done = service.wait_job(job["id"], timeout=180)
        assert done["state"] == "done" and done["counts"].get("done") == 3, service.logs()
        service.procs.pop("sim-0").stop()

        job2 = service.submit(agent="random", seed=6, max_episodes=2)
        with zenoh.open(bus.client_config([service.endpoint], auth=BusAuth("mallory", users["mallory"]))) as s:
            as_sim = m.encode(m.LeaseRequest(sim_worker_id="sim-0"))
            assert answers(s, bus.Keys.api_key("lease", "sim-0"), 3.0) == []  # the router drops it: no answer
            assert answers(s, bus.Keys.api_key("lease", "sim-0.0"), 3.0) == []
            replies = list(s.get(bus.Keys.api_key("lease", "mallory"), payload=as_sim, timeout=10.0))  # named on its own key
            assert len(replies) == 1 and replies[0].err is not None and "came on the key of 'mallory'" in replies[0].err.payload.to_string()
            # under its own id it is a worker like any other: it gets a lease, and only its own
            own = m.decode(bus.get_one(s, bus.Keys.api_key("lease", "mallory"), m.encode(m.LeaseRequest(sim_worker_id="mallory")), 10.0)
                           or b"", m.LeaseReply)
            assert own.job_id == job2["id"] and own.lease_id
            # a result for it under sim-0's id, on sim-0's key: dropped by the router before the api sees it
            forged = m.ResultReport(lease_id=own.lease_id, job_id=job2["id"], episode_key=own.episode_key or "",
                                    sim_worker_id="sim-0", metrics=metrics(), trajectory=[])
            assert answers(s, bus.Keys.api_key("result", "sim-0"), 3.0, m.encode(forged)) == []
        with service.client() as c:
            assert c.get(f"/jobs/{job2['id']}/results").json()["episodes"] == 0
    finally:
        service.stop()

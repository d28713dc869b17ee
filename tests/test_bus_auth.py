"""Zenoh user/password authentication on the bus (services/bus_auth.py; docs/service.md, Security).

The real-process test runs the api with an authenticating embedded router and credentialed workers through a
random-agent job, then shows that a session without the credentials (or with a wrong password) cannot even
connect, so that nothing it tries is stored or leased, while a credentialed session on the same router is
answered.
"""

from __future__ import annotations

import argparse
import os
import stat
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest
import zenoh

from services import bus
from services import messages as m
from services.bus_auth import BusAuth, BusAuthSettings, ensure_credentials, is_loopback, open_listen_warning, read_credentials
from services.cli import main as cli_main
from tests.test_api_support import metrics
from tests.test_service_support import Service, free_port, make_data


# ------------------------------------------------------------------------------------------- settings
def test_credentials_file_is_created_0600_once_and_read_back(tmp_path: Path) -> None:
    path = ensure_credentials(tmp_path / "sub" / "zenoh_credentials")
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    user, password = read_credentials(path)
    assert user == "feudalnav" and len(password) >= 32
    assert ensure_credentials(path) == path and read_credentials(path) == (user, password)  # kept, not regenerated
    auth = BusAuth.from_settings(BusAuthSettings(zenoh_credentials_file=path, zenoh_auth_dictionary=path))
    assert (auth.user, auth.password, auth.dictionary_file) == (user, password, path)
    assert password not in repr(auth)


def test_bad_credentials_settings_get_errors_naming_what_is_wrong(tmp_path: Path) -> None:
    missing = tmp_path / "nope"
    with pytest.raises(FileNotFoundError, match="zenoh credentials file .*nope does not exist"):
        BusAuth.from_settings(BusAuthSettings(zenoh_credentials_file=missing))
    with pytest.raises(FileNotFoundError, match="zenoh auth dictionary .*nope does not exist"):
        BusAuth.from_settings(BusAuthSettings(zenoh_auth_dictionary=missing))
    bad = tmp_path / "bad"
    bad.write_text("just-a-user\n")
    with pytest.raises(ValueError, match="first line must be user:password"):
        BusAuth.from_settings(BusAuthSettings(zenoh_credentials_file=bad))
    with pytest.raises(ValueError, match="line 1 must be user:password"):
        BusAuth.from_settings(BusAuthSettings(zenoh_auth_dictionary=bad))
    (tmp_path / "empty").write_text("\n")
    with pytest.raises(ValueError, match="is empty"):
        BusAuth.from_settings(BusAuthSettings(zenoh_credentials_file=tmp_path / "empty"))
    with pytest.raises(ValueError, match="zenoh_user and zenoh_password go together"):
        BusAuth.from_settings(BusAuthSettings(zenoh_user="alice"))


def test_cli_flags_check_the_files_and_reach_the_settings(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    for var in ("FEUDALNAV_ZENOH_CREDENTIALS_FILE", "FEUDALNAV_ZENOH_AUTH_DICTIONARY"):
        monkeypatch.setenv(var, "x")  # recorded, so that what export_cli_arguments sets below is undone after the test
        monkeypatch.delenv(var)
    for command in ("sim-worker", "agent-worker", "api"):
        assert cli_main([command, "--zenoh-credentials", str(tmp_path / "missing")]) == 2
        assert f"feudalnav {command}: error: zenoh credentials file {tmp_path / 'missing'} does not exist" in capsys.readouterr().err
    assert cli_main(["api", "--no-bus", "--zenoh-auth-dictionary", str(tmp_path / "missing")]) == 2
    assert "zenoh auth dictionary" in capsys.readouterr().err
    from services.bus_auth import export_cli_arguments

    creds = ensure_credentials(tmp_path / "c")
    export_cli_arguments(argparse.Namespace(zenoh_credentials=creds, zenoh_auth_dictionary=creds))
    auth = BusAuth.from_environment()
    assert (auth.user, auth.password) == read_credentials(creds) and auth.dictionary_file == creds.resolve()
    # the link lease: every bus command takes it, checks its range before connecting, and its settings read it
    monkeypatch.setenv("FEUDALNAV_ZENOH_LEASE_S", "10")
    for command in ("sim-worker", "agent-worker", "api"):
        assert cli_main([command, "--zenoh-lease", "0.1"]) == 2
        assert f"feudalnav {command}: error: --zenoh-lease must be between 1 and 3600 seconds, got 0.1" in capsys.readouterr().err
    export_cli_arguments(argparse.Namespace(zenoh_lease=3.5))
    assert bus.BusSettings(_env_file=None).zenoh_lease_s == 3.5


def test_up_with_bus_auth_hands_the_dictionary_to_the_api_and_the_credentials_to_the_workers(tmp_path: Path) -> None:
    from services.service_cli import up_commands

    args = argparse.Namespace(zenoh_port=7447, width=None, height=None, human_step_ms=None, host="127.0.0.1", port=8000,
                              agent_workers=1, sim_workers=1, sim_processes="1", concurrency=1, agent_torch_threads=1)
    api, workers = up_commands(args, tmp_path)
    assert not any("--zenoh" in a for a in api + [a for _, w in workers for a in w])  # no set-up asked: none
    args.bus_auth = True
    api, workers = up_commands(args, tmp_path)
    creds = str(tmp_path / "zenoh_credentials")
    assert api[api.index("--zenoh-auth-dictionary") + 1] == creds
    for _, argv in workers:
        assert argv[argv.index("--zenoh-credentials") + 1] == creds


def test_listening_beyond_loopback_without_authentication_warns(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert is_loopback("tcp/127.0.0.1:7447") and is_loopback("tcp/[::1]:7447") and is_loopback("tcp/localhost:7447")
    assert not is_loopback("tcp/0.0.0.0:7447") and not is_loopback("tcp/10.0.0.2:7447") and not is_loopback("tcp/api-host:7447")
    assert open_listen_warning(["tcp/127.0.0.1:7447"], BusAuth()) is None
    assert open_listen_warning(["tcp/0.0.0.0:7447"], BusAuth(dictionary_file=ensure_credentials(tmp_path / "d"))) is None
    assert "tcp/0.0.0.0:7447 without authentication" in (open_listen_warning(["tcp/0.0.0.0:7447"], BusAuth()) or "")

    from api.bus_bridge import BusBridge

    bridge = BusBridge(object(), argparse.Namespace(zenoh_listen=[f"tcp/0.0.0.0:{free_port()}"], zenoh_connect=[]))
    bridge.start()
    try:
        assert "WARNING: the Zenoh router listens on tcp/0.0.0.0" in capsys.readouterr().err
    finally:
        bridge.stop()


# --------------------------------------------------------------------------------------- real processes
def _attacker_config(endpoint: str, auth: BusAuth) -> zenoh.Config:
    """A client that gives up after 3 s instead of retrying forever (the workers' setting), to see it refused."""
    conf = bus.client_config([endpoint], auth=auth)
    conf.insert_json5("connect/timeout_ms", "3000")
    conf.insert_json5("connect/exit_on_failure", "true")
    return conf


def _open_all(cases: list[tuple[str, zenoh.Config]]) -> dict[str, str]:
    """Open every session at once (each waits out its connect timeout when refused): {what: "connected" or the
    error}. At once, since a refused session waits its whole timeout and the cases do not depend on one another."""
    def attempt(conf: zenoh.Config) -> str:
        try:
            with zenoh.open(conf):
                return "connected"
        except zenoh.ZError as e:
            return str(e)

    with ThreadPoolExecutor(len(cases)) as pool:
        return dict(zip([what for what, _ in cases], pool.map(attempt, [conf for _, conf in cases])))


def _stored(service: Service, job_id: int) -> list[tuple[str, str]]:
    return sorted((e["episode_key"], e["state"]) for e in service.episodes(job_id))


@pytest.mark.slow
def test_without_the_credentials_a_session_cannot_connect_lease_or_report(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    for var in [v for v in os.environ if v.startswith("FEUDALNAV_ZENOH_")]:
        monkeypatch.delenv(var)  # the attacker's sessions below must have no credentials from the environment
    data_dir, logs = tmp_path / "data", tmp_path / "logs"
    logs.mkdir()
    make_data(data_dir, houses=1, per_cell=1)
    creds = ensure_credentials(tmp_path / "zenoh_credentials")
    user, password = read_credentials(creds)
    service = Service(data_dir, logs)
    try:
        service.start_api(60.0, "--zenoh-auth-dictionary", str(creds), "--max-steps", "40")
        service.start_agent("agent-0", "--zenoh-credentials", str(creds))
        service.start_sim("sim-0", 2, "--zenoh-credentials", str(creds))
        job = service.submit(agent="random", seed=5, max_episodes=3)
        done = service.wait_job(job["id"], timeout=180)
        assert done["state"] == "done" and done["counts"].get("done") == 3, service.logs()
        assert "without authentication" not in service.procs["api"].log()  # loopback: no warning
        service.procs.pop("sim-0").stop()  # no credentialed worker takes the next job's leases

        job2 = service.submit(agent="random", seed=6, max_episodes=2)
        before = (_stored(service, job["id"]), _stored(service, job2["id"]))
        assert all(state == "queued" for _, state in before[1])
        forged = m.ResultReport(lease_id="f" * 32, job_id=job2["id"], episode_key=before[1][0][0], sim_worker_id="intruder",
                                metrics=metrics(), trajectory=[])  # complete: refused for its lease, not its metrics
        outcomes = _open_all([(what, _attacker_config(service.endpoint, auth)) for auth, what in (
            (BusAuth(), "no credentials"), (BusAuth(user, "wrong-password"), "a wrong password"),
            (BusAuth("intruder", password), "an unknown user"))])
        assert all("Unable to connect" in outcome for outcome in outcomes.values()), outcomes
        time.sleep(1.0)
        assert (_stored(service, job["id"]), _stored(service, job2["id"])) == before  # nothing leased, nothing stored
        with service.client() as c:
            assert c.get(f"/jobs/{job2['id']}/results").json()["episodes"] == 0
        assert "intruder" not in service.procs["api"].log()

        # the same requests from a credentialed session do reach the api: it is the handshake that kept them out
        with zenoh.open(_attacker_config(service.endpoint, BusAuth(user, password))) as s:
            ack = m.decode(bus.get_one(s, bus.Keys.api_key("result", "intruder"), m.encode(forged), 10.0) or b"", m.ResultAck)
            # answered, so it reached the api, which refuses a complete result for a lease it never granted
            assert ack.rejected and not ack.stored and "not granted" in ack.message, ack
            reply = m.decode(bus.get_one(s, bus.Keys.api_key("lease", "intruder"), m.encode(m.LeaseRequest(sim_worker_id="intruder")),
                                         10.0) or b"", m.LeaseReply)
            assert reply.job_id == job2["id"] and reply.lease_id
            # a second credentialed worker cannot report for the lease the first one holds (issue 11)
            foreign = forged.model_copy(update={"lease_id": reply.lease_id, "episode_key": reply.episode_key,
                                                "sim_worker_id": "intruder-2"})
            ack = m.decode(bus.get_one(s, bus.Keys.api_key("result", "intruder-2"), m.encode(foreign), 10.0) or b"", m.ResultAck)
            assert ack.rejected and not ack.stored and "intruder-2" in ack.message, ack
            # nor on the holder's key while naming itself, nor name the holder on its own key
            for key, named in (("intruder", "intruder-2"), ("intruder-2", "intruder")):
                replies = list(s.get(bus.Keys.api_key("result", key), payload=m.encode(foreign.model_copy(update={"sim_worker_id": named})),
                                     timeout=10.0))
                assert len(replies) == 1 and replies[0].err is not None and f"came on the key of {key!r}" in replies[0].err.payload.to_string()
        with service.client() as c:
            assert c.get(f"/jobs/{job2['id']}/results").json()["episodes"] == 0
        assert [state for _, state in _stored(service, job2["id"])].count("leased") == 1
    finally:
        service.stop()


# ------------------------------------------------------------------------------------------------ TLS
def _throwaway_ca_and_cert(d: Path) -> tuple[Path, Path, Path]:
    """A CA and a certificate it signed for localhost / 127.0.0.1 (openssl CLI), valid for a day."""
    import shutil
    import subprocess

    if shutil.which("openssl") is None:
        pytest.skip("the openssl command is needed to make a throwaway CA")
    d.mkdir(parents=True, exist_ok=True)

    def run(*args: str) -> None:
        subprocess.run(["openssl", *args], check=True, capture_output=True, cwd=d)

    run("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out", "ca.pem", "-days", "1", "-subj", "/CN=feudalnav-test-ca")
    run("req", "-newkey", "rsa:2048", "-nodes", "-keyout", "key.pem", "-out", "router.csr", "-subj", "/CN=localhost")
    (d / "san.cnf").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n")
    run("x509", "-req", "-in", "router.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial", "-out", "cert.pem", "-days", "1",
        "-extfile", "san.cnf")
    return d / "ca.pem", d / "cert.pem", d / "key.pem"


def test_bad_tls_settings_get_errors_naming_what_is_wrong(tmp_path: Path) -> None:
    ca, cert, key = _throwaway_ca_and_cert(tmp_path / "pki")
    with pytest.raises(FileNotFoundError, match="zenoh_tls_ca .*nope does not exist"):
        BusAuth.from_settings(BusAuthSettings(zenoh_tls_ca=tmp_path / "nope"))
    (tmp_path / "junk.pem").write_text("not a certificate\n")
    with pytest.raises(ValueError, match="zenoh_tls_cert .*junk.pem is not a PEM file"):
        BusAuth.from_settings(BusAuthSettings(zenoh_tls_cert=tmp_path / "junk.pem", zenoh_tls_key=key))
    with pytest.raises(ValueError, match="zenoh_tls_cert and zenoh_tls_key go together"):
        BusAuth.from_settings(BusAuthSettings(zenoh_tls_cert=cert))
    with pytest.raises(ValueError, match="a tls/ listen endpoint needs a certificate and key"):
        bus.router_config(["tls/localhost:7447"], auth=BusAuth())
    auth = BusAuth.from_settings(BusAuthSettings(zenoh_tls_ca=ca, zenoh_tls_cert=cert, zenoh_tls_key=key))
    assert (auth.tls_ca, auth.tls_cert, auth.tls_key) == (ca, cert, key)


class TlsService(Service):
    @property
    def endpoint(self) -> str:
        return f"tls/localhost:{self.zenoh_port}"


@pytest.mark.slow
def test_tls_bus_with_credentials_runs_a_job_and_refuses_sessions_without_the_ca(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    for var in [v for v in os.environ if v.startswith("FEUDALNAV_ZENOH_")]:
        monkeypatch.delenv(var)
    ca, cert, key = _throwaway_ca_and_cert(tmp_path / "pki")
    data_dir, logs = tmp_path / "data", tmp_path / "logs"
    logs.mkdir()
    make_data(data_dir, houses=1, per_cell=1)
    creds = ensure_credentials(tmp_path / "zenoh_credentials")
    user, password = read_credentials(creds)
    client_flags = ("--zenoh-credentials", str(creds), "--zenoh-tls-ca", str(ca))
    service = TlsService(data_dir, logs)
    try:
        service.start_api(60.0, "--zenoh-auth-dictionary", str(creds), "--zenoh-tls-cert", str(cert), "--zenoh-tls-key", str(key),
                          "--max-steps", "40")
        service.start_agent("agent-0", *client_flags)
        service.start_sim("sim-0", 2, *client_flags)
        job = service.submit(agent="random", seed=7, max_episodes=2)
        done = service.wait_job(job["id"], timeout=180)
        assert done["state"] == "done" and done["counts"].get("done") == 2, service.logs()
        tcp = f"tcp/localhost:{service.zenoh_port}"
        outcomes = _open_all([(what, _attacker_config(endpoint, auth)) for endpoint, auth, what in (
            (service.endpoint, BusAuth(user, password), "the credentials but not the CA"),
            (service.endpoint, BusAuth(tls_ca=ca), "the CA but no credentials"),
            (tcp, BusAuth(user, password), "plain TCP to the TLS port"))])
        assert all("Unable to connect" in outcome for outcome in outcomes.values()), outcomes
        with zenoh.open(_attacker_config(service.endpoint, BusAuth(user, password, tls_ca=ca))) as s:  # both: answered
            reply = m.decode(bus.get_one(s, bus.Keys.api_key("lease", "probe"), m.encode(m.LeaseRequest(sim_worker_id="probe")), 10.0) or b"",
                             m.LeaseReply)
            assert reply.lease_id is None  # connected and answered: no work left
    finally:
        service.stop()

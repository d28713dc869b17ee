"""The tests' zygote (tests/zygote.py) starts a process that behaves as `python -m services.cli ARGS` would: its
exit status, its output in its log, its environment and session, signals and their return codes, and it refuses
what it cannot start alike (an environment the interpreter reads at its start)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import httpx
import pytest

from tests import zygote
from tests.test_service_support import Service, clean_env, make_data, tls

pytestmark = pytest.mark.skipif(not zygote.enabled(), reason="FEUDALNAV_TEST_ZYGOTE=0")


def test_exit_status_and_output_are_the_commands(tmp_path: Path) -> None:
    z = zygote.shared(clean_env())
    env = {**clean_env(), **zygote.ZYGOTE_START}
    ok = z.spawn(["--help"], env, tmp_path / "help.log")
    bad = z.spawn(["no-such-command"], env, tmp_path / "bad.log")
    assert ok.wait(timeout=60) == 0 and bad.wait(timeout=60) == 2
    assert "usage: feudalnav" in (tmp_path / "help.log").read_text()
    assert "invalid choice: 'no-such-command'" in (tmp_path / "bad.log").read_text()
    assert ok.pid != bad.pid and ok.poll() == 0


def test_a_forked_api_serves_in_its_own_session_and_ends_as_a_plain_one(tmp_path: Path) -> None:
    make_data(tmp_path / "data", houses=1, per_cell=1)
    svc = Service(data_dir=tmp_path / "data", log_dir=tmp_path)
    try:
        api = svc.start_api()
        assert isinstance(api.proc, zygote.ZygoteChild)
        pid = api.proc.pid
        assert os.getsid(pid) == pid  # a session of its own, as start_new_session gives
        with svc.client() as c:  # the request's environment reached it: it knows the tests' token
            assert c.post("/jobs", json={"agent": "random", "split": "svc", "max_episodes": 1}).status_code in (200, 201)
        assert httpx.post(f"{svc.url}/jobs", json={"agent": "random", "split": "svc"}, timeout=10, verify=tls()).status_code == 401
        with pytest.raises(subprocess.TimeoutExpired):
            api.proc.wait(timeout=0.2)
        api.signal(signal.SIGKILL)
        assert api.proc.wait(timeout=30) == -signal.SIGKILL
        api.signal(signal.SIGTERM)  # ended and reaped: nothing is sent to a pid that may be another's by now
        codes = {}
        for how in ("forked", "plain"):
            os.environ["FEUDALNAV_TEST_ZYGOTE"] = "1" if how == "forked" else "0"
            try:
                again = svc.start_api()
            finally:
                os.environ.pop("FEUDALNAV_TEST_ZYGOTE")
            assert isinstance(again.proc, zygote.ZygoteChild) == (how == "forked")
            since = len(again.log())
            again.signal(signal.SIGTERM)
            codes[how] = again.proc.wait(timeout=30)
            assert "Finished server process" in again.log(since), how  # uvicorn's own shutdown ran
        assert codes["forked"] == codes["plain"], codes  # (uvicorn re-raises the signal it stopped on: -15)
    finally:
        svc.stop()


def test_what_the_interpreter_reads_at_start_is_not_forked() -> None:
    base = clean_env()
    env = {**base, **zygote.ZYGOTE_START}
    assert zygote.serves(env, base)
    assert zygote.serves({**env, "FEUDALNAV_LEASE_TIMEOUT_S": "3"}, base)  # read by the command: forked
    assert not zygote.serves({**env, "PYTHONPATH": "/elsewhere"}, base)
    assert not zygote.serves({**env, "OMP_NUM_THREADS": "2"}, base)


def test_a_request_with_another_start_environment_runs_as_a_plain_process(tmp_path: Path) -> None:
    from tests.test_service_support import Proc

    p = Proc("plain", [sys.executable, "-m", "services.cli", "--help"], tmp_path / "plain.log")
    p.start({**clean_env(), **zygote.ZYGOTE_START, "PYTHONPATH": str(tmp_path)})
    assert isinstance(p.proc, subprocess.Popen)
    assert p.proc.wait(timeout=60) == 0 and "usage: feudalnav" in p.log()

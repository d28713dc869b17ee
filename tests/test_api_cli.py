"""`feudalnav api` as a real process on loopback: migrates its database, serves, refuses without the token."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx

from services.signals import parent_death_preexec
from tests.test_api_support import make_split
from tests.test_service_support import clean_env, tls


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_api_command_serves_and_stops(tmp_path: Path) -> None:
    make_split(tmp_path / "episodes", per_cell=1, cells=[("straight", "easy")])
    port = _free_port()
    env = clean_env()
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.cli", "api", "--no-bus", "--port", str(port), "--data-dir", str(tmp_path)],
        env=env,
        cwd=tmp_path,  # nothing may depend on the current directory
        preexec_fn=parent_death_preexec(),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 30
        while True:
            try:
                if httpx.get(f"{base}/health", timeout=1, verify=tls()).json()["database"] == "ok":
                    break
            except httpx.TransportError:
                pass
            assert proc.poll() is None, proc.stdout.read() if proc.stdout else ""
            assert time.monotonic() < deadline, "api did not come up"
            time.sleep(0.2)
        token_file = tmp_path / "api_token"
        assert (token_file.stat().st_mode & 0o777) == 0o600
        body = {"agent": "random", "split": "test"}
        assert httpx.post(f"{base}/jobs", json=body, timeout=5, verify=tls()).status_code == 401
        ok = httpx.post(f"{base}/jobs", json=body, headers={"Authorization": f"Bearer {token_file.read_text().strip()}"}, timeout=5, verify=tls())
        assert ok.status_code == 201 and ok.json()["total"] == 1
        assert (tmp_path / "feudalnav.sqlite").is_file()
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            out, _ = proc.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, _ = proc.communicate()
    assert proc.returncode == 0, out
    assert str(tmp_path / "api_token") in out

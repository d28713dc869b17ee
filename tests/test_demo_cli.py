"""`feudalnav demo` (the README's main job): refuses busy ports before building anything; runs the oracle, then FeudalNav."""

import signal
import socket

from services.cli import main


def test_demo_refuses_a_busy_port_naming_the_flag(tmp_path, capsys):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        code = main(["demo", "--data-dir", str(tmp_path), "--port", str(port)])
    assert code == 2
    err = capsys.readouterr().err
    assert f"--port {port} is in use" in err
    assert not (tmp_path / "houses").exists()  # nothing was built


class _FakeUp:
    pid = 0

    def __init__(self, *args, **kwargs):
        self.signals = []

    def poll(self):
        return None if not self.signals else 0

    def send_signal(self, signum):
        self.signals.append(signum)

    def wait(self, timeout=None):
        return 0


def _submitted_agents(monkeypatch, argv):
    import subprocess

    import services.demo_cli as demo

    runs = []

    def fake_run(cmd, *args, **kwargs):
        runs.append(cmd)
        return subprocess.CompletedProcess(cmd, 0)

    ups = []
    monkeypatch.setattr(demo.subprocess, "run", fake_run)
    monkeypatch.setattr(demo.subprocess, "Popen", lambda *a, **k: ups.append(_FakeUp()) or ups[-1])
    monkeypatch.setattr(demo, "wait_healthy", lambda *a, **k: True)
    monkeypatch.setattr(demo, "_port_free", lambda port: True)
    assert main(["demo", *argv]) == 0
    assert [u.signals for u in ups] == [[signal.SIGTERM]]  # `up` alone is asked to stop (SIGTERM), not its whole group
    assert runs[0][3] == "episodes"
    return [cmd[cmd.index("--agent") + 1] for cmd in runs if cmd[3] == "submit"]


def test_demo_runs_the_oracle_then_feudalnav_on_the_same_service(tmp_path, monkeypatch):
    assert _submitted_agents(monkeypatch, ["--data-dir", str(tmp_path)]) == ["oracle", "feudalnav"]
    assert _submitted_agents(monkeypatch, ["--data-dir", str(tmp_path), "--no-feudalnav"]) == ["oracle"]
    assert _submitted_agents(monkeypatch, ["--data-dir", str(tmp_path), "--agent", "feudalnav"]) == ["feudalnav"]

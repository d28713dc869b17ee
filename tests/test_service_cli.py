"""`feudalnav up` starts the whole tree, `feudalnav submit --wait` prints Table 1, SIGTERM stops everything."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from services.cli import build_parser
from services.service_cli import UP_CONCURRENCY, job_body, parse_variant, table_text, up_commands
from services.signals import parent_death_preexec
from tests.test_service_support import ROOT, SPLIT, clean_env, free_port, make_data, tls

pytestmark = pytest.mark.slow


def test_up_commands_parse_with_the_cli(tmp_path: Path) -> None:
    args = build_parser().parse_args(["up", "--data-dir", str(tmp_path), "--sim-workers", "2", "--agent-workers", "3", "--width", "64"])
    api, workers = up_commands(args, tmp_path)
    assert len(workers) == 5
    for argv in [api, *(w for _, w in workers)]:
        assert argv[:3] == [sys.executable, "-m", "services.cli"]
        parsed = build_parser().parse_args(argv[3:])
        assert parsed.command == "agent-worker" or parsed.width == 64
        if parsed.command != "api":
            assert parsed.connect == ["tcp/127.0.0.1:7447"]
    assert build_parser().parse_args(api[3:]).listen == ["tcp/127.0.0.1:7447"]
    agents = [build_parser().parse_args(w[3:]) for _, w in workers if w[3] == "agent-worker"]
    assert [(a.data_dir, a.backend) for a in agents] == [(tmp_path, None)] * 3  # the agents' default backend, onnx
    torch_up = up_commands(build_parser().parse_args(["up", "--agent-backend", "torch"]), tmp_path)[1]
    assert {build_parser().parse_args(w[3:]).backend for _, w in torch_up if w[3] == "agent-worker"} == {"torch"}
    paced = up_commands(build_parser().parse_args(["up", "--human-step-ms", "50"]), tmp_path)[0]
    assert build_parser().parse_args(paced[3:]).human_step_ms == 50.0
    with pytest.raises(SystemExit):  # argparse names the option and exits
        build_parser().parse_args(["api", "--human-step-ms", "-5"])


def test_up_defaults_follow_the_machine_and_flags_override(tmp_path: Path) -> None:
    import os

    def sim_argv(*flags: str) -> list[str]:
        _, workers = up_commands(build_parser().parse_args(["up", *flags]), tmp_path)
        return next(argv for name, argv in workers if name.startswith("sim-worker"))

    default = build_parser().parse_args(sim_argv()[3:])
    assert default.processes == len(os.sched_getaffinity(0))  # one runner per usable core, as `sim-worker -p auto`
    assert default.concurrency == UP_CONCURRENCY == 4
    assert "--processes" in (argv := sim_argv()) and argv[argv.index("--processes") + 1] == "auto"
    shaped = build_parser().parse_args(sim_argv("--sim-processes", "1", "-k", "2")[3:])
    assert (shaped.processes, shaped.concurrency) == (1, 2)
    for bad in ("0", "many"):
        with pytest.raises(SystemExit):
            build_parser().parse_args(["up", "--sim-processes", bad])


def test_up_shares_the_cores_out_as_torch_threads(tmp_path: Path) -> None:
    import os

    cores = len(os.sched_getaffinity(0))

    def agent_threads(*flags: str) -> list[int]:
        _, workers = up_commands(build_parser().parse_args(["up", *flags]), tmp_path)
        return [int(argv[argv.index("--torch-threads") + 1]) for name, argv in workers if name.startswith("agent-worker")]

    # every agent worker and sim runner gets a core before any agent worker gets a second thread
    assert agent_threads() == [max(1, cores // (1 + cores))]
    assert agent_threads("--sim-processes", "1", "--agent-workers", "2") == [max(1, cores // 3)] * 2
    assert agent_threads("--agent-torch-threads", "4") == [4]
    with pytest.raises(ValueError, match="agent-torch-threads"):
        agent_threads("--agent-torch-threads", "0")
    worker = build_parser().parse_args(["agent-worker", "--torch-threads", "2"])
    assert worker.torch_threads == 2


def test_submit_body_and_table() -> None:
    args = build_parser().parse_args(["submit", "--agent", "oracle", "--subset", "smoke", "--curvature", "curved", "--difficulty", "easy",
                                      "--max-episodes", "5", "--variant", "mpm=true", "--variant", "waynet=rgbd", "--wait"])
    assert job_body(args) == {"agent": "oracle", "split": "test", "hf_mode": "none", "seed": 0, "priority": 0, "subset": "smoke",
                              "curvatures": ["curved"], "difficulties": ["easy"], "max_episodes": 5, "variant": {"mpm": True, "waynet": "rgbd"}}
    args = build_parser().parse_args(["submit", "--agent", "feudalnav", "--hf-mode", "simulated", "--partner", "not_here=false",
                                      "--partner", "check_every=20"])
    assert job_body(args)["partner"] == {"not_here": False, "check_every": 20}
    with pytest.raises(ValueError, match="KEY=VALUE"):
        parse_variant(["novalue"])
    text = table_text({"job_id": 1, "state": "done", "episodes": 2, "table": [
        {"curvature": "straight", "difficulty": "easy", "episodes": 2, "success": 50.0, "spl": 40.0, "soft_spl": None,
         "distance_to_goal": 1.0, "num_steps": 10.0, "collisions": 0.0}]})
    assert "Straight" in text and "50.0" in text and "40.0" in text
    # the diagnostics block shows what the api reports (reach, stop precision, false stops, the goal AUC)
    text = table_text({"job_id": 1, "state": "done", "episodes": 2, "goal_auc": 0.875, "goal_steps": 40, "table": [
        {"curvature": "straight", "difficulty": "easy", "episodes": 2, "success": 50.0, "spl": 40.0, "soft_spl": None,
         "distance_to_goal": 1.0, "num_steps": 10.0, "collisions": 0.0, "reach": 75.0, "stop_precision": 66.7,
         "false_stop_rate": 12.5, "goal_auc": 0.625, "stops": 1, "goal_steps": 40}]})
    assert "75.0" in text and "66.7" in text and "12.5" in text and "0.625" in text and "0.875" in text


def test_up_then_submit_wait_then_sigterm(tmp_path: Path) -> None:
    data = tmp_path / "data"
    make_data(data, houses=1, per_cell=1)
    port, zport = free_port(), free_port()
    env = clean_env()
    env["PYTHONUNBUFFERED"] = "1"
    log = open(tmp_path / "up.log", "wb")
    up = subprocess.Popen([sys.executable, "-m", "services.cli", "up", "--data-dir", str(data), "--port", str(port), "--zenoh-port", str(zport),
                           "--width", "64", "--height", "48"], stdout=log, stderr=subprocess.STDOUT, env=env, cwd=ROOT, start_new_session=True,
                              preexec_fn=parent_death_preexec())
    try:
        deadline = time.monotonic() + 90
        while "bearer token in" not in (tmp_path / "up.log").read_text():
            assert up.poll() is None and time.monotonic() < deadline, (tmp_path / "up.log").read_text()
            time.sleep(0.2)
        out = (tmp_path / "up.log").read_text()
        assert f"http://127.0.0.1:{port}" in out and str(data / "api_token") in out
        sub = subprocess.run([sys.executable, "-m", "services.cli", "submit", "--agent", "oracle", "--split", SPLIT, "--api", f"http://127.0.0.1:{port}",
                              "--data-dir", str(data), "--wait", "--timeout", "120"], capture_output=True, text=True, env=env, cwd=ROOT, timeout=180)
        assert sub.returncode == 0, sub.stdout + sub.stderr + (tmp_path / "up.log").read_text()
        assert "Succ" in sub.stdout and "Straight" in sub.stdout and "episodes:" in sub.stdout
        as_json = subprocess.run([sys.executable, "-m", "services.cli", "submit", "--agent", "oracle", "--split", SPLIT,
                                  "--api", f"http://127.0.0.1:{port}", "--data-dir", str(data), "--wait", "--json",
                                  "--timeout", "120"], capture_output=True, text=True, env=env, cwd=ROOT, timeout=180)
        assert as_json.returncode == 0, as_json.stderr
        assert json.loads(as_json.stdout)["state"] == "done" and "job " in as_json.stderr  # progress on stderr only
        bad = subprocess.run([sys.executable, "-m", "services.cli", "submit", "--agent", "random", "--split", SPLIT, "--api", f"http://127.0.0.1:{port}",
                              "--token", "wrong"], capture_output=True, text=True, env=env, cwd=ROOT, timeout=60)
        assert bad.returncode == 2 and "invalid bearer token: unknown token" in bad.stderr
        workers = httpx.get(f"http://127.0.0.1:{port}/workers", timeout=10, verify=tls()).json()
        kinds = sorted(w["kind"] for w in workers if w["alive"])
        assert kinds == ["agent"] + ["sim"] * len(os.sched_getaffinity(0))  # the default: one sim runner per core
    finally:
        up.send_signal(signal.SIGTERM)
        try:
            rc = up.wait(timeout=60)
        finally:
            if up.poll() is None:
                os.killpg(up.pid, signal.SIGKILL)
        log.close()
    assert rc == 0
    assert _still_running(up.pid, (tmp_path / "up.log").read_text()) == []


def _still_running(up_pid: int, up_log: str, wait_s: float = 5.0) -> list[str]:
    """Processes of `up`'s tree still running, after waiting up to wait_s for them.

    Each child runs in a session of its own (Ctrl-C reaches only `up`), so each session is looked at. Exited
    ones do not count: the sim worker's multiprocessing resource tracker (it supervises runner processes by
    default) outlives its parent by a moment as a zombie, until init reaps it.
    """
    sessions = [str(up_pid), *re.findall(r"started \S+ \(pid (\d+)\)", up_log)]
    assert len(sessions) >= 4, up_log  # up, the api, a sim worker and an agent worker
    deadline = time.monotonic() + wait_s
    while True:
        rows = subprocess.run(["ps", "-o", "pid=,stat=,args=", "-g", ",".join(sessions)], capture_output=True, text=True).stdout
        running = [row for row in rows.splitlines() if row.split()[1:2] and not row.split()[1].startswith("Z")]
        if not running or time.monotonic() > deadline:
            return running
        time.sleep(0.2)


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_to_the_whole_group_stops_the_tree_in_order(tmp_path: Path, signum: int) -> None:
    # A terminal's Ctrl-C is SIGINT to `up`'s whole process group, `kill -TERM -PGID` a SIGTERM to it; the
    # children, in sessions of their own, must get it from `up` alone, once, workers first (a sim runner
    # that got the group's signal and then its supervisor's hung on the second one, until killed).
    data = tmp_path / "data"
    make_data(data, houses=1, per_cell=1)
    port, zport = free_port(), free_port()
    env = clean_env()
    env["PYTHONUNBUFFERED"] = "1"
    with open(tmp_path / "up.log", "wb") as log:
        up = subprocess.Popen([sys.executable, "-m", "services.cli", "up", "--data-dir", str(data), "--port", str(port),
                               "--zenoh-port", str(zport), "--width", "64", "--height", "48", "--sim-processes", "2"],
                              stdout=log, stderr=subprocess.STDOUT, env=env, cwd=ROOT, start_new_session=True,
                              preexec_fn=parent_death_preexec())
        try:
            deadline = time.monotonic() + 90
            while True:
                assert up.poll() is None and time.monotonic() < deadline, (tmp_path / "up.log").read_text()
                try:
                    alive = [w for w in httpx.get(f"http://127.0.0.1:{port}/workers", timeout=5, verify=tls()).json() if w["alive"]]
                except httpx.HTTPError:
                    alive = []
                if len(alive) == 3:  # the agent worker and both sim runners
                    break
                time.sleep(0.3)
            time.sleep(1.5)  # the runners idle, polling for leases (every idle_poll_s, 0.5 s)
            os.killpg(up.pid, signum)
            rc = up.wait(timeout=60)
        finally:
            if up.poll() is None:
                os.killpg(up.pid, signal.SIGKILL)
    text = (tmp_path / "up.log").read_text()
    assert rc == 0 and "did not stop" not in text, text
    assert _still_running(up.pid, text) == []


def test_sigterm_mid_job_stops_the_tree_in_reverse_order_of_dependence_within_5_s(tmp_path: Path) -> None:
    # Sim workers first (they cancel their episodes at the next step and hand the leases back while the agent
    # worker still answers and the api still listens), then the agent worker, then the api: no step retried
    # against a worker that has gone, nothing killed, and every lease back in the queue without an attempt used.
    data = tmp_path / "data"
    make_data(data, houses=1, per_cell=2)
    port, zport = free_port(), free_port()
    url = f"http://127.0.0.1:{port}"
    env = clean_env()
    env["PYTHONUNBUFFERED"] = "1"
    with open(tmp_path / "up.log", "wb") as log:
        up = subprocess.Popen([sys.executable, "-m", "services.cli", "up", "--data-dir", str(data), "--port", str(port),
                               "--zenoh-port", str(zport), "--width", "64", "--height", "48", "--sim-processes", "2", "-k", "2"],
                              stdout=log, stderr=subprocess.STDOUT, env=env, cwd=ROOT, start_new_session=True,
                              preexec_fn=parent_death_preexec())
        try:
            deadline = time.monotonic() + 90
            while "bearer token in" not in (tmp_path / "up.log").read_text():
                assert up.poll() is None and time.monotonic() < deadline, (tmp_path / "up.log").read_text()
                time.sleep(0.2)
            auth = {"Authorization": f"Bearer {(data / 'api_token').read_text().strip()}"}
            # never stops by itself, and a human-feedback job runs at most a step per 200 ms (`up`'s default pace): the
            # job is mid-flight at the signal however fast the machine (random's steps render nothing: a plain job of
            # 8 x 500 steps ended within the second the test waits, on a fast VM)
            job = httpx.post(f"{url}/jobs", json={"agent": "random", "split": SPLIT, "variant": {"stop_probability": 0},
                                                  "hf_mode": "human"}, headers=auth, timeout=10, verify=tls()).json()
            while True:
                counts = httpx.get(f"{url}/jobs/{job['id']}", timeout=10, verify=tls()).json()["counts"]
                assert time.monotonic() < deadline + 60, counts
                if counts["leased"] >= 4:  # both runner processes are running two episodes each
                    break
                time.sleep(0.2)
            time.sleep(1.0)  # some steps into them
            up.send_signal(signal.SIGTERM)
            sent = time.monotonic()
            rc = up.wait(timeout=30)
            took = time.monotonic() - sent
        finally:
            if up.poll() is None:
                os.killpg(up.pid, signal.SIGKILL)
    text = (tmp_path / "up.log").read_text()
    print(f"SIGTERM to exit: {took:.2f} s")
    assert rc == 0 and took < 5.0, f"{took:.1f} s\n{text}"
    assert "did not stop" not in text and "killing it" not in text and "killed:" not in text, text
    stages = [text.index(f"stopped the {name} in ") for name in ("sim workers", "agent workers", "api")]
    assert stages == sorted(stages), text
    assert "handed back: sim worker stopping" in text, text
    assert not re.search(r"lease \S+ \(\S+\) failed:", text), text  # no step failed against an agent worker gone
    assert _still_running(up.pid, text) == []
    import sqlite3

    with sqlite3.connect(data / "feudalnav.sqlite") as db:
        tasks = db.execute("select state, attempts, last_error from episode_tasks").fetchall()
    assert len(tasks) == job["total"] and {t[0] for t in tasks} <= {"queued", "done"}, tasks  # every running lease handed back
    handed = [t for t in tasks if t[2] == "sim worker stopping"]
    # the episodes running at the signal (up to 4; one may have just finished and not been replaced under load)
    assert len(handed) >= 1 and all(t[1] == 0 for t in handed), tasks  # and no attempt used

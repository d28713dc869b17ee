"""Every process a test or a bench starts dies with it, also when the harness itself is SIGKILLed.

Each harness below runs in an interpreter of its own, starts a service tree the way the tests or the benches do
(tests.test_service_support.Service, its processes forked from the tests' zygote or, once more, started by Popen;
bench/service_tree.spawn of `feudalnav up`), with a sim worker of two runner
processes, prints "ready" and waits. The test lists the harness's descendants, SIGKILLs the harness (no handler
runs, no `finally`), and every descendant must be gone within the deadline: the parent-death signal
(services.signals) reaches the children in their own sessions, and they take their own children with them.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.test_service_support import ROOT, clean_env, free_port

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the parent-death signal is Linux's")

TEST_HARNESS = """
import sys, threading
from pathlib import Path
from tests.test_service_support import Service
svc = Service(data_dir=Path(sys.argv[1]) / "data", log_dir=Path(sys.argv[1]))
svc.start_api()
svc.start_agent()
svc.start_sim("sim-0", 1, "--processes", "2")
print("ready", flush=True)
threading.Event().wait()
"""

BENCH_HARNESS = """
import os, sys, threading
from pathlib import Path
sys.path.insert(0, "bench")
from service_tree import cli, spawn
out = Path(sys.argv[1])
spawn(cli("up", "--data-dir", str(out / "data"), "--port", sys.argv[2], "--zenoh-port", sys.argv[3],
          "--sim-processes", "2", "--width", "64", "--height", "48"), out / "up.log", dict(os.environ))
print("ready", flush=True)
threading.Event().wait()
"""


def descendants(pid: int) -> set[int]:
    """The live descendants of `pid`, from /proc."""
    children: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        children.setdefault(int(fields[1]), []).append(int(stat.parent.name))
    found: set[int] = set()
    todo = [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            if child not in found:
                found.add(child)
                todo.append(child)
    return found


def alive(pid: int) -> bool:
    """Running (a zombie waiting for a reaper has ended)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def command_of(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return "?"


def wait_for_tree(pid: int, want: int, timeout_s: float) -> set[int]:
    """The descendants once there are at least `want` of them (the tree is up)."""
    deadline = time.monotonic() + timeout_s
    tree: set[int] = set()
    while time.monotonic() < deadline:
        tree = descendants(pid)
        if len(tree) >= want:
            return tree
        time.sleep(0.2)
    raise AssertionError(f"only {len(tree)} of {want} processes came up: {[command_of(p) for p in tree]}")


@pytest.mark.parametrize("harness", ["tests", "tests-plain", "bench"])
def test_the_service_tree_dies_with_its_harness_even_when_sigkilled(harness: str, tmp_path: Path) -> None:
    """`tests`: the harness's processes forked from its zygote (tests/zygote.py), `tests-plain`: started by Popen."""
    code, args = (TEST_HARNESS, []) if harness.startswith("tests") else (BENCH_HARNESS, [str(free_port()), str(free_port())])
    env = {**clean_env(), "FEUDALNAV_TEST_ZYGOTE": "0"} if harness == "tests-plain" else clean_env()
    proc = subprocess.Popen([sys.executable, "-c", code, str(tmp_path), *args], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)
    tree: set[int] = set()
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert line == b"ready\n", line + proc.stdout.read(4000)
        # api, agent worker, sim worker and its two runners (and multiprocessing's helpers); `up` adds itself
        tree = wait_for_tree(proc.pid, 5 if harness.startswith("tests") else 6, timeout_s=60)
        proc.kill()
        proc.wait(timeout=10)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and any(alive(p) for p in tree):
            time.sleep(0.2)
        left = [f"{p}: {command_of(p)}" for p in tree if alive(p)]
        assert not left, f"still running after the harness was SIGKILLed: {left}"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for p in tree:
            if alive(p):
                os.kill(p, signal.SIGKILL)
        if proc.stdout is not None:
            proc.stdout.close()


def test_a_sim_workers_runner_processes_die_with_it_when_it_is_sigkilled(tmp_path: Path) -> None:
    from tests.test_service_support import Service

    svc = Service(data_dir=tmp_path / "data", log_dir=tmp_path)
    runners: set[int] = set()
    try:
        svc.start_api()
        sim = svc.start_sim("sim-0", 1, "--processes", "2")
        assert sim.proc is not None
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and len(runners) < 2:
            runners = {p for p in descendants(sim.proc.pid) if "spawn_main" in command_of(p) and "tracker_fd" in command_of(p)}
            time.sleep(0.2)
        assert len(runners) == 2, [command_of(p) for p in descendants(sim.proc.pid)]
        sim.proc.kill()  # the supervisor cannot stop them in order now
        sim.proc.wait(timeout=10)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and any(alive(p) for p in runners):
            time.sleep(0.2)
        assert not [p for p in runners if alive(p)], "runner processes outlived their SIGKILLed sim worker"
    finally:
        for p in runners:
            if alive(p):
                os.kill(p, signal.SIGKILL)
        svc.stop()

"""The service as real processes for the benches of issue 11 (bench_latency.py, bench_rest_load.py): an api with its
embedded router kept up across runs, sim and agent workers started per run with the endpoints each should dial
(the router, or a delaying proxy in front of it), and a job timed from submit to done over REST."""

from __future__ import annotations

import asyncio
import contextlib
import functools
import signal
import socket
import sqlite3
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

import httpx

from services.signals import parent_death_preexec

ROOT = Path(__file__).resolve().parents[1]
SPLIT = "bench"
TOKEN = "bench-token-0123456789"
HEADERS = {"Authorization": f"Bearer {TOKEN}"}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "services.cli", *args]


def spawn(argv: list[str], log: Path, env: dict[str, str]) -> subprocess.Popen[bytes]:
    with open(log, "ab") as fh:
        # a session of its own (stopped in order by `stop`), and SIGTERM if the bench dies, however it dies
        return subprocess.Popen(argv, stdout=fh, stderr=subprocess.STDOUT, env=env, cwd=ROOT, start_new_session=True,
                                preexec_fn=parent_death_preexec())


def stop(procs: list[subprocess.Popen[bytes]]) -> None:
    """SIGTERM in the order given (sim workers before the agent workers they use), then wait; kill what lingers."""
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
        try:
            p.wait(timeout=20)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def make_data(data_dir: Path, houses: int, per_cell: int) -> int:
    """Generated houses and episodes of split `bench`; returns the number of episodes."""
    from sim_worker.episodes.splits import make_custom_split

    return len(make_custom_split(data_dir, SPLIT, houses=houses, per_cell=per_cell, name_prefix="bench", first_seed=500))


def proc_cpu_s(pid: int) -> float | None:
    """User + system CPU seconds of a process (and its reaped children) so far, from /proc; None where unreadable."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    import os

    return sum(int(v) for v in fields[11:15]) / os.sysconf("SC_CLK_TCK")


def tree_cpu_s(pid: int) -> float:
    """CPU seconds of a process and its live descendants (a sim worker and its runner processes), from /proc."""
    children: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            parent = int(stat.read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue
        children.setdefault(parent, []).append(int(stat.parent.name))
    total, todo = 0.0, [pid]
    while todo:
        p = todo.pop()
        total += proc_cpu_s(p) or 0.0
        todo.extend(children.get(p, []))
    return total


def while_queued(db: Path, job_id: int) -> dict[str, float]:
    """Steps/s of a job while some of its episodes still waited in the queue (from its first lease to its last), and
    the tail after it, from the api's SQLite file (read-only).

    A job's wall time ends with a tail in which fewer episodes than slots are left: with an agent 20 ms away, each of
    them runs at most one step per round trip, so a short job's steps/s mixes the service's throughput with its
    tail. While episodes wait in the queue, every slot has work: that rate is what a long job runs at. Each episode's
    steps are spread evenly over its lease (leased_at to finished_at), and the steps inside the window counted."""
    with contextlib.closing(sqlite3.connect(f"file:{db}?mode=ro", uri=True)) as con:
        rows = con.execute("SELECT t.leased_at, t.finished_at, r.num_steps FROM episode_tasks t JOIN results r "
                           "ON r.task_id = t.id WHERE t.job_id = ?", (job_id,)).fetchall()
    spans = [(datetime.fromisoformat(a).timestamp(), datetime.fromisoformat(b).timestamp(), int(n)) for a, b, n in rows if a and b]
    if not spans:
        raise ValueError(f"job {job_id} has no finished leased episode in {db}")
    first, last, end = min(s[0] for s in spans), max(s[0] for s in spans), max(s[1] for s in spans)
    steps = sum(n * max(0.0, min(b, last) - a) / (b - a) if b > a else 0.0 for a, b, n in spans)
    return {"queued_window_s": last - first, "queued_steps_per_s": steps / (last - first) if last > first else float("nan"),
            "tail_s": end - last}


@dataclass
class Api:
    url: str
    zenoh_port: int
    proc: subprocess.Popen[bytes]
    data_dir: Path
    env: dict[str, str]
    logs: Path
    workers: list[subprocess.Popen[bytes]] = field(default_factory=list)

    @property
    def router(self) -> str:
        return f"tcp/127.0.0.1:{self.zenoh_port}"


@functools.cache
def http() -> httpx.Client:
    """One client for the benches' polling loops: a new httpx client (what `httpx.get` makes) builds an SSL context
    (its cost: bench/bench_process_start.py), which in a 0.2 s loop takes CPU from the service being measured."""
    return httpx.Client(timeout=30)


def wait_http(url: str, proc: subprocess.Popen[bytes], log: Path, what: str, timeout_s: float = 90.0) -> None:
    """Until GET `url` answers 200; raises naming `what` and its log if `proc` exits or `timeout_s` passes."""
    deadline = time.monotonic() + timeout_s
    while True:
        with contextlib.suppress(httpx.HTTPError):
            if http().get(url, timeout=2).status_code == 200:
                return
        if proc.poll() is not None or time.monotonic() > deadline:
            raise RuntimeError(f"{what} did not start; see {log}")
        time.sleep(0.2)


@contextlib.contextmanager
def api(data_dir: Path, env: dict[str, str], logs: Path, max_steps: int, zenoh_port: int | None = None) -> Iterator[Api]:
    """`feudalnav api` with its embedded router on loopback, until the block ends."""
    port, zport = free_port(), zenoh_port or free_port()
    proc = spawn(cli("api", "--data-dir", str(data_dir), "--port", str(port), "--listen", f"tcp/127.0.0.1:{zport}",
                     "--max-steps", str(max_steps)), logs / "api.log", env)
    a = Api(f"http://127.0.0.1:{port}", zport, proc, data_dir, env, logs)
    try:
        wait_http(f"{a.url}/health", proc, logs / "api.log", "api")
        yield a
    finally:
        stop([*a.workers, proc])


def start_workers(a: Api, tag: str, *, agent_connect: str, sim_connect: str, concurrency: int, processes: int,
                  sim_args: tuple[str, ...] = (), agent_args: tuple[str, ...] = ()) -> None:
    """One agent worker dialling `agent_connect`, one sim worker of `processes` x `concurrency` dialling
    `sim_connect`; returns once the api sees every runner and the agent worker alive."""
    stop_workers(a)
    sim = spawn(cli("sim-worker", "--connect", sim_connect, "--id", f"s-{tag}", "--data-dir", str(a.data_dir),
                    "--concurrency", str(concurrency), "--processes", str(processes), *sim_args), a.logs / f"sim-{tag}.log", a.env)
    agent = spawn(cli("agent-worker", "--connect", agent_connect, "--id", f"a-{tag}", *agent_args), a.logs / f"agent-{tag}.log", a.env)
    a.workers = [sim, agent]
    deadline = time.monotonic() + 90
    names = {f"a-{tag}", *(f"s-{tag}.{i}" for i in range(processes))} if processes > 1 else {f"a-{tag}", f"s-{tag}"}
    while True:
        alive = {w["id"] for w in http().get(f"{a.url}/workers", timeout=10).json() if w["alive"]}
        if names <= alive:
            return
        if time.monotonic() > deadline or any(p.poll() is not None for p in a.workers):
            raise RuntimeError(f"workers {sorted(names - alive)} did not come up (alive: {sorted(alive)}); logs in {a.logs}")
        time.sleep(0.2)


def stop_workers(a: Api) -> None:
    stop(a.workers)
    a.workers = []


async def run_job(client: httpx.AsyncClient, body: dict[str, Any] | None = None, poll_s: float = 0.1,
                  on_submit: Callable[[int], None] | None = None) -> dict[str, Any]:
    """Submit a job (default: the random agent on the bench split), wait until it ends; steps/s from submit to done.
    `on_submit(job_id)` is called once the api has the job."""
    t0 = time.perf_counter()
    job = (await client.post("/jobs", json=body or {"agent": "random", "split": SPLIT}, headers=HEADERS)).json()
    if on_submit is not None:
        on_submit(int(job["id"]))
    while True:
        state = (await client.get(f"/jobs/{job['id']}")).json()
        if state["state"] in ("done", "failed", "cancelled"):
            break
        await asyncio.sleep(poll_s)
    wall = time.perf_counter() - t0
    rows: list[dict[str, Any]] = []
    offset: int | None = 0
    while offset is not None:
        page = (await client.get(f"/jobs/{job['id']}/episodes", params={"limit": 200, "offset": offset})).json()
        rows.extend(page["items"])
        offset = page["next_offset"]
    steps = 0
    for r in rows:
        metrics = (await client.get(f"/episodes/{r['id']}")).json()["metrics"] or {}
        steps += int(metrics.get("num_steps", 0))
    return {"job_id": job["id"], "state": state["state"], "episodes": len(rows),
            "episodes_done": sum(1 for r in rows if r["state"] == "done"), "steps": steps, "wall_s": wall,
            "steps_per_s": steps / wall, "episodes_per_s": len(rows) / wall}


def start_up(data_dir: Path, env: dict[str, str], log: Path, token: str, *extra: str) -> tuple[subprocess.Popen[bytes], str]:
    """`feudalnav up` at its defaults (plus `extra`) on free ports; returns once a sim and an agent worker are alive."""
    port, zport = free_port(), free_port()
    proc = spawn(cli("up", "--data-dir", str(data_dir), "--port", str(port), "--zenoh-port", str(zport), *extra), log,
                 {**env, "FEUDALNAV_API_TOKEN": token})
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 120
    while True:
        with contextlib.suppress(httpx.HTTPError):
            if {w["kind"] for w in http().get(f"{url}/workers", timeout=5).json() if w["alive"]} >= {"sim", "agent"}:
                return proc, url
        if proc.poll() is not None or time.monotonic() > deadline:
            stop([proc])
            raise RuntimeError(f"feudalnav up did not come up; see {log}")
        time.sleep(0.3)

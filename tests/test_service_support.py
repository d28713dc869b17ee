"""Shared harness of the service integration tests: a tiny data set and a real process tree on loopback.

The api runs under uvicorn (`feudalnav api`) with its embedded Zenoh router; sim and agent workers run as
`feudalnav sim-worker` / `agent-worker` subprocesses. Ports are unique per service, every process is stopped
(and killed if it lingers) at the end, and its log is kept for the test's failure report.
"""

from __future__ import annotations

import contextlib
import functools
import os
import signal
import socket
import ssl
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx

from services.episodes import Episode
from services.signals import parent_death_preexec
from tests import zygote

ROOT = Path(__file__).resolve().parents[1]
SPLIT = "svc"
TOKEN = "test-token-0123456789"
WIDTH, HEIGHT = 64, 48


SHARED_CACHES = ("FEUDALNAV_ONNX_CACHE", "FEUDALNAV_TEXTURE_CACHE")


def clean_env() -> dict[str, str]:
    """This process's environment without FEUDALNAV_ settings, but for the suite's shared ONNX export and texture
    caches (conftest.py), so that the processes a test starts export the agents' networks and write each texture once
    per test run."""
    return {k: v for k, v in os.environ.items() if not k.startswith("FEUDALNAV_") or k in SHARED_CACHES}


@functools.cache
def tls() -> ssl.SSLContext:
    """One SSL context for every httpx client of the tests (`verify=tls()`): httpx builds a new one for each client
    otherwise, at a cost bench/bench_process_start.py measures, and the tests' polling loops make many clients."""
    return ssl.create_default_context()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def make_data(data_dir: Path, houses: int = 2, per_cell: int = 1) -> list[Episode]:
    """`houses` generated houses and `per_cell` episodes per (curvature, difficulty) cell each, on disk."""
    from sim_worker.episodes.splits import make_custom_split

    return make_custom_split(data_dir, SPLIT, houses=houses, per_cell=per_cell, name_prefix="svc", first_seed=100)


@dataclass
class Proc:
    name: str
    argv: list[str]
    log_path: Path
    proc: "subprocess.Popen[bytes] | zygote.ZygoteChild | None" = None

    def start(self, env: dict[str, str]) -> None:
        # `python -m services.cli ...` is forked from the pre-imported zygote (tests/zygote.py), the rest started here
        if self.argv[:3] == [sys.executable, "-m", zygote.MODULE] and zygote.serves(env, clean_env()):
            self.proc = zygote.shared(clean_env()).spawn(self.argv[3:], env, self.log_path)
            return
        fh = open(self.log_path, "ab")
        # a session of its own (tests signal it alone), and SIGTERM if the test process dies, however it dies
        self.proc = subprocess.Popen(self.argv, stdout=fh, stderr=subprocess.STDOUT, env=env, cwd=ROOT, start_new_session=True,
                                     preexec_fn=parent_death_preexec())
        fh.close()

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def signal(self, sig: int) -> None:
        if self.alive():
            self.proc.send_signal(sig)  # type: ignore[union-attr]

    def stop(self, grace: float = 10.0) -> None:
        if self.proc is None:
            return
        self.signal(signal.SIGTERM)
        try:
            self.proc.wait(timeout=grace)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=10)

    def log(self, since: int = 0) -> str:
        """The process's log; `since`: from that offset (a shared service's log since a test began)."""
        return self.log_path.read_text(errors="replace")[since:] if self.log_path.exists() else ""


@dataclass
class Service:
    data_dir: Path
    log_dir: Path
    http_port: int = field(default_factory=free_port)
    zenoh_port: int = field(default_factory=free_port)
    procs: dict[str, Proc] = field(default_factory=dict)
    agent_env: dict[str, str] = field(default_factory=dict)  # more environment for the agent workers only

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.http_port}"

    @property
    def endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.zenoh_port}"

    def env(self) -> dict[str, str]:
        env = clean_env()
        env.update(FEUDALNAV_API_TOKEN=TOKEN, FEUDALNAV_DATA_DIR=str(self.data_dir), PYTHONUNBUFFERED="1",
                   FEUDALNAV_LEASE_CHECK_INTERVAL_S="1", OMP_NUM_THREADS="1")
        return env

    def _spawn(self, name: str, *args: str, extra_env: dict[str, str] | None = None) -> Proc:
        p = Proc(name, [sys.executable, "-m", "services.cli", *args], self.log_dir / f"{name}.log")
        p.start({**self.env(), **(extra_env or {})})
        self.procs[name] = p
        return p

    def start_api(self, timeout: float = 60.0, *extra: str) -> Proc:
        p = self._spawn("api", "api", "--data-dir", str(self.data_dir), "--port", str(self.http_port), "--listen", self.endpoint,
                        "--width", str(WIDTH), "--height", str(HEIGHT), *extra)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if not p.alive():
                raise RuntimeError(f"api exited:\n{p.log()}")
            try:
                if httpx.get(f"{self.url}/health", timeout=2, verify=tls()).status_code == 200:
                    return p
            except httpx.HTTPError:
                pass
            time.sleep(0.05)  # a refused connection costs next to nothing: look often, so a start is seen soon after it is up
        raise RuntimeError(f"api did not come up:\n{p.log()}")

    def start_sim(self, name: str = "sim-0", concurrency: int = 2, *extra: str) -> Proc:
        return self._spawn(name, "sim-worker", "--connect", self.endpoint, "--id", name, "--data-dir", str(self.data_dir),
                           "--concurrency", str(concurrency), "--step-timeout", "5", *extra)

    def start_agent(self, name: str = "agent-0", *extra: str) -> Proc:
        return self._spawn(name, "agent-worker", "--connect", self.endpoint, "--id", name, *extra, extra_env=self.agent_env)

    def stop(self) -> None:
        for name in [n for n in self.procs if n != "api"] + (["api"] if "api" in self.procs else []):
            self.procs[name].stop()

    @contextlib.contextmanager
    def workers_of_one_test(self) -> Iterator["Service"]:
        """A started service shared by several tests: the processes a test starts are stopped when it ends.

        The api and the workers started before stay up for the next test, which submits a fresh job. Give
        each test's workers their own names, so that no worker id (its liveliness token, its log) is reused.
        """
        before = set(self.procs)
        try:
            yield self
        finally:
            for name in [n for n in self.procs if n not in before]:
                self.procs.pop(name).stop()

    def logs(self) -> str:
        return "\n".join(f"===== {n} =====\n{p.log()[-6000:]}" for n, p in self.procs.items())

    # ---------------------------------------------------------------------------------------- REST
    def client(self) -> httpx.Client:
        return httpx.Client(base_url=self.url, timeout=30.0, headers={"Authorization": f"Bearer {TOKEN}"}, verify=tls())

    def submit(self, **body: Any) -> dict[str, Any]:
        body.setdefault("split", SPLIT)
        with self.client() as c:
            r = c.post("/jobs", json=body)
            assert r.status_code in (200, 201), r.text
            return r.json()

    def job(self, job_id: int) -> dict[str, Any]:
        with self.client() as c:
            return c.get(f"/jobs/{job_id}").json()

    def wait_job(self, job_id: int, timeout: float = 120.0, until: tuple[str, ...] = ("done", "failed", "cancelled")) -> dict[str, Any]:
        deadline = time.monotonic() + timeout
        job: dict[str, Any] = {}
        while time.monotonic() < deadline:
            try:
                job = self.job(job_id)
                if job["state"] in until:
                    return job
            except httpx.HTTPError:
                pass
            time.sleep(0.3)
        raise AssertionError(f"job {job_id} not finished in {timeout} s: {job}\n{self.logs()}")

    def episodes(self, job_id: int) -> list[dict[str, Any]]:
        out: list[dict[str, Any]] = []
        offset: int | None = 0
        with self.client() as c:
            while offset is not None:
                page = c.get(f"/jobs/{job_id}/episodes", params={"limit": 100, "offset": offset}).json()
                out.extend(page["items"])
                offset = page["next_offset"]
        return out

    def episode_detail(self, episode_id: int) -> dict[str, Any]:
        with self.client() as c:
            return c.get(f"/episodes/{episode_id}").json()


def wait_for(pred: Any, timeout: float, what: str, svc: "Service") -> Any:
    """pred()'s first truthy value within ``timeout`` s; else an AssertionError with the service's logs."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = pred()
        if value:
            return value
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}\n{svc.logs()}")


def in_process_results(data_dir: Path, episodes: list[Episode], agent: str, seed: int = 0, options: dict[str, Any] | None = None,
                       **config_fields: Any) -> dict[str, dict[str, Any]]:
    """Reference: the in-process loop (what `feudalnav eval` runs) on the same episodes, keyed by episode key."""
    from sim_worker.evaluation.in_process import EvalConfig, evaluate

    config = EvalConfig(agent=agent, options=options or {}, houses_dir=data_dir / "houses", width=WIDTH, height=HEIGHT, seed=seed,
                        **config_fields)
    return {run.episode.key: run.result_dict() for run in evaluate(episodes, config)}


def reference_rows(reference: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """in_process_results as the flat rows summarize() takes (what the api's result_rows gives)."""
    return [{"curvature": r["curvature"], "difficulty": r["difficulty"], **r["metrics"], "goal_trace": r["goal_trace"]}
            for r in reference.values()]


def assert_table_equals(service: "Service", job_id: int, reference: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """GET /jobs/{id}/results equals Table 1 and the diagnostics summarised from the in-process runs; returns it."""
    import math

    from services.metrics import pooled_goal_auc, summarize

    with service.client() as c:
        results = c.get(f"/jobs/{job_id}/results").json()
    rows = reference_rows(reference)
    expected = summarize(rows)
    assert [(c["curvature"], c["difficulty"]) for c in results["table"]] == [(c.curvature, c.difficulty) for c in expected]

    def same(got: Any, want: float) -> bool:
        got = math.nan if got is None else float(got)
        return (math.isnan(got) and not math.isfinite(want)) or got == want or abs(got - want) <= 1e-9 * max(1.0, abs(want))

    for cell, want in zip(results["table"], expected):
        for name in ("success", "spl", "reach", "min_euclidean_to_goal", "stop_precision", "false_stop_rate", "goal_auc",
                     "stops", "goal_steps"):
            assert same(cell[name], float(getattr(want, name))), (cell["curvature"], cell["difficulty"], name, cell[name], getattr(want, name))
    auc, steps = pooled_goal_auc(rows)
    assert same(results["goal_auc"], auc) and results["goal_steps"] == steps
    return results

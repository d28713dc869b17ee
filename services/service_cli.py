"""`feudalnav up` (the embedded service on one machine) and `feudalnav submit` (a job over REST).

`up` starts a process tree: the api with its embedded Zenoh router, then sim and agent workers connected to it,
each as `python -m services.cli <command>` in a session of its own; Ctrl-C or SIGTERM stops the whole tree in
reverse order of dependence (sim workers, which hand their leases back, then agent workers, then the api). A worker that crashes is restarted (a
few times).
`submit` posts a job, and with --wait follows it and prints the paper's Table 1 layout.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from services.agent_options import INFERENCE_BACKENDS
from services.cli import count_or_auto, parse_key_values, usable_cores
from services.metrics import CURVATURES, DIFFICULTIES, cells_from_json, format_table
from services.progress import ProgressBar, overall_success
from services.settings import CommonSettings
from services.signals import parent_death_preexec
from services.states import HF_MODES, JOB_TERMINAL, TASK_TERMINAL, HfMode, JobState

log = logging.getLogger(__name__)

DEFAULT_API = "http://127.0.0.1:8000"
# `up`'s default shape follows the machine: one sim runner process per core (pybullet renders under the GIL, so
# processes, not threads, render in parallel), each with 4 episodes in flight, so that the agent worker's batch
# always has work while the other half renders: with the agent on ONNX Runtime the agent worker's batches grow from
# 2.2 to 2.9 and the service gains about 9 % over 3, 4 % over 6 (docs/service.md, "Running it").
UP_CONCURRENCY = 4


def register(sub: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    up = sub.add_parser("up", help="run the whole service on this machine (api + router, sim and agent workers)")
    up.add_argument("--data-dir", type=Path, help="houses, episodes, SQLite database, token (default: FEUDALNAV_DATA_DIR or ./data)")
    up.add_argument("--host", default="127.0.0.1", help="HTTP address of the api (default 127.0.0.1)")
    up.add_argument("--port", type=int, default=8000, help="HTTP port of the api (default 8000)")
    up.add_argument("--zenoh-port", type=int, default=7447, help="port of the embedded Zenoh router (default 7447)")
    up.add_argument("--sim-workers", type=int, default=1, help="sim worker processes (default 1)")
    up.add_argument("--agent-workers", type=int, default=1, help="agent worker processes (default 1)")
    up.add_argument("--agent-torch-threads", type=int, default=None,
                    help="torch threads per agent worker (default: the cores left per process once every agent worker "
                         "and sim runner has one, at least 1; on 2 cores with the default shape, 1)")
    up.add_argument("--agent-backend", choices=INFERENCE_BACKENDS,
                    help="where the agent workers run the agents' networks for jobs that name no backend (default: the "
                         "agents' own, onnx)")
    up.add_argument("--sim-processes", type=count_or_auto("--sim-processes"), default="auto",
                    help="runner processes per sim worker, or 'auto': one per usable core (default auto)")
    up.add_argument("--concurrency", "-k", type=int, default=UP_CONCURRENCY,
                    help=f"episodes each sim runner process runs at once (default {UP_CONCURRENCY})")
    up.add_argument("--width", type=int, help="camera width (default: the renderer's)")
    up.add_argument("--height", type=int, help="camera height (default: the renderer's)")
    up.add_argument("--human-step-ms", type=float, help="hf_mode human jobs: at most one step per MS, so the partner can follow (default 200)")
    up.add_argument("--startup-timeout", type=float, default=120.0, help="seconds to wait for the api to answer")
    up.add_argument("--bus-auth", action="store_true",
                    help="Zenoh user/password authentication: the router admits only the credentials in "
                         "DATA_DIR/zenoh_credentials (created, mode 0600, on first use), which the workers are given")
    up.set_defaults(func=run_up)

    s = sub.add_parser("submit", help="submit an evaluation job to the api; --wait prints the results table")
    s.add_argument("--agent", required=True, help="agent to evaluate: one the api knows (GET /agents), installed there or served by a worker")
    s.add_argument("--variant", action="append", default=[], metavar="KEY=VALUE", help="agent variant flag (repeatable)")
    s.add_argument("--checkpoint", help="checkpoint path on the agent workers")
    s.add_argument("--split", default="test", help="episode split (default test)")
    s.add_argument("--subset", help="named subset of the split: smoke, standard, dev (val only), or a subset file of the api's")
    s.add_argument("--curvature", action="append", choices=CURVATURES, help="only this curvature (repeatable)")
    s.add_argument("--difficulty", action="append", choices=DIFFICULTIES, help="only this difficulty (repeatable)")
    s.add_argument("--max-episodes", type=int, help="cap on the number of episodes")
    s.add_argument("--failures-of", type=int, metavar="JOB", help="only the episodes job JOB did not succeed on")
    s.add_argument("--hf-mode", choices=HF_MODES, default=HfMode.NONE.value, help="human-feedback mode")
    s.add_argument("--partner", action="append", default=[], metavar="KEY=VALUE",
                   help="a parameter of the simulated partner, with --hf-mode simulated (repeatable; GET /partner lists them)")
    s.add_argument("--seed", type=int, default=0, help="job seed (default 0)")
    s.add_argument("--priority", type=int, default=0, help="higher runs first")
    s.add_argument("--api", default=os.environ.get("FEUDALNAV_API_URL", DEFAULT_API), help=f"api base URL (default {DEFAULT_API})")
    s.add_argument("--token", help="bearer token (default: FEUDALNAV_API_TOKEN, else DATA_DIR/api_token)")
    s.add_argument("--data-dir", type=Path, help="where to find the api_token file")
    s.add_argument("--wait", action="store_true", help="follow the job and print the table when it ends")
    s.add_argument("--timeout", type=float, default=0.0, help="with --wait: give up after SECONDS (0: never)")
    s.add_argument("--json", action="store_true", help="print the results as JSON instead of the table")
    s.set_defaults(func=run_submit)

    acl = sub.add_parser("zenoh-acl", help="print the access control that binds worker ids to the users of a Zenoh "
                                           "dictionary, for an external router's config (services/bus_acl.py)")
    acl.add_argument("dictionary", type=Path, help="the router's user:password dictionary file")
    acl.add_argument("--api-user", help="the user an api connecting to this router authenticates as (all of feudalnav/**)")
    acl.set_defaults(func=run_zenoh_acl)


def run_zenoh_acl(args: argparse.Namespace) -> int:
    from services.bus_acl import access_control
    from services.bus_auth import dictionary_users

    print(json.dumps({"access_control": access_control(dictionary_users(args.dictionary), api_user=args.api_user)}, indent=2))
    return 0


# ------------------------------------------------------------------------------------------------ up
@dataclass
class Child:
    name: str
    argv: list[str]
    proc: subprocess.Popen[bytes] | None = None
    restarts: int = 0
    env: dict[str, str] = field(default_factory=dict)
    # In a session (and process group) of its own, so that a terminal's Ctrl-C reaches only `up`, which stops
    # the tree in order (workers first, then the api) with one SIGTERM each; a child that does not stop is
    # killed with everything it started. In the terminal's group every process would get the SIGINT at once:
    # the api would go while the workers still deliver, and a sim runner would get the SIGINT and then its
    # supervisor's SIGTERM (a second signal handled inside the first one's handler can hang a worker for good).
    # On Linux each child also gets SIGTERM if `up` itself dies, so that nothing is left running without it.
    own_session: bool = True

    def start(self) -> None:
        env = {**os.environ, **self.env}
        self.proc = subprocess.Popen(
            self.argv, env=env, start_new_session=self.own_session, preexec_fn=parent_death_preexec()
        )
        log.info("started %s (pid %d)", self.name, self.proc.pid)

    def kill(self) -> None:
        """SIGKILL the child, and with its own session every process left in its group."""
        if self.proc is None:
            return
        if self.own_session:
            try:
                os.killpg(self.proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        if self.proc.poll() is None:
            self.proc.kill()

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None


def agent_torch_threads(args: argparse.Namespace) -> int:
    """Torch threads per agent worker: given, or the usable cores shared out over every process `up` starts that
    computes (agent workers and sim runners), at least 1. Oversubscribed OpenMP threads spin while they wait: with
    torch's default (every core) in two agent workers beside two sim runners on 2 cores, both agent workers sat at
    full CPU while the sim runners idled, and a FeudalNav job finished 2 episodes in 3 minutes."""
    given = getattr(args, "agent_torch_threads", None)
    if given is not None:
        if given < 1:
            raise ValueError(f"--agent-torch-threads must be >= 1, got {given}")
        return int(given)
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    runners = cores if args.sim_processes == "auto" else int(args.sim_processes)
    return max(1, cores // (args.agent_workers + runners * args.sim_workers))


def cli_argv(*args: str) -> list[str]:
    return [sys.executable, "-m", "services.cli", *args]


def up_commands(args: argparse.Namespace, data_dir: Path) -> tuple[list[str], list[tuple[str, list[str]]]]:
    """The api command and the (name, command) of each worker that `up` starts."""
    endpoint = f"tcp/127.0.0.1:{args.zenoh_port}"
    camera = [*(["--width", str(args.width)] if args.width else []), *(["--height", str(args.height)] if args.height else [])]
    pace = ["--human-step-ms", str(args.human_step_ms)] if getattr(args, "human_step_ms", None) is not None else []
    api = cli_argv("api", "--data-dir", str(data_dir), "--host", args.host, "--port", str(args.port), "--listen", endpoint, *camera, *pace)
    if getattr(args, "bus_auth", False):
        from services.bus_auth import CREDENTIALS_FILE_NAME

        credentials = str(data_dir / CREDENTIALS_FILE_NAME)
        api += ["--zenoh-auth-dictionary", credentials]
        auth = ["--zenoh-credentials", credentials]
    else:
        auth = []
    threads = str(agent_torch_threads(args))
    backend = ["--backend", args.agent_backend] if getattr(args, "agent_backend", None) else []
    workers = [
        (f"agent-worker-{i}", cli_argv("agent-worker", "--connect", endpoint, "--id", f"agent-{i}-{os.getpid()}",
                                       "--torch-threads", threads, "--data-dir", str(data_dir), *backend, *auth))
        for i in range(args.agent_workers)
    ] + [
        (f"sim-worker-{i}", cli_argv("sim-worker", "--connect", endpoint, "--id", f"sim-{i}-{os.getpid()}", "--data-dir", str(data_dir), "--concurrency", str(args.concurrency), "--processes", str(args.sim_processes), *camera, *auth))
        for i in range(args.sim_workers)
    ]
    return api, workers


def wait_healthy(url: str, timeout: float, proc: subprocess.Popen[bytes] | None = None) -> bool:
    import httpx

    deadline = time.monotonic() + timeout
    # one client for every poll: each new httpx client builds an SSL context (bench/bench_process_start.py)
    with httpx.Client(timeout=2.0) as client:
        while time.monotonic() < deadline:
            if proc is not None and proc.poll() is not None:
                return False
            try:
                if client.get(f"{url}/health").status_code == 200:
                    return True
            except httpx.HTTPError:
                pass
            time.sleep(0.25)
    return False


# Each stage of a stop gets this long before what is left of it is killed; the whole tree normally stops in far
# less (tests/test_service_cli.py holds it to 5 s).
STOP_GRACE_S = 10.0


def stop_children(children: Sequence[Child], grace_s: float = STOP_GRACE_S) -> list[str]:
    """SIGTERM every child that runs, wait up to grace_s for them all, kill what is left; returns the killed names."""
    for c in children:
        if c.alive():
            c.proc.send_signal(signal.SIGTERM)  # type: ignore[union-attr]
    deadline = time.monotonic() + grace_s
    killed = []
    for c in children:
        if c.proc is None:
            continue
        try:
            c.proc.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            log.warning("%s did not stop in %.0f s; killing it", c.name, grace_s)
            c.kill()
            c.proc.wait()
            killed.append(c.name)
    return killed


def stop_in_order(stages: Sequence[tuple[str, Sequence[Child]]], grace_s: float = STOP_GRACE_S) -> None:
    """Stop the tree stage by stage, each stage once the one before has exited: the processes that depend on the
    others go first. Sim workers first, while the agent workers still answer their steps and the api still takes
    their reports: each cancels its episodes at the next step and hands the leases back (and delivers what it holds);
    then the agent workers, which nothing needs any more; the api (and its router) last. Stopping the agent workers
    first left the sim workers retrying steps against a worker that had gone until they were killed."""
    for name, children in stages:
        if not any(c.alive() for c in children):
            continue
        start = time.monotonic()
        killed = stop_children(children, grace_s)
        log.info("stopped %s in %.1f s%s", name, time.monotonic() - start, f" (killed: {', '.join(killed)})" if killed else "")


def run_up(args: argparse.Namespace) -> int:
    data_dir = (args.data_dir or CommonSettings().data_dir).resolve()
    data_dir.mkdir(parents=True, exist_ok=True)
    url = f"http://{args.host}:{args.port}"
    if getattr(args, "bus_auth", False):
        from services.bus_auth import CREDENTIALS_FILE_NAME, ensure_credentials

        print(f"feudalnav up: Zenoh authentication on, credentials in {ensure_credentials(data_dir / CREDENTIALS_FILE_NAME)}", flush=True)
    api_argv, worker_argv = up_commands(args, data_dir)
    api = Child("api", api_argv)
    workers = [Child(name, argv) for name, argv in worker_argv]
    stopping = False

    def on_signal(signum: int, _frame: Any) -> None:
        nonlocal stopping
        stopping = True

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        api.start()
        if not wait_healthy(url, args.startup_timeout, api.proc):
            print(f"feudalnav up: the api did not come up at {url}", file=sys.stderr)
            stop_children([api])
            return 1
        for w in workers:
            w.start()
        token_file = data_dir / "api_token"
        print(f"feudalnav up: api at {url} (dashboard {url}/dashboard, docs {url}/docs), Zenoh router at tcp/127.0.0.1:{args.zenoh_port}", flush=True)
        procs = args.sim_processes if args.sim_processes != "auto" else f"{usable_cores()} (auto: one per core)"
        print(f"feudalnav up: {args.sim_workers} sim worker(s) x {procs} runner processes x {args.concurrency} episodes in flight, "
              f"{args.agent_workers} agent worker(s)", flush=True)
        print(f"feudalnav up: bearer token in {token_file}; data in {data_dir}; Ctrl-C stops everything", flush=True)
        if not (data_dir / "episodes").is_dir():
            print(f"feudalnav up: no episodes under {data_dir / 'episodes'} yet: build them before submitting", flush=True)
        while not stopping:
            time.sleep(0.5)
            if not api.alive():
                print(f"feudalnav up: the api exited ({api.proc.returncode if api.proc else '?'}); stopping", file=sys.stderr)
                break
            for w in workers:
                if not w.alive() and not stopping:
                    if w.restarts >= 5:
                        continue
                    w.restarts += 1
                    log.warning("%s exited with %s; restarting (%d)", w.name, w.proc.returncode if w.proc else "?", w.restarts)
                    w.kill()  # what it left behind in its own group (a sim worker's runners) goes with it
                    w.start()
    finally:
        stop_in_order([
            ("the sim workers", [w for w in workers if w.name.startswith("sim-")]),
            ("the agent workers", [w for w in workers if w.name.startswith("agent-")]),
            ("the api", [api]),
        ])
        for s, handler in old.items():
            signal.signal(s, handler)
    return 0


# ------------------------------------------------------------------------------------------------ submit
def parse_variant(items: Sequence[str]) -> dict[str, Any]:
    return parse_key_values(items, "--variant")


def job_body(args: argparse.Namespace) -> dict[str, Any]:
    body: dict[str, Any] = {"agent": args.agent, "split": args.split, "hf_mode": args.hf_mode, "seed": args.seed, "priority": args.priority}
    variant = parse_variant(args.variant)
    if variant:
        body["variant"] = variant
    partner = parse_key_values(getattr(args, "partner", []), "--partner")
    if partner:
        body["partner"] = partner
    for key, value in (("checkpoint", args.checkpoint), ("subset", args.subset), ("curvatures", args.curvature),
                       ("difficulties", args.difficulty), ("max_episodes", args.max_episodes),
                       ("failures_of", args.failures_of)):
        if value is not None:
            body[key] = value
    return body


def resolve_token(args: argparse.Namespace) -> str:
    if args.token:
        return str(args.token)
    if os.environ.get("FEUDALNAV_API_TOKEN"):
        return os.environ["FEUDALNAV_API_TOKEN"]
    path = (args.data_dir or CommonSettings().data_dir) / "api_token"
    if path.is_file():
        return path.read_text().strip()
    raise ValueError(f"no api token: pass --token, set FEUDALNAV_API_TOKEN, or point --data-dir at the api's data folder ({path} not found)")


def table_text(results: dict[str, Any]) -> str:
    """Table 1 and the diagnostics block from the api's results JSON, as `feudalnav eval` prints them."""
    auc = results.get("goal_auc")
    return format_table(cells_from_json(results.get("table", [])),
                        title=f"job {results.get('job_id')} ({results.get('state')}), {results.get('episodes')} episodes",
                        goal_auc=math.nan if auc is None else float(auc))


def run_submit(args: argparse.Namespace) -> int:
    import httpx

    token = resolve_token(args)
    base = args.api.rstrip("/")
    headers = {"Authorization": f"Bearer {token}"}
    with httpx.Client(base_url=base, timeout=30.0) as client:
        try:
            r = client.post("/jobs", json=job_body(args), headers=headers)
        except httpx.HTTPError as err:
            raise ValueError(f"cannot reach the api at {base}: {err}") from None
        if r.status_code >= 400:
            try:
                detail = r.json().get("message") or r.json().get("detail")
            except ValueError:
                detail = r.text
            print(f"feudalnav submit: the api refused the job ({r.status_code}): {detail}", file=sys.stderr)
            return 2
        job = r.json()
        status = sys.stderr if args.json else sys.stdout  # with --json, stdout holds the results alone
        print(f"job {job['id']}: {job['total']} episodes, state {job['state']}", file=status, flush=True)
        if not args.wait:
            return 0
        deadline = time.monotonic() + args.timeout if args.timeout > 0 else math.inf
        bar = ProgressBar(status)
        success: float | None = None
        seen_finished, fetched_at = 0, -math.inf
        bar.update(job, success)
        while job["state"] not in JOB_TERMINAL:
            if time.monotonic() > deadline:
                bar.close()
                print(f"feudalnav submit: job {job['id']} still {job['state']} after {args.timeout:g} s", file=sys.stderr)
                return 3
            time.sleep(1.0)
            try:
                job = client.get(f"/jobs/{job['id']}").json()
                finished = sum(job["counts"].get(k, 0) for k in TASK_TERMINAL)
                # success so far: the results table, re-read when more episodes finished, at most every 10 s
                if job["state"] not in JOB_TERMINAL and finished != seen_finished and time.monotonic() - fetched_at >= 10.0:
                    success = overall_success(client.get(f"/jobs/{job['id']}/results").json())
                    seen_finished, fetched_at = finished, time.monotonic()
            except httpx.HTTPError as err:  # the api restarting: keep following
                log.warning("api not answering (%s); retrying", err)
                continue
            if job["state"] not in JOB_TERMINAL:
                bar.update(job, success)
        results = client.get(f"/jobs/{job['id']}/results").json()
        bar.update(job, overall_success(results))
        bar.close()
        print(json.dumps(results, indent=2) if args.json else table_text(results))
        return 0 if job["state"] == JobState.DONE else 1

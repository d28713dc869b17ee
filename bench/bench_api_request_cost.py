"""The api's CPU per GET, answered from its read cache and made afresh, one client at a time and with N concurrent
pollers, nothing else running: where bench_rest_load.py's "api ms/req" under a job comes from.

One api (embedded router, SQLite) with two finished random-agent jobs (made by one sim and one agent worker, then
stopped), so no write happens while the pollers run. For each setting of the read cache (`--read-cache-s`, on,
and 0: off) the api is started afresh and asked bench_rest_load.py's nine paths (a job, its episodes and results,
an episode, the dashboard pages): first each path `--sequential` times by one client in turn (per-path figures),
then for `--seconds` by `--clients` LeanClient pollers, each asking the paths in turn with `--think-ms` between
its requests, as in bench_rest_load.py. The api's CPU comes from /proc (user + system of its process). Last, the
floor: the same pollers against a bare ASGI app under the same uvicorn (httptools, uvloop, no access log) that
answers every path with the same 1 KB, no framework and no cache.
Records bench/results/<--out, default api_request_cost>.json; run from another checkout (with this file and
lean_http.py copied in) it measures that checkout's api.
Run: python bench/bench_api_request_cost.py [--clients 200] [--seconds 15] [--sequential 300] [--out NAME]
"""

from __future__ import annotations

import argparse
import asyncio
import os
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import Any

import httpx

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from bench_rest_load import client_loop, paths, stop_clients  # noqa: E402
from benchlib import cpu_times, machine_info, record, steal_fraction  # noqa: E402
from lean_http import LeanClient, run as run_pollers  # noqa: E402
from service_tree import TOKEN, api, free_port, make_data, proc_cpu_s, run_job, spawn, start_workers, stop_workers, wait_http  # noqa: E402


BARE_BODY = b"x" * 1024


async def bare_app(scope: dict[str, Any], receive: Any, send: Any) -> None:
    """The floor: what uvicorn costs a request with nothing behind it."""
    if scope["type"] != "http":
        return
    await send({"type": "http.response.start", "status": 200, "headers": [(b"content-type", b"text/plain")]})
    await send({"type": "http.response.body", "body": BARE_BODY})


def bare_server(port: int, log: Path) -> subprocess.Popen[bytes]:
    argv = [sys.executable, "-m", "uvicorn", "bench_api_request_cost:bare_app", "--app-dir", str(ROOT / "bench"),
            "--host", "127.0.0.1", "--port", str(port), "--no-access-log", "--log-level", "warning",
            "--http", "httptools", "--loop", "uvloop", "--lifespan", "off"]
    proc = spawn(argv, log, dict(os.environ))
    wait_http(f"http://127.0.0.1:{port}/", proc, log, "the bare uvicorn", timeout_s=30)
    return proc


async def sequential(url: str, pid: int, targets: list[tuple[str, str]], n: int) -> dict[str, Any]:
    c = LeanClient(url)
    out = {}
    for label, path in targets:
        first = await c.get(path)
        cpu0, t0 = proc_cpu_s(pid), time.perf_counter()
        for _ in range(n):
            r = await c.get(path)
        wall, cpu = time.perf_counter() - t0, (proc_cpu_s(pid) or 0.0) - (cpu0 or 0.0)
        out[label] = {"status": r.status_code, "bytes": len(r.body), "cache": r.headers.get("x-read-cache", "off"),
                      "first_cache": first.headers.get("x-read-cache", "off"),
                      "api_cpu_ms": 1000 * cpu / n, "wall_ms": 1000 * wall / n}
    await c.aclose()
    return out


async def concurrent(url: str, pid: int, targets: list[tuple[str, str]], clients: int, seconds: float, think_s: float) -> dict[str, Any]:
    """bench_rest_load's pollers (client_loop) for `seconds` after every one has started."""
    samples: list[tuple[str, float, int]] = []
    errors: Counter[str] = Counter()
    cache: Counter[str] = Counter()
    pool = [LeanClient(url) for _ in range(clients)]
    tasks = [asyncio.ensure_future(client_loop(c, targets, i, think_s * i / clients, think_s, samples, errors, cache))
             for i, c in enumerate(pool)]
    await asyncio.sleep(think_s)  # every poller started
    cpu0, me0, t0, n0 = proc_cpu_s(pid), time.process_time(), time.perf_counter(), len(samples)
    await asyncio.sleep(seconds)
    cpu, me, wall, n = (proc_cpu_s(pid) or 0.0) - (cpu0 or 0.0), time.process_time() - me0, time.perf_counter() - t0, len(samples) - n0
    await stop_clients(tasks)
    for c in pool:
        await c.aclose()
    return {"clients": clients, "seconds": wall, "requests": n, "requests_per_s": n / wall, "hits": cache["hit"],
            "errors": sum(errors.values()), "api_cpu_ms_per_request": 1000 * cpu / max(1, n),
            "api_share_of_machine": cpu / (wall * (os.cpu_count() or 1)), "clients_cpu_ms_per_request": 1000 * me / max(1, n)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clients", type=int, default=200)
    ap.add_argument("--seconds", type=float, default=15.0, help="how long the concurrent pollers are measured")
    ap.add_argument("--think-ms", type=float, default=1000.0)
    ap.add_argument("--sequential", type=int, default=300, help="requests per path from one client")
    ap.add_argument("--read-cache-s", type=float, default=1.0, help="the api's read_cache_s for the cached turn")
    ap.add_argument("--out", default="api_request_cost", help="name of the record in bench/results/")
    args = ap.parse_args()
    start = cpu_times()
    turns = []
    with tempfile.TemporaryDirectory() as tmp:
        data_dir, logs = Path(tmp) / "data", Path(tmp) / "logs"
        logs.mkdir()
        make_data(data_dir, 2, 4)
        base_env = {k: v for k, v in os.environ.items() if not k.startswith("FEUDALNAV_")}
        base_env.update(FEUDALNAV_API_TOKEN=TOKEN, PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1", FEUDALNAV_DATA_DIR=str(data_dir))
        job_ids: list[int] = []
        for cache_s in (args.read_cache_s, 0.0):
            env = {**base_env, "FEUDALNAV_READ_CACHE_S": str(cache_s)}
            with api(data_dir, env, logs, 120) as a:
                if not job_ids:  # the same database for both turns: two finished jobs, made once
                    start_workers(a, "cost", agent_connect=a.router, sim_connect=a.router, concurrency=1, processes=2)

                    async def two_jobs() -> list[int]:
                        async with httpx.AsyncClient(base_url=a.url, timeout=60) as c:
                            return [int((await run_job(c))["job_id"]) for _ in range(2)]

                    job_ids = run_pollers(two_jobs())
                    stop_workers(a)
                first, second = job_ids
                episode = httpx.get(f"{a.url}/jobs/{first}/episodes", params={"limit": 1}).json()["items"][0]["id"]
                targets = paths(second, episode, first)
                seq = run_pollers(sequential(a.url, a.proc.pid, targets, args.sequential))
                t0 = cpu_times()
                conc = run_pollers(concurrent(a.url, a.proc.pid, targets, args.clients, args.seconds, args.think_ms / 1000.0))
                conc["cpu_steal"] = steal_fraction(t0, cpu_times())
            turns.append({"read_cache_s": cache_s, "sequential": seq, "concurrent": conc})
            mean_seq = sum(v["api_cpu_ms"] for v in seq.values()) / len(seq)
            per_path = ", ".join(f"{k} {v['api_cpu_ms']:.2f}" for k, v in seq.items())
            setting = "off" if cache_s == 0 else f"{cache_s:g} s"
            print(f"read cache {setting}: one client in turn {mean_seq:.2f} ms of api CPU a request "
                  f"(mean over the paths: {per_path}); "
                  f"{conc['clients']} pollers: {conc['requests_per_s']:.0f} requests/s, {conc['api_cpu_ms_per_request']:.2f} ms a request, "
                  f"the api {100 * conc['api_share_of_machine']:.1f} % of the machine, hits {conc['hits']}/{conc['requests']}, "
                  f"errors {conc['errors']}, steal {100 * (conc['cpu_steal'] or 0):.0f} %", flush=True)
        port = free_port()
        proc = bare_server(port, logs / "bare.log")
        try:
            url = f"http://127.0.0.1:{port}"
            seq = run_pollers(sequential(url, proc.pid, targets, args.sequential))
            t0 = cpu_times()
            conc = run_pollers(concurrent(url, proc.pid, targets, args.clients, args.seconds, args.think_ms / 1000.0))
            conc["cpu_steal"] = steal_fraction(t0, cpu_times())
        finally:
            proc.terminate()
            proc.wait(timeout=10)
        floor = {"sequential_api_cpu_ms": sum(v["api_cpu_ms"] for v in seq.values()) / len(seq), "concurrent": conc}
        print(f"bare uvicorn (the floor): one client in turn {floor['sequential_api_cpu_ms']:.2f} ms a request; "
              f"{conc['clients']} pollers: {conc['requests_per_s']:.0f} requests/s, {conc['api_cpu_ms_per_request']:.2f} ms a request, "
              f"{100 * conc['api_share_of_machine']:.1f} % of the machine, steal {100 * (conc['cpu_steal'] or 0):.0f} %", flush=True)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    dirty = bool(subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT, capture_output=True, text=True).stdout.strip())
    path = record(args.out, {"machine": machine_info(("fastapi", "uvicorn", "sqlalchemy")), "commit": commit, "uncommitted_changes": dirty,
                                       "floor_bare_uvicorn": floor, "cpu_steal_whole_run": steal_fraction(start, cpu_times()),
                                       "think_ms": args.think_ms, "turns": turns, "time_local": time.strftime("%Y-%m-%d %H:%M:%S %Z")})
    print(f"recorded in {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""The api under N concurrent REST clients while a job runs: latency, errors, and what the load costs the job.

Issue 11: p50/p99 latency and errors at 10 / 50 / 200 clients, no 5xx, and the job's throughput drops by < 10 %.
One api (`feudalnav api`, embedded router, SQLite) with one sim worker (P runner processes x K, every step rendering
as for an image agent) and one agent worker runs the same random-agent job once per level, without clients and
with N clients, in rounds where each level runs between two runs without clients (0, 10, 0, 50, 0, 200, 0, the
levels' order reversed every other round: round_order): a level's drop in a round is against the mean of the two
runs beside it, so the VM's drift of speed (129-187 steps/s within one record, rest_load_defaults) touches a level and its baseline alike,
and each level's figures are medians over its rounds. A round in which the VM's host stole more than `--max-steal` (5 %) of the CPU in any of its runs (a
shared VM's neighbours can take a fifth of it at times) is kept in the record, left out of the figures and run again,
at most `--extra-rounds` (3) times; errors are counted over every round. Each client has a connection of its own (bench/lean_http.py's LeanClient by default; `--client httpx`: an
httpx.AsyncClient each, about three times the CPU per request in rest_load_cache_httpx.json) and polls, in turn from its own starting
point, what a dashboard user or a script watching the job reads: GET /jobs, /jobs/{id}, /jobs/{id}/episodes, /jobs/{id}/results, /episodes/{id}
(a finished episode with its trajectory), /dashboard, /dashboard/jobs/{id} and /dashboard/episodes/{id}, waiting
`--think-ms` between its requests (a closed loop: a slow answer slows its client). Clients run in this process
on the same machine: the api, the workers and the clients share its cores, so the CPU time each took is recorded,
and the share of the machine's CPU that the api's extra work and the clients each took from the job.
Records bench/results/<--out, default rest_load>.json.
Run: python bench/bench_rest_load.py [--levels 10,50,200] [--rounds 3] [--per-cell 4] [--think-ms 1000]
     [--read-cache-s S (0: the api's read cache off)] [--read-cache-lag-s S] [--client lean|httpx] [--max-steal 0.05]
     [--out NAME]
"""

from __future__ import annotations

import argparse
import asyncio
import os
import statistics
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

from lean_http import HTTPClientError, LeanClient, run as run_pollers  # noqa: E402
from benchlib import cpu_times, machine_info, record, steal_fraction  # noqa: E402
from api.settings import ApiSettings  # noqa: E402
from service_tree import TOKEN, Api, api, make_data, proc_cpu_s, run_job, start_workers  # noqa: E402


def paths(job_id: int, episode_id: int, finished_job: int) -> list[tuple[str, str]]:
    """(label, path) of what each client polls, in order."""
    return [("jobs", "/jobs"), ("job", f"/jobs/{job_id}"), ("episodes", f"/jobs/{job_id}/episodes?limit=50"),
            ("results", f"/jobs/{job_id}/results"), ("episode", f"/episodes/{episode_id}"),
            ("dashboard", "/dashboard"), ("dashboard_job", f"/dashboard/jobs/{job_id}"),
            ("dashboard_episode", f"/dashboard/episodes/{episode_id}"), ("finished_results", f"/jobs/{finished_job}/results")]


Poller = httpx.AsyncClient | LeanClient
NO_ANSWER = (httpx.HTTPError, OSError, asyncio.IncompleteReadError, HTTPClientError, TimeoutError)


async def client_loop(c: Poller, targets: list[tuple[str, str]], start: int, first_s: float, think_s: float,
                      samples: list[tuple[str, float, int]], errors: Counter[str], cache: Counter[str]) -> None:
    """One client, until cancelled (stop_clients): after `first_s`, GET the targets in turn, `think_s` apart; each
    answer (label, seconds, status) into `samples` and its X-Read-Cache state (hit, miss, none) into `cache`; a
    request that got no answer counts in `errors` by exception type. (A plain sleep between requests: a wait_for
    on a stop event would make a task more per request, CPU the clients take from what they measure.)"""
    i = start
    await asyncio.sleep(first_s)
    while True:
        label, path = targets[i % len(targets)]
        i += 1
        t0 = time.perf_counter()
        try:
            r = await c.get(path)
            samples.append((label, time.perf_counter() - t0, r.status_code))
            cache[r.headers.get("x-read-cache", "none")] += 1
        except NO_ANSWER as e:
            errors[type(e).__name__] += 1
        await asyncio.sleep(think_s)


async def stop_clients(tasks: list[asyncio.Task[None]]) -> None:
    """End client_loop tasks (a request in flight is dropped, uncounted)."""
    for t in tasks:
        t.cancel()
    await asyncio.gather(*tasks, return_exceptions=True)


def quantile(values: list[float], q: float) -> float | None:
    if not values:
        return None
    s = sorted(values)
    return s[min(len(s) - 1, int(q * len(s)))]


def latency_summary(samples: list[tuple[str, float, int]]) -> dict[str, Any]:
    ms = [1000 * s for _, s, _ in samples]
    per = {}
    for label in sorted({lab for lab, _, _ in samples}):
        mine = [1000 * s for lab, s, _ in samples if lab == label]
        per[label] = {"requests": len(mine), "p50_ms": quantile(mine, 0.5), "p99_ms": quantile(mine, 0.99),
                      "server_errors_5xx": sum(1 for lab, _, code in samples if lab == label and code >= 500)}
    return {"requests": len(samples), "p50_ms": quantile(ms, 0.5), "p99_ms": quantile(ms, 0.99), "max_ms": max(ms, default=None),
            "status": dict(Counter(str(code) for _, _, code in samples)),
            "server_errors_5xx": sum(1 for _, _, code in samples if code >= 500),
            "client_errors_4xx": sum(1 for _, _, code in samples if 400 <= code < 500), "per_endpoint": per}


async def level(a: Api, clients: int, think_s: float, episode_id: int, finished_job: int, client: str) -> dict[str, Any]:
    """The job once, with `clients` pollers running from its submission to its end."""
    samples: list[tuple[str, float, int]] = []
    errors: Counter[str] = Counter()
    cache: Counter[str] = Counter()
    tasks: list[asyncio.Task[None]] = []

    # made before the job: an AsyncClient costs milliseconds of CPU to make (its SSL context), which would hold up
    # the event loop and so count in the latencies of requests in flight
    pool: list[Poller] = [httpx.AsyncClient(base_url=a.url, timeout=30) if client == "httpx" else LeanClient(a.url, timeout=30)
                          for _ in range(clients)]

    def on_submit(job_id: int) -> None:
        targets = paths(job_id, episode_id, finished_job)
        # each client starts at its own point of the first pause, as users who opened the page at different times
        tasks.extend(asyncio.ensure_future(client_loop(c, targets, i, think_s * i / max(1, clients), think_s, samples, errors, cache))
                     for i, c in enumerate(pool))

    cpu0, api0, me0, t0 = cpu_times(), proc_cpu_s(a.proc.pid), time.process_time(), time.perf_counter()
    async with httpx.AsyncClient(base_url=a.url, timeout=60) as c:
        job = await run_job(c, on_submit=on_submit)
    loaded_s = time.perf_counter() - t0
    await stop_clients(tasks)
    for c in pool:
        await c.aclose()
    api1 = proc_cpu_s(a.proc.pid)
    out = {"clients": clients, "think_ms": 1000 * think_s, "job": job, "steps_per_s": job["steps_per_s"],
           "episodes_per_s": job["episodes_per_s"], "cpu_steal": steal_fraction(cpu0, cpu_times()),
           "api_cpu_s": None if api0 is None or api1 is None else api1 - api0, "clients_cpu_s": time.process_time() - me0,
           "wall_s": loaded_s, "transport_errors": dict(errors), "read_cache": dict(cache), **latency_summary(samples)}
    out["requests_per_s"] = out["requests"] / loaded_s
    return out


def round_order(levels: list[int], round_no: int) -> list[int]:
    """The runs of one round: each level between two runs without clients (its own baseline on either side, so a
    drift of the VM's speed during the round touches a level and its baseline alike), the levels' order reversed
    every other round (0, 10, 0, 50, 0, 200, 0; then 0, 200, 0, 50, ...)."""
    order = levels if round_no % 2 == 0 else levels[::-1]
    return [0, *(x for n in order for x in (n, 0))]


def paired(runs: list[dict[str, Any]]) -> None:
    """Give each run with clients (in the order of one round) the mean of the runs without clients on either side
    of it: `baseline_steps_per_s`, `drop` (1 - its steps/s over that) and `baseline_api_cpu_s`."""
    for i, r in enumerate(runs):
        if r["clients"] == 0:
            continue
        sides = [runs[j] for j in (i - 1, i + 1) if 0 <= j < len(runs) and runs[j]["clients"] == 0]
        r["baseline_steps_per_s"] = statistics.mean(b["steps_per_s"] for b in sides)
        r["drop"] = 1 - r["steps_per_s"] / r["baseline_steps_per_s"]
        api_s = [b["api_cpu_s"] for b in sides if b["api_cpu_s"] is not None]
        r["baseline_api_cpu_s"] = statistics.mean(api_s) if api_s and len(api_s) == len(sides) else None


def run_levels(a: Api, levels: list[int], think_s: float, rounds: int, client: str, max_steal: float,
               extra_rounds: int) -> list[dict[str, Any]]:
    """`rounds` rounds (round_order) in which no run lost more than `max_steal` of the CPU to the VM's host; a
    round that did is kept in the record (`stolen_round`) and run again, at most `extra_rounds` times."""
    async def go() -> list[dict[str, Any]]:
        async with httpx.AsyncClient(base_url=a.url, timeout=60) as c:  # a finished job: its episodes have trajectories
            first = await run_job(c)
            ep = (await c.get(f"/jobs/{first['job_id']}/episodes", params={"limit": 1})).json()["items"][0]["id"]
        out: list[dict[str, Any]] = []
        clean = again = 0
        while clean < rounds and again <= extra_rounds:
            this = []
            for n in round_order(levels, clean + again):
                this.append(await level(a, n, think_s, ep, first["job_id"], client))
                print_run(this[-1])
            paired(this)
            stolen = max(r["cpu_steal"] or 0.0 for r in this) > max_steal
            for r in this:
                r.update(round=clean + again, stolen_round=stolen)
            out.extend(this)
            clean, again = (clean, again + 1) if stolen else (clean + 1, again)
            if stolen:
                print(f"round {clean + again}: the VM stole up to {100 * max(r['cpu_steal'] or 0.0 for r in this):.0f} % of the CPU; "
                      f"{'running it again' if again <= extra_rounds and clean < rounds else 'no rounds left'}", flush=True)
        return out

    return run_pollers(go())


def print_run(r: dict[str, Any]) -> None:
    print(f"{r['clients']:4d} clients: job {r['steps_per_s']:6.1f} steps/s ({r['job']['state']}, {r['wall_s']:.1f} s); "
          f"{r['requests']} requests ({r['requests_per_s']:.0f}/s) p50 {r['p50_ms'] or 0:.1f} ms p99 {r['p99_ms'] or 0:.1f} ms, "
          f"5xx {r['server_errors_5xx']}, 4xx {r['client_errors_4xx']}, no answer {sum(r['transport_errors'].values())}; "
          f"cpu api {r['api_cpu_s'] or 0:.1f} s, clients {r['clients_cpu_s']:.1f} s, steal {100 * (r['cpu_steal'] or 0):.0f} %", flush=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--levels", default="10,50,200", help="numbers of concurrent clients (default 10,50,200)")
    ap.add_argument("--rounds", type=int, default=3, help="interleaved rounds over the levels (default 3)")
    ap.add_argument("--think-ms", type=float, default=1000.0, help="each client's pause between its requests (default 1000)")
    ap.add_argument("--concurrency", "-k", type=int, default=1, help="episodes per sim runner process (default 1, as `up -k 1` for random)")
    ap.add_argument("--processes", type=int, default=2, help="sim runner processes (default 2)")
    ap.add_argument("--houses", type=int, default=2)
    ap.add_argument("--per-cell", type=int, default=4, help="episodes per cell and house (4 cells)")
    ap.add_argument("--max-steps", type=int, default=120)
    ap.add_argument("--shared", action="store_true", help="note in the record that other jobs shared the machine")
    ap.add_argument("--logs", type=Path, help="keep the processes' logs in this folder (default: a temporary one)")
    ap.add_argument("--read-cache-s", type=float, default=None,
                    help="the api's read_cache_s (api/read_cache.py; 0: off; default: the api's own)")
    ap.add_argument("--read-cache-lag-s", type=float, default=None,
                    help="the api's read_cache_lag_s (how long workers' progress may lag in cached answers; 0: none; default: the api's own)")
    ap.add_argument("--client", choices=("lean", "httpx"), default="lean",
                    help="what each poller is: lean_http.LeanClient (default) or an httpx.AsyncClient")
    ap.add_argument("--max-steal", type=float, default=0.05,
                    help="a round in which any run lost more than this share of the CPU to the VM's host is run again (default 0.05)")
    ap.add_argument("--extra-rounds", type=int, default=3, help="at most this many rounds run again (default 3)")
    ap.add_argument("--out", default="rest_load", help="name of the record in bench/results/")
    args = ap.parse_args()
    levels = [int(x) for x in args.levels.split(",")]
    env = {k: v for k, v in os.environ.items() if not k.startswith("FEUDALNAV_")}
    env.update(FEUDALNAV_API_TOKEN=TOKEN, PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1")
    if args.read_cache_s is not None:
        env["FEUDALNAV_READ_CACHE_S"] = str(args.read_cache_s)
    if args.read_cache_lag_s is not None:
        env["FEUDALNAV_READ_CACHE_LAG_S"] = str(args.read_cache_lag_s)
    start = cpu_times()
    with tempfile.TemporaryDirectory() as tmp:
        data_dir, logs = Path(tmp) / "data", args.logs or Path(tmp) / "logs"
        logs.mkdir(parents=True, exist_ok=True)
        n_eps = make_data(data_dir, args.houses, args.per_cell)
        env["FEUDALNAV_DATA_DIR"] = str(data_dir)
        print(f"{n_eps} episodes, max {args.max_steps} steps, random agent with images, sim 1 x {args.processes} processes "
              f"x K={args.concurrency}; clients pause {args.think_ms:g} ms", flush=True)
        with api(data_dir, env, logs, args.max_steps) as a:
            start_workers(a, "load", agent_connect=a.router, sim_connect=a.router, concurrency=args.concurrency,
                          processes=args.processes, sim_args=("--always-render",))
            all_runs = run_levels(a, levels, args.think_ms / 1000.0, args.rounds, args.client, args.max_steal, args.extra_rounds)
    # figures from the rounds the VM's host did not steal from (all rounds if it stole from every one); errors from all
    runs = [r for r in all_runs if not r["stolen_round"]] or all_runs
    used_rounds = len({r["round"] for r in runs})
    baseline = statistics.median(r["steps_per_s"] for r in runs if r["clients"] == 0)

    def median_of(n: int, key: str) -> float | None:
        values = [r[key] for r in runs if r["clients"] == n and r[key] is not None]
        return statistics.median(values) if values else None

    def api_extra_s(r: dict[str, Any]) -> float | None:
        """The api's CPU in a run beyond what it spent on the job alone in the runs beside it."""
        return None if r["api_cpu_s"] is None or r["baseline_api_cpu_s"] is None else r["api_cpu_s"] - r["baseline_api_cpu_s"]

    def api_cpu_per_request(mine: list[dict[str, Any]]) -> float | None:
        """The api's extra CPU per request, ms (median over the rounds)."""
        extra = [api_extra_s(r) for r in mine]
        if any(e is None for e in extra) or any(not r["requests"] for r in mine):
            return None
        return statistics.median(1000 * e / r["requests"] for e, r in zip(extra, mine))  # type: ignore[operator]

    cores = os.cpu_count() or 1

    def share(mine: list[dict[str, Any]], cpu_s: Any) -> float | None:
        values = [cpu_s(r) for r in mine]
        if any(v is None for v in values):
            return None
        return statistics.median(v / (r["wall_s"] * cores) for v, r in zip(values, mine))

    summary = []
    for n in levels:
        mine = [r for r in runs if r["clients"] == n]
        every = [r for r in all_runs if r["clients"] == n]
        steps = median_of(n, "steps_per_s")
        summary.append({"clients": n, "rounds": len(mine), "p50_ms": median_of(n, "p50_ms"), "p99_ms": median_of(n, "p99_ms"),
                        "requests": sum(r["requests"] for r in mine), "requests_per_s": median_of(n, "requests_per_s"),
                        "server_errors_5xx": sum(r["server_errors_5xx"] for r in every),
                        "client_errors_4xx": sum(r["client_errors_4xx"] for r in every),
                        "no_answer": sum(sum(r["transport_errors"].values()) for r in every),
                        "steps_per_s": steps, "steps_per_s_runs": [r["steps_per_s"] for r in mine],
                        # the median over the rounds of each run's drop against the runs without clients beside it
                        "throughput_drop": statistics.median(r["drop"] for r in mine) if mine else None,
                        "throughput_drop_runs": [r["drop"] for r in mine],
                        # the median level against the median of every run without clients (the records before 2026-12-21)
                        "throughput_drop_unpaired": 1 - steps / baseline if steps else None,
                        "api_cpu_ms_per_request": api_cpu_per_request(mine),
                        # what of the machine's CPU the polling took from the job: the api's extra and the clients'
                        "api_extra_share": share(mine, api_extra_s),
                        "clients_share": share(mine, lambda r: r["clients_cpu_s"]),
                        "read_cache_hits": sum(r["read_cache"].get("hit", 0) for r in mine) / max(1, sum(r["requests"] for r in mine))})
    body = {"machine": machine_info(("numpy", "pybullet", "eclipse-zenoh", "fastapi", "uvicorn", "httpx")),
            "machine_shared_with_other_jobs": args.shared, "cpu_steal_whole_run": steal_fraction(start, cpu_times()),
            "agent": "random", "images": True, "episodes": n_eps, "max_steps": args.max_steps,
            "sim_shape": {"processes": args.processes, "concurrency": args.concurrency}, "think_ms": args.think_ms,
            "client": args.client, "api_access_log": ApiSettings.model_fields["access_log"].default, "read_cache_s": args.read_cache_s if args.read_cache_s is not None else ApiSettings.model_fields["read_cache_s"].default,
            "read_cache_lag_s": args.read_cache_lag_s if args.read_cache_lag_s is not None else ApiSettings.model_fields["read_cache_lag_s"].default,
            "design": "paired: each level between two runs without clients, the order reversed every other round (round_order)",
            "rounds": args.rounds, "max_steal": args.max_steal, "rounds_run": len({r["round"] for r in all_runs}),
            "rounds_used": used_rounds, "every_round_stolen": not any(not r["stolen_round"] for r in all_runs),
            "baseline_steps_per_s": baseline,
            "baseline_runs_steps_per_s": [r["steps_per_s"] for r in runs if r["clients"] == 0],
            "target_throughput_drop": 0.10, "summary": summary, "levels": all_runs,
            "time_local": time.strftime("%Y-%m-%d %H:%M:%S %Z")}
    path = record(args.out, body)
    print()
    print(f"rounds: {body['rounds_run']} run, {used_rounds} used (a round is run again when the VM stole more than "
          f"{100 * args.max_steal:g} % of the CPU in one of its runs){'; every round was stolen from: all used' if body['every_round_stolen'] else ''}")
    print(f"runs without clients (each level's drop is against the two beside it): median {baseline:.1f} steps/s "
          f"({', '.join(f'{x:.1f}' for x in body['baseline_runs_steps_per_s'])})")
    print(f"{'clients':>7} {'hits':>5} {'req/s':>6} {'p50 ms':>7} {'p99 ms':>7} {'5xx':>4} {'4xx':>4} {'lost':>4} {'steps/s':>8} {'drop':>6} {'api ms/req':>10} {'api':>5} {'clients':>7}")
    for s in summary:
        print(f"{s['clients']:7d} {100 * s['read_cache_hits']:4.0f}% {s['requests_per_s']:6.0f} {s['p50_ms'] or 0:7.1f} {s['p99_ms'] or 0:7.1f} {s['server_errors_5xx']:4d} "
              f"{s['client_errors_4xx']:4d} {s['no_answer']:4d} {s['steps_per_s']:8.1f} {100 * s['throughput_drop']:5.1f}% {s['api_cpu_ms_per_request'] or 0:10.2f} "
              f"{100 * (s['api_extra_share'] or 0):4.1f}% {100 * s['clients_share']:6.1f}%")
    m = body["machine"]
    print(f"machine: {m['cpu']}, {m['cores_usable']} usable cores, load {m['load_average_1min']:.1f}"
          f"{', shared with other jobs' if args.shared else ''}; recorded in {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

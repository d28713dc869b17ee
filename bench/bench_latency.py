"""The service's steps/s with a 20 ms round trip on the step path, against no delay (issue 11: keep >= 80 %).

`tc netem` is not available in this kernel, so the delay comes from a TCP proxy (tests/delay_proxy.py) in front of
the api's embedded Zenoh router, holding every chunk 10 ms each way: the agent worker dials the proxy, the sim
worker dials the router, so each step's request and reply (sim -> router -> agent -> router -> sim) cross the
delayed link once each way: 20 ms more per step. `--link both` puts the sim worker behind a second proxy as well
(40 ms more per step; leases and results are delayed too). The agent is random, with every step rendering and
carrying its RGB-D (`--always-render`, as FeudalNav's steps do); shared memory is off in both workers (`--no-shm`),
as between hosts, so every observation crosses the proxy (with it on for the agent worker, Zenoh hands the router's
copy over in shared memory and only ~350 bytes a step would cross).

For each sim worker shape (`--shapes K x P`: K episodes in flight per runner process, P runner processes), three
runs in turn on the same job: straight to the router, through the proxy with no delay (its own cost), and through
it at 10 ms each way. One api stays up; workers are started per run. Records bench/results/latency.json.
Run: python bench/bench_latency.py [--shapes 1x2,3x2,8x2,12x2] [--delay-ms 10] [--link agent|both]
"""

from __future__ import annotations

import argparse
import asyncio
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from benchlib import cpu_times, machine_info, record, steal_fraction  # noqa: E402
from service_tree import SPLIT, TOKEN, Api, api, make_data, run_job, start_workers, stop_workers  # noqa: E402

from tests.delay_proxy import DelayProxy  # noqa: E402


def parse_shapes(text: str) -> list[tuple[int, int]]:
    out = []
    for part in text.split(","):
        k, p = part.lower().split("x")
        out.append((int(k), int(p)))
    return out


def one_run(a: Api, tag: str, k: int, p: int, delay_s: float | None, link: str) -> dict[str, Any]:
    """A job with the agent worker (and with link 'both' the sim worker) behind a proxy of `delay_s` each way, or
    straight to the router when `delay_s` is None."""
    proxies = [DelayProxy(a.zenoh_port, delay_s).start() for _ in range(2 if link == "both" else 1)] if delay_s is not None else []
    try:
        agent_ep = proxies[0].endpoint if proxies else a.router
        sim_ep = proxies[1].endpoint if len(proxies) > 1 else a.router
        start_workers(a, tag, agent_connect=agent_ep, sim_connect=sim_ep, concurrency=k, processes=p,
                      sim_args=("--always-render", "--no-shm"), agent_args=("--no-shm",))
        t0 = cpu_times()

        async def job() -> dict[str, Any]:
            async with httpx.AsyncClient(base_url=a.url, timeout=30) as c:
                return await run_job(c)

        r = asyncio.run(job())
        r["cpu_steal"] = steal_fraction(t0, cpu_times())
        stop_workers(a)
        r["proxied_bytes"] = sum(x.stats.upstream_bytes + x.stats.downstream_bytes for x in proxies)
    finally:
        stop_workers(a)
        for x in proxies:
            x.close()
    r.update(concurrency=k, processes=p, in_flight=k * p, link=link if proxies else "direct",
             delay_ms_each_way=None if delay_s is None else 1000 * delay_s)
    return r


def warm_up(a: Api, k: int, p: int) -> None:
    """A short job first, straight to the router, so that no measured run pays the api's first requests."""
    start_workers(a, "warm-up", agent_connect=a.router, sim_connect=a.router, concurrency=k, processes=p)

    async def job() -> None:
        async with httpx.AsyncClient(base_url=a.url, timeout=30) as c:
            await run_job(c, {"agent": "random", "split": SPLIT, "max_episodes": 4})

    asyncio.run(job())
    stop_workers(a)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shapes", type=parse_shapes, default=parse_shapes("1x2,3x2,8x2,12x2"),
                    help="sim worker shapes KxP: K episodes per runner process, P runner processes (default 1x2,3x2,8x2,12x2)")
    ap.add_argument("--delay-ms", type=float, default=10.0, help="delay each way (default 10: 20 ms round trip)")
    ap.add_argument("--link", choices=("agent", "both"), default="agent", help="which workers dial through a proxy")
    ap.add_argument("--houses", type=int, default=2)
    ap.add_argument("--per-cell", type=int, default=8,
                    help="episodes per cell and house (4 cells; default 8: 64 episodes, so that the job's tail, where few "
                         "episodes are left in flight, is a small part of it)")
    ap.add_argument("--max-steps", type=int, default=120, help="cap per episode (keeps the runs short)")
    ap.add_argument("--shared", action="store_true", help="note in the record that other jobs shared the machine")
    ap.add_argument("--out", default="latency", help="name of the record in bench/results/")
    args = ap.parse_args()
    env = {k: v for k, v in os.environ.items() if not k.startswith("FEUDALNAV_")}
    env.update(FEUDALNAV_API_TOKEN=TOKEN, PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1")
    start = cpu_times()
    runs: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp:
        data_dir, logs = Path(tmp) / "data", Path(tmp) / "logs"
        logs.mkdir()
        n_eps = make_data(data_dir, args.houses, args.per_cell)
        env["FEUDALNAV_DATA_DIR"] = str(data_dir)
        print(f"{n_eps} episodes, max {args.max_steps} steps, random agent, images, no shm; "
              f"delay {args.delay_ms:g} ms each way on the {args.link} link(s)", flush=True)
        with api(data_dir, env, logs, args.max_steps) as a:
            warm_up(a, *args.shapes[0])
            for k, p in args.shapes:
                for label, delay in (("direct", None), ("proxy-0ms", 0.0), ("delayed", args.delay_ms / 1000.0)):
                    r = one_run(a, f"{k}x{p}-{label}", k, p, delay, args.link)
                    r["condition"] = label
                    runs.append(r)
                    print(f"K={k} x {p} processes, {label:9}: {r['steps_per_s']:6.1f} steps/s ({r['steps']} steps, "
                          f"{r['episodes_done']}/{r['episodes']} done, {r['wall_s']:.1f} s, steal {100 * (r['cpu_steal'] or 0):.0f} %)", flush=True)
    summary = []
    for k, p in args.shapes:
        by = {r["condition"]: r for r in runs if (r["concurrency"], r["processes"]) == (k, p)}
        summary.append({"concurrency": k, "processes": p, "in_flight": k * p,
                        "direct_steps_per_s": by["direct"]["steps_per_s"], "proxy_0ms_steps_per_s": by["proxy-0ms"]["steps_per_s"],
                        "delayed_steps_per_s": by["delayed"]["steps_per_s"],
                        "delayed_over_direct": by["delayed"]["steps_per_s"] / by["direct"]["steps_per_s"],
                        "delayed_over_proxy_0ms": by["delayed"]["steps_per_s"] / by["proxy-0ms"]["steps_per_s"]})
    best = max(summary, key=lambda s: s["delayed_steps_per_s"])
    body = {"machine": machine_info(("numpy", "pybullet", "eclipse-zenoh")), "machine_shared_with_other_jobs": args.shared,
            "cpu_steal_whole_run": steal_fraction(start, cpu_times()), "agent": "random", "images": True, "shared_memory": False,
            "episodes": n_eps, "max_steps": args.max_steps, "link": args.link, "delay_ms_each_way": args.delay_ms,
            "round_trip_added_ms": 2 * args.delay_ms * (2 if args.link == "both" else 1), "target_ratio": 0.8,
            "summary": summary, "best_delayed_shape": best, "runs": runs,
            "time_local": time.strftime("%Y-%m-%d %H:%M:%S %Z")}
    path = record(args.out, body)
    print()
    print(f"{'shape K x P':12} {'direct':>8} {'proxy 0':>8} {'delayed':>8} {'ratio':>6} {'vs proxy 0':>10}")
    for s in summary:
        print(f"{str(s['concurrency']) + ' x ' + str(s['processes']):12} {s['direct_steps_per_s']:8.1f} {s['proxy_0ms_steps_per_s']:8.1f} "
              f"{s['delayed_steps_per_s']:8.1f} {s['delayed_over_direct']:6.2f} {s['delayed_over_proxy_0ms']:10.2f}")
    m = body["machine"]
    print(f"machine: {m['cpu']}, {m['cores_usable']} usable cores, load {m['load_average_1min']:.1f}"
          f"{', shared with other jobs' if args.shared else ''}; recorded in {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

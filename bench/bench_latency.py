"""The service's steps/s with a 20 ms round trip on the step path, against no delay (issue 11: keep >= 80 %).

`tc netem` is not available in this kernel, so the delay comes from a TCP proxy (tests/delay_proxy.py) in front of
the api's embedded Zenoh router, holding every chunk 10 ms each way: the agent worker dials the proxy, the sim
worker dials the router, so each step's request and reply (sim -> router -> agent -> router -> sim) cross the
delayed link once each way: 20 ms more per step. `--link both` puts the sim worker behind a second proxy as well
(40 ms more per step; leases and results are delayed too). Shared memory is off in both workers (`--no-shm`), as
between hosts, so every observation crosses the proxy (with it on for the agent worker, Zenoh hands the router's
copy over in shared memory and only ~350 bytes a step would cross).

`--agent` picks what the job evaluates:
- random (default): its compute is ~nothing, so the bus and the sim set the rate and the delay shows in full. It
  ignores images, so the sim workers get `--always-render` to make every step render and carry its RGB-D, as
  FeudalNav's steps do. Default shapes 1x2,3x2,8x2,12x2; records bench/results/latency.json.
- feudalnav: the real agent with its committed default weights (agent_worker/weights; the job has no variant and
  no checkpoint). It is agent-bound (~28 ms of network compute per step, one torch thread: bench/results/
  service.json), so the agent worker's CPU, not the link, should set throughput: the question is whether the service
  keeps >= 80 % of its undelayed rate at 20 ms RTT. It observes every step by itself, so no `--always-render`. Default shape: `feudalnav
  up`'s (services/service_cli.py: one sim worker, `--sim-processes auto` = one runner process per usable core,
  `--concurrency` UP_CONCURRENCY = 3 episodes in flight per runner; 3x2 on this 2-core machine; the sim worker's own
  defaults, sim_worker/service/worker.py, are concurrency 2 x processes 1, which `up` overrides), and the agent worker gets
  `--torch-threads` as `up` gives it (usable cores // (1 agent worker + P runners), at least 1). Before each timed
  job a one-episode job on the same workers loads torch and the weights, so that no timed run pays for them
  (`agent_warm_up_s` in each run). Records bench/results/latency_feudalnav.json.

For each sim worker shape (`--shapes K x P`: K episodes in flight per runner process, P runner processes; `K-M x P`:
K, and up to M while the runner's episodes mostly wait on agent replies and the host has idle CPU, the sim
worker's `--max-concurrency M`, sim_worker/service/slots.py; the record keeps the most in flight each runner reached), three
runs in turn on the same job: straight to the router, through the proxy with no delay (its own cost), and through
it at 10 ms each way. With `--rounds R` each shape runs R such rounds and one more direct run at the end, and each
round's proxied runs are compared with the mean of the direct runs on either side of them (its own and the next
round's): this VM's direct runs drifted from 142 to 202 steps/s within minutes (latency_adaptive_x4_rounds), which one direct run per shape cannot tell from
the link; the summary gives the median of those ratios over the rounds. The shapes take turns within each round,
and with several shapes each one's delayed runs are also set against the fastest shape's direct runs of the same
round (`delayed_over_best_direct`): what the delay leaves of the service's best undelayed throughput, when a shape
that suits a far agent worker (more runner processes) is not the one that is fastest near it. One api stays up;
workers are started per run. `--out` names the record (default latency, or latency_<agent> for another agent).

Each figure comes twice: over the whole job (submit to done), and while the job's episodes still waited in the
queue (`queued_steps_per_s`, service_tree.while_queued; "queued_" keys in the summary), with the tail after the last
lease (`tail_s`). Once the queue is empty fewer episodes than slots are left, each at most one step per round trip,
so a short job's whole-job figure mixes the service's throughput with its tail; `--per-cell 16` (128 episodes)
makes that tail a smaller share.

Run: python bench/bench_latency.py [--agent random|feudalnav] [--shapes 1x2,3x2,8x2,12x2] [--delay-ms 10] [--link agent|both]
     [--rounds 1] [--per-cell 8]
     e.g. python bench/bench_latency.py --agent feudalnav --shapes 3x2,6x2;  python bench/bench_latency.py --shapes 3-12x2;
     python bench/bench_latency.py --shapes 3-12x2,3-12x4 --per-cell 16 --rounds 4 --out latency_queued_final
"""

from __future__ import annotations

import argparse
import asyncio
import os
import re
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from benchlib import cpu_times, idle_fraction, machine_info, record, steal_fraction  # noqa: E402
from service_tree import SPLIT, TOKEN, Api, api, make_data, run_job, start_workers, stop_workers, tree_cpu_s, while_queued  # noqa: E402

from services.cli import usable_cores  # noqa: E402
from services.service_cli import UP_CONCURRENCY  # noqa: E402
from tests.delay_proxy import DelayProxy  # noqa: E402

RANDOM_SHAPES = "1x2,3x2,8x2,12x2"
UP_SHAPE = f"{UP_CONCURRENCY}x{usable_cores()}"  # `feudalnav up`'s default sim worker on this machine


def job_body(agent: str, max_episodes: int | None = None) -> dict[str, Any]:
    """The REST job for `agent` with its default options: for FeudalNav no variant and no checkpoint, i.e. the
    committed weights; for random its default stop_probability."""
    body: dict[str, Any] = {"agent": agent, "split": SPLIT}
    if max_episodes is not None:
        body["max_episodes"] = max_episodes
    return body


def worker_args(agent: str, processes: int) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """(sim worker, agent worker) extra arguments. Random ignores images, so its sim workers render and send them
    anyway (--always-render), as for FeudalNav; FeudalNav observes every step by itself, and its agent worker gets
    the torch threads `feudalnav up` gives one agent worker beside `processes` sim runners."""
    if agent == "random":
        return ("--always-render", "--no-shm"), ("--no-shm",)
    threads = max(1, usable_cores() // (1 + processes))
    return ("--no-shm",), ("--no-shm", "--torch-threads", str(threads))


Shape = tuple[int, int, int]  # concurrency K, processes P, max_concurrency M (M == K: fixed)


def parse_shapes(text: str) -> list[Shape]:
    """"3x2,3-12x2" -> [(3, 2, 3), (3, 2, 12)]."""
    out = []
    for part in text.split(","):
        try:
            ks, p = part.lower().split("x")
            k, _, most = ks.partition("-")
            out.append((int(k), int(p), int(most or k)))
        except ValueError:
            raise argparse.ArgumentTypeError(f"a shape is KxP or K-MxP (e.g. 3x2, 3-12x2), got {part!r}") from None
    return out


def shape_of(r: dict[str, Any]) -> Shape:
    """The shape a run was made with."""
    return (r["concurrency"], r["processes"], r["max_concurrency"])


def label(shape: Shape) -> str:
    k, p, most = shape
    return f"{k}x{p}" if most == k else f"{k}-{most}x{p}"


def most_in_flight(log: Path) -> dict[str, int]:
    """The most episodes in flight each runner's slot governor reached, from its log lines."""
    out: dict[str, int] = {}
    for m in re.finditer(r"sim worker (\S+): (\d+) episodes in flight", log.read_text(errors="replace") if log.exists() else ""):
        out[m.group(1)] = max(out.get(m.group(1), 0), int(m.group(2)))
    return out


def proxied(proxies: list[DelayProxy]) -> int:
    return sum(x.stats.upstream_bytes + x.stats.downstream_bytes for x in proxies)


def one_run(a: Api, tag: str, shape: Shape, delay_s: float | None, link: str, agent: str = "random") -> dict[str, Any]:
    """A job of `agent` with the agent worker (and with link 'both' the sim worker) behind a proxy of `delay_s` each
    way, or straight to the router when `delay_s` is None. For an agent other than random, a one-episode job first
    (untimed) loads it in the fresh agent worker."""
    k, p, most = shape
    proxies = [DelayProxy(a.zenoh_port, delay_s).start() for _ in range(2 if link == "both" else 1)] if delay_s is not None else []
    try:
        agent_ep = proxies[0].endpoint if proxies else a.router
        sim_ep = proxies[1].endpoint if len(proxies) > 1 else a.router
        sim_args, agent_args = worker_args(agent, p)
        if most != k:
            sim_args += ("--max-concurrency", str(most))
        start_workers(a, tag, agent_connect=agent_ep, sim_connect=sim_ep, concurrency=k, processes=p,
                      sim_args=sim_args, agent_args=agent_args)

        async def job(body: dict[str, Any]) -> dict[str, Any]:
            async with httpx.AsyncClient(base_url=a.url, timeout=30) as c:
                return await run_job(c, body)

        warm_s = None
        if agent != "random":
            w = asyncio.run(job(job_body(agent, max_episodes=1)))
            if w["state"] != "done":
                raise RuntimeError(f"{agent} warm-up job {w['job_id']} ended {w['state']}; logs in {a.logs}")
            warm_s = w["wall_s"]
        t0, bytes0 = cpu_times(), proxied(proxies)  # the timed job's bytes only, not the warm-up's
        # CPU per step of each process over the timed job (the sim worker with its runners; this process: its
        # polling and the proxies' threads): where a slower run spent its cores, and what it left idle
        who = {"api": a.proc.pid, "sim_worker": a.workers[0].pid, "agent_worker": a.workers[1].pid}
        cpu0, me0 = {name: tree_cpu_s(pid) for name, pid in who.items()}, time.process_time()
        r = asyncio.run(job(job_body(agent)))
        t1 = cpu_times()
        r.update(while_queued(a.data_dir / "feudalnav.sqlite", r["job_id"]))
        cpu = {name: tree_cpu_s(pid) - cpu0[name] for name, pid in who.items()} | {"bench_and_proxies": time.process_time() - me0}
        r["cpu_ms_per_step"] = {name: 1000 * v / max(1, r["steps"]) for name, v in cpu.items()}
        r["host_idle"] = idle_fraction(t0, t1)
        r["agent_warm_up_s"] = warm_s
        r["cpu_steal"] = steal_fraction(t0, t1)
        stop_workers(a)
        r["proxied_bytes"] = proxied(proxies) - bytes0
    finally:
        stop_workers(a)
        for x in proxies:
            x.close()
    r.update(agent=agent, sim_worker_args=list(sim_args), agent_worker_args=list(agent_args),
             concurrency=k, processes=p, max_concurrency=most, in_flight=k * p,
             most_in_flight_per_runner=most_in_flight(a.logs / f"sim-{tag}.log") if most != k else None,
             link=link if proxies else "direct",
             delay_ms_each_way=None if delay_s is None else 1000 * delay_s)
    return r


RATES = {"": "steps_per_s", "queued_": "queued_steps_per_s"}  # whole job; while episodes waited in the queue


def shape_summary(mine: list[dict[str, Any]], shape: Shape) -> dict[str, Any]:
    """One shape's runs (in order): per round, its proxied runs over the mean of the direct runs of that round and
    the next; medians over the rounds (the steps/s figures too). Each figure twice: over the whole job, and
    ("queued_" keys) while its episodes still waited in the queue (service_tree.while_queued)."""
    k, p, most = shape
    out: dict[str, Any] = {"concurrency": k, "processes": p, "max_concurrency": most, "in_flight": k * p,
                           "rounds": sum(1 for r in mine if r["condition"] == "delayed"),
                           "most_in_flight_per_runner": {r["condition"] + f"-{r['round']}": r["most_in_flight_per_runner"] for r in mine},
                           "tail_s": {c: statistics.median(r["tail_s"] for r in mine if r["condition"] == c) for c in ("direct", "delayed")}}
    for pre, rate in RATES.items():
        direct = {r["round"]: r[rate] for r in mine if r["condition"] == "direct"}
        ratios: dict[str, list[float]] = {"delayed": [], "proxy-0ms": []}
        for r in mine:
            if r["condition"] in ratios:
                r[f"{pre}direct_beside_steps_per_s"] = (direct[r["round"]] + direct[r["round"] + 1]) / 2
                ratios[r["condition"]].append(r[rate] / r[f"{pre}direct_beside_steps_per_s"])
        delayed = [r[rate] for r in mine if r["condition"] == "delayed"]
        proxy = [r[rate] for r in mine if r["condition"] == "proxy-0ms"]
        out |= {f"{pre}direct_steps_per_s": statistics.median(direct.values()),
                f"{pre}proxy_0ms_steps_per_s": statistics.median(proxy), f"{pre}delayed_steps_per_s": statistics.median(delayed),
                f"{pre}delayed_over_direct": statistics.median(ratios["delayed"]), f"{pre}delayed_over_direct_rounds": ratios["delayed"],
                f"{pre}proxy_0ms_over_direct_rounds": ratios["proxy-0ms"],
                f"{pre}delayed_over_proxy_0ms": statistics.median(d / x for d, x in zip(delayed, proxy))}
    return out


def over_best_direct(runs: list[dict[str, Any]], s: dict[str, Any], rate: str = "steps_per_s") -> list[float]:
    """Per round, shape `s`'s delayed run over the best, among the shapes, of the mean of the direct runs of that
    round and the next: what the delay leaves of the service's best undelayed throughput, whatever its shape."""
    direct = {(shape_of(r), r["round"]): r[rate] for r in runs if r["condition"] == "direct"}
    shapes = {shape_of(r) for r in runs}
    out = []
    for r in runs:
        if r["condition"] == "delayed" and shape_of(r) == shape_of(s):
            n = r["round"]
            out.append(r[rate] / max((direct[(t, n)] + direct[(t, n + 1)]) / 2 for t in shapes))
    return out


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
    ap.add_argument("--agent", choices=("random", "feudalnav"), default="random",
                    help="agent of the jobs: random (default) or feudalnav with its committed weights")
    ap.add_argument("--shapes", type=parse_shapes, default=None,
                    help=f"sim worker shapes KxP: K episodes per runner process, P runner processes (default: random "
                         f"{RANDOM_SHAPES}; feudalnav {UP_SHAPE}, the `feudalnav up` default here)")
    ap.add_argument("--delay-ms", type=float, default=10.0, help="delay each way (default 10: 20 ms round trip)")
    ap.add_argument("--link", choices=("agent", "both"), default="agent", help="which workers dial through a proxy")
    ap.add_argument("--houses", type=int, default=2)
    ap.add_argument("--per-cell", type=int, default=8,
                    help="episodes per cell and house (4 cells; default 8: 64 episodes, so that the job's tail, where few "
                         "episodes are left in flight, is a small part of it)")
    ap.add_argument("--max-steps", type=int, default=120, help="cap per episode (keeps the runs short)")
    ap.add_argument("--shared", action="store_true", help="note in the record that other jobs shared the machine")
    ap.add_argument("--rounds", type=int, default=1, help="rounds per shape, each compared with the direct runs beside it (default 1)")
    ap.add_argument("--out", default=None, help="name of the record in bench/results/ (default latency, or latency_AGENT)")
    args = ap.parse_args()
    if args.shapes is None:
        args.shapes = parse_shapes(RANDOM_SHAPES if args.agent == "random" else UP_SHAPE)
    if args.out is None:
        args.out = "latency" if args.agent == "random" else f"latency_{args.agent}"
    env = {k: v for k, v in os.environ.items() if not k.startswith("FEUDALNAV_")}
    env.update(FEUDALNAV_API_TOKEN=TOKEN, PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1")
    start = cpu_times()
    runs: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp:
        data_dir, logs = Path(tmp) / "data", Path(tmp) / "logs"
        logs.mkdir()
        n_eps = make_data(data_dir, args.houses, args.per_cell)
        env["FEUDALNAV_DATA_DIR"] = str(data_dir)
        print(f"{n_eps} episodes, max {args.max_steps} steps, {args.agent} agent, images, no shm; "
              f"delay {args.delay_ms:g} ms each way on the {args.link} link(s)", flush=True)
        with api(data_dir, env, logs, args.max_steps) as a:
            warm_up(a, *args.shapes[0][:2])
            # the shapes interleaved within each round, so that every round holds each shape's runs side by side
            conds = (("direct", None), ("proxy-0ms", 0.0), ("delayed", args.delay_ms / 1000.0))
            plan = [(n, shape, cond, delay) for n in range(args.rounds) for shape in args.shapes for cond, delay in conds]
            plan += [(args.rounds, shape, "direct", None) for shape in args.shapes]  # direct runs close the last round
            for n, shape, cond, delay in plan:
                r = one_run(a, f"{label(shape)}-{cond}-{n}", shape, delay, args.link, args.agent)
                r.update(condition=cond, round=n)
                runs.append(r)
                grown = f", most in flight {r['most_in_flight_per_runner']}" if r["most_in_flight_per_runner"] is not None else ""
                cpu = ", ".join(f"{k} {v:.2f}" for k, v in r["cpu_ms_per_step"].items())
                print(f"{label(shape)}, {cond:9}: {r['steps_per_s']:6.1f} steps/s, {r['queued_steps_per_s']:6.1f} while queued, "
                      f"tail {r['tail_s']:.1f} s ({r['steps']} steps, "
                      f"{r['episodes_done']}/{r['episodes']} done, {r['wall_s']:.1f} s, steal {100 * (r['cpu_steal'] or 0):.0f} %{grown}; "
                      f"CPU ms/step: {cpu}; host idle {100 * (r['host_idle'] or 0):.0f} %)", flush=True)
    summary = [shape_summary([r for r in runs if shape_of(r) == shape], shape) for shape in args.shapes]
    best = max(summary, key=lambda s: s["delayed_steps_per_s"])
    if len(args.shapes) > 1:
        for s_ in summary:  # each shape's delayed runs against the fastest shape's direct runs of the same round
            for pre, rate in RATES.items():
                s_[f"{pre}delayed_over_best_direct_rounds"] = over_best_direct(runs, s_, rate)
                s_[f"{pre}delayed_over_best_direct"] = statistics.median(s_[f"{pre}delayed_over_best_direct_rounds"])
    body = {"machine": machine_info(("numpy", "pybullet", "eclipse-zenoh")), "machine_shared_with_other_jobs": args.shared,
            "cpu_steal_whole_run": steal_fraction(start, cpu_times()), "agent": args.agent,
            "job": job_body(args.agent), "always_render": args.agent == "random", "images": True, "shared_memory": False,
            "episodes": n_eps, "max_steps": args.max_steps, "link": args.link, "delay_ms_each_way": args.delay_ms,
            "round_trip_added_ms": 2 * args.delay_ms * (2 if args.link == "both" else 1), "target_ratio": 0.8,
            "rounds": args.rounds, "summary": summary, "best_delayed_shape": best, "runs": runs,
            "time_local": time.strftime("%Y-%m-%d %H:%M:%S %Z")}
    path = record(args.out, body)
    print()
    for pre, what in (("", "whole job"), ("queued_", "while episodes waited in the queue")):
        print(f"steps/s, {what}:")
        print(f"{'shape K x P':12} {'direct':>8} {'proxy 0':>8} {'delayed':>8} {'ratio':>6} {'vs proxy 0':>10} {'vs best direct':>14}")
        for s in summary:
            best_key = f"{pre}delayed_over_best_direct"
            vs_best = f"{s[best_key]:14.2f}" if best_key in s else f"{'-':>14}"
            print(f"{label((s['concurrency'], s['processes'], s['max_concurrency'])):12} {s[pre + 'direct_steps_per_s']:8.1f} "
                  f"{s[pre + 'proxy_0ms_steps_per_s']:8.1f} {s[pre + 'delayed_steps_per_s']:8.1f} {s[pre + 'delayed_over_direct']:6.2f} "
                  f"{s[pre + 'delayed_over_proxy_0ms']:10.2f} {vs_best}")
    m = body["machine"]
    print(f"machine: {m['cpu']}, {m['cores_usable']} usable cores, load {m['load_average_1min']:.1f}"
          f"{', shared with other jobs' if args.shared else ''}; recorded in {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

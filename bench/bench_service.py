"""The distributed service against the in-process loop, the bus's own cost per step, stage rates, scaling.

All measured in one run, on the same generated episodes and the same agent (random: its compute is ~nothing,
so the agent worker's time is the bus's), at the renderer's default resolution unless --width/--height.
The random agent ignores images, and the episode loop then skips rendering; to measure the service as an image
agent (FeudalNav) uses it, the main figures make every step render and carry its RGB-D ("images": the
in-process agent declares that it observes images, the sim workers run with --always-render). One pair of runs
without images shows the bus alone against a loop that does almost nothing.
- in-process: sim_worker.evaluation.loop.run_episode over the episodes in order (render, act, step) -> steps/s;
- stage rates alone: sim (render + step, no agent) and agent (act on a fixed observation) steps/s;
- bus cost per step: RemoteAgent round trip to an agent worker process through a router process, minus the
  agent's own compute, median and p90, at the default resolution and at 640x480;
- service: `feudalnav api` (embedded router) + agent worker + sim worker(s) as processes, job submitted over
  REST, steps/s from submit to done; ratio to the in-process loop; scaling with sim workers x concurrency;
- pipelining: the same with an agent that spends --agent-compute-ms of CPU per step (a stand-in for a network),
  in process (render + compute in turn) and through the service with 1 sim worker x K = 1, 2, 3 threads;
- --peer (--peer-only: just it): the alternative a user would pick, `feudalnav eval --processes auto`, against
  the service at `feudalnav up`'s defaults, FeudalNav on the same episodes (bench/eval_peer.py; issue 28);
- --feudalnav: the real agent (committed weights): its stage alone at batch sizes 1..4 and beside a sim-stage
  loop on the other core, the in-process loop, and the service in several shapes (threads x runner processes,
  the agent worker's batch cap, a niced sim worker).
Each service run records the CPU steal time of the VM during it (the hypervisor serving other guests), since on a
shared host that, not the code, can dominate a figure. Prints a table; records the machine and figures in
bench/results/service.json (--feudalnav-only reruns just that section and keeps the rest of the file).
Run: python bench/bench_service.py [--houses 2] [--per-cell 2] [--max-steps 200] [--feudalnav]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from benchlib import cpu_times, machine_info, steal_fraction  # noqa: E402
from service_tree import cli, free_port, http, spawn  # noqa: E402

from services import bus  # noqa: E402
from services.agent_registry import make_agent  # noqa: E402
from services.agents import Capabilities  # noqa: E402
from services.episodes import Episode  # noqa: E402
from services.nav_types import Action  # noqa: E402
from services.signals import die_with_parent  # noqa: E402

SPLIT = "bench"
TOKEN = "bench-token-0123456789"


def machine() -> dict[str, Any]:
    return machine_info(("numpy", "pybullet", "eclipse-zenoh"))


def make_data(data_dir: Path, houses: int, per_cell: int) -> list[Episode]:
    from sim_worker.episodes.splits import make_custom_split

    return make_custom_split(data_dir, SPLIT, houses=houses, per_cell=per_cell, name_prefix="bench", first_seed=500)


# ------------------------------------------------------------------------------------------------ in-process
class ObservingRandom:
    """The random agent, declared as looking at images: the loop renders every step, as for FeudalNav."""

    capabilities = Capabilities(observes=True)

    def __init__(self) -> None:
        self.inner = make_agent("random", {})

    def reset(self, goal: Any, *, seed: int) -> None:
        self.inner.reset(goal, seed=seed)

    def act(self, observation: Any) -> Action:
        return self.inner.act(observation)


def in_process(data_dir: Path, episodes: list[Episode], width: int | None, height: int | None, max_steps: int, images: bool = True,
               compute_ms: float = 0.0, agent_name: str | None = None) -> dict[str, Any]:
    """The in-process loop (what `feudalnav eval` runs) over the episodes, one after the other."""
    from services.episodes import episode_seed
    from sim_worker.world.env import EnvCache
    from sim_worker.evaluation.loop import run_episode

    cache = EnvCache(data_dir / "houses", width, height, capacity=1)
    t0 = time.perf_counter()
    steps = 0
    try:
        for ep in sorted(episodes, key=lambda e: e.scene_id):
            if agent_name is not None:
                agent = make_agent(agent_name, {})
            else:
                agent = BusyRandom(compute_ms) if compute_ms > 0 else ObservingRandom() if images else make_agent("random", {})
            run = run_episode(cache.env(ep.scene_id), ep, agent, seed=episode_seed(0, ep.key), max_steps=max_steps)
            steps += run.metrics.num_steps
    finally:
        cache.close()
    wall = time.perf_counter() - t0
    return {"episodes": len(episodes), "steps": steps, "wall_s": wall, "steps_per_s": steps / wall, "images": images, "agent_compute_ms": compute_ms}


def stage_rates(data_dir: Path, episodes: list[Episode], width: int | None, height: int | None, n: int = 300) -> dict[str, Any]:
    from sim_worker.world.env import EnvCache

    sim = n / _sim_stage_loop((str(data_dir / "houses"), episodes[0], width, height, n))
    cache = EnvCache(data_dir / "houses", width, height)
    try:
        env = cache.env(episodes[0].scene_id)
        env.reset(episodes[0].start)
        obs = env.observe()
    finally:
        cache.close()
    agent = make_agent("random", {})
    agent.reset(obs, seed=0)
    t0 = time.perf_counter()
    for _ in range(n * 10):
        agent.act(obs)
    act_s = (time.perf_counter() - t0) / (n * 10)
    return {"sim_steps_per_s": sim, "agent_steps_per_s": 1.0 / act_s, "agent_act_ms": 1000 * act_s,
            "resolution": [obs.width, obs.height], "obs_bytes": obs.rgb.nbytes + obs.depth.nbytes}


# ------------------------------------------------------------------------------------------------ processes
def stop(procs: list[subprocess.Popen[bytes]]) -> None:
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    for p in procs:
        try:
            p.wait(timeout=20)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


ROUTER_SCRIPT = """
import signal, sys, threading, zenoh
from services import bus
stop = threading.Event()
signal.signal(signal.SIGTERM, lambda *_: stop.set())
with zenoh.open(bus.router_config([sys.argv[1]])):
    stop.wait()
"""


def bus_cost(obs_sizes: list[tuple[int, int]], env: dict[str, str], logs: Path, n: int = 300) -> list[dict[str, Any]]:
    """RemoteAgent round trips through a router process to an agent worker process."""
    import zenoh

    from services.nav_types import Observation
    from sim_worker.service.worker import RemoteAgent

    ep = f"tcp/127.0.0.1:{free_port()}"
    procs = [spawn([sys.executable, "-c", ROUTER_SCRIPT, ep], logs / "router.log", env)]
    time.sleep(1.0)
    procs.append(spawn(cli("agent-worker", "--connect", ep, "--id", "bench-agent"), logs / "bench-agent.log", env))
    out = []
    try:
        with zenoh.open(bus.client_config([ep])) as session:
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline:  # the worker answers even junk (with an error) once it serves
                if list(session.get(bus.Keys.agent_step("bench-agent", "bench-sim"), payload=b"", timeout=1.0)):
                    break
                time.sleep(0.2)
            rng = np.random.default_rng(0)
            for w, h in obs_sizes:
                frames = [Observation(rng.integers(0, 256, (h, w, 3), dtype=np.uint8), rng.uniform(0, 10, (h, w)).astype(np.float32)) for _ in range(4)]
                for shm in (True, False):
                    agent = RemoteAgent(session, "bench-agent", f"bench-{w}x{h}-{shm}", "random", {}, caller_id="bench-sim", timeout_s=10.0, writer=bus.ShmWriter(enabled=shm))
                    agent.reset(frames[0], seed=0)
                    agent.round_trips.clear()
                    for i in range(n):
                        agent.act(frames[i % 4])
                    agent.end()
                    local = make_agent("random", {})
                    local.reset(frames[0], seed=0)
                    t0 = time.perf_counter()
                    for i in range(n):
                        local.act(frames[i % 4])
                    compute = (time.perf_counter() - t0) / n
                    rt = sorted(agent.round_trips[10:])
                    med, p90 = rt[len(rt) // 2], rt[int(0.9 * len(rt))]
                    out.append({"resolution": [w, h], "payload_bytes": frames[0].rgb.nbytes + frames[0].depth.nbytes, "shared_memory": shm,
                                "round_trip_median_ms": 1000 * med, "round_trip_p90_ms": 1000 * p90, "agent_compute_ms": 1000 * compute,
                                "bus_cost_median_ms": 1000 * (med - compute), "bus_cost_p90_ms": 1000 * (p90 - compute)})
    finally:
        stop(procs)
    return out


BUSY_AGENT_WORKER = """
import signal, sys, threading, zenoh
from agent_worker.serve.worker import AgentServer, AgentWorkerSettings, serve
from services import bus
sys.path.insert(0, sys.argv[4])
from bench_service import BusyRandom
settings = AgentWorkerSettings(connect=[sys.argv[1]], worker_id=sys.argv[2])
stop = threading.Event()
signal.signal(signal.SIGTERM, lambda *_: stop.set())
with zenoh.open(bus.client_config(settings.connect)) as session:
    token = bus.declare_worker_token(session, "agent", settings.worker_id)
    serve(session, settings, stop, AgentServer(factory=lambda name, options: BusyRandom(float(sys.argv[3]), sys.argv[5])))
"""


class BusyRandom(ObservingRandom):
    """The random agent looking at images, plus `compute_ms` of CPU work per step: an agent with a network.

    kind "python": a pure-Python loop, which holds the GIL throughout (the worst case for a Python server);
    kind "native": float32 matrix products in NumPy, which release the GIL while they run, as torch's kernels do.
    """

    def __init__(self, compute_ms: float, kind: str = "native") -> None:
        super().__init__()
        if kind not in ("python", "native"):
            raise ValueError(f"compute kind must be python or native, got {kind!r}")
        self.compute_s, self.kind = compute_ms / 1000.0, kind
        self._a = np.random.default_rng(0).standard_normal((96, 96)).astype(np.float32)

    def act(self, observation: Any) -> Action:
        end = time.perf_counter() + self.compute_s
        acc = 0.0
        while time.perf_counter() < end:
            if self.kind == "native":
                acc += float((self._a @ self._a @ self._a)[0, 0])
            else:
                acc += float(observation.depth[0, 0]) if observation is not None else 0.0
        return self.inner.act(observation)


def _sim_stage_loop(args: tuple[str, Episode, int | None, int | None, int]) -> float:
    """One process's render + step loop (the sim stage alone); returns its wall seconds."""
    houses, episode, width, height, n = args
    from sim_worker.world.env import EnvCache

    cache = EnvCache(Path(houses), width, height)
    try:
        env = cache.env(episode.scene_id)
        env.reset(episode.start)
        rng = np.random.default_rng(0)
        env.observe()
        t0 = time.perf_counter()
        for _ in range(n):
            env.observe()
            env.step(Action(int(rng.integers(1, 4))))
        return time.perf_counter() - t0
    finally:
        cache.close()


def sim_stage_parallel(data_dir: Path, episodes: list[Episode], width: int | None, height: int | None, processes: int,
                       n: int = 300) -> float:
    """Steps/s of `processes` sim-stage loops at once (spawned processes, each on its own house client)."""
    import multiprocessing

    with multiprocessing.get_context("spawn").Pool(processes, initializer=die_with_parent, initargs=(os.getpid(),)) as pool:
        walls = pool.map(_sim_stage_loop, [(str(data_dir / "houses"), episodes[0], width, height, n)] * processes)
    return processes * n / max(walls)


def service_run(data_dir: Path, env: dict[str, str], logs: Path, sims: int, concurrency: int, agents: int,
                width: int | None, height: int | None, max_steps: int, images: bool = True, compute_ms: float = 0.0,
                processes: int = 1, compute_kind: str = "native", agent_name: str = "random",
                max_episodes: int | None = None, agent_args: list[str] | None = None,
                sim_args: list[str] | None = None) -> dict[str, Any]:
    times0 = cpu_times()
    port, zport = free_port(), free_port()
    ep = f"tcp/127.0.0.1:{zport}"
    camera = [*(["--width", str(width)] if width else []), *(["--height", str(height)] if height else [])]
    procs = [spawn(cli("api", "--data-dir", str(data_dir), "--port", str(port), "--listen", ep, "--max-steps", str(max_steps), *camera),
                   logs / f"api-{sims}x{concurrency}.log", env)]
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                if http().get(f"{url}/health", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError("api did not start")
            time.sleep(0.2)
        for i in range(agents):
            argv = ([sys.executable, "-c", BUSY_AGENT_WORKER, ep, f"a{i}", str(compute_ms), str(Path(__file__).resolve().parent), compute_kind]
                    if compute_ms > 0 else cli("agent-worker", "--connect", ep, "--id", f"a{i}", *(agent_args or [])))
            procs.append(spawn(argv, logs / f"agent{i}-{sims}x{concurrency}.log", env))
        for i in range(sims):
            procs.append(spawn(cli("sim-worker", "--connect", ep, "--id", f"s{i}", "--data-dir", str(data_dir), "--concurrency", str(concurrency),
                                   "--processes", str(processes), *(["--always-render"] if images else []), *(sim_args or [])),
                               logs / f"sim{i}-{sims}x{concurrency}p{processes}.log", env))
        headers = {"Authorization": f"Bearer {TOKEN}"}
        with httpx.Client(base_url=url, timeout=30, headers=headers) as c:
            deadline = time.monotonic() + 60
            while sum(1 for w in c.get("/workers").json() if w["alive"]) < sims * processes + agents:  # workers up (houses load lazily)
                if time.monotonic() > deadline:
                    raise RuntimeError("workers did not come up")
                time.sleep(0.2)
            t0 = time.perf_counter()
            body: dict[str, Any] = {"agent": agent_name, "split": SPLIT}
            if max_episodes:
                body["max_episodes"] = max_episodes
            job = c.post("/jobs", json=body).json()
            while True:
                state = c.get(f"/jobs/{job['id']}").json()
                if state["state"] in ("done", "failed", "cancelled"):
                    break
                time.sleep(0.1)
            wall = time.perf_counter() - t0
            rows, offset = [], 0
            while offset is not None:
                page = c.get(f"/jobs/{job['id']}/episodes", params={"limit": 100, "offset": offset}).json()
                rows.extend(page["items"])
                offset = page["next_offset"]
            steps = 0
            for r in rows:
                steps += int(c.get(f"/episodes/{r['id']}").json()["metrics"]["num_steps"])
        return {"agent": agent_name, "sim_workers": sims, "concurrency": concurrency, "processes": processes, "agent_workers": agents, "images": images, "agent_compute_ms": compute_ms,
                "compute_kind": compute_kind if compute_ms > 0 else None, "state": state["state"],
                "episodes": len(rows), "steps": steps, "wall_s": wall, "steps_per_s": steps / wall,
                "cpu_steal": steal_fraction(times0, cpu_times())}
    finally:
        stop(procs)


def feudalnav_stage_ms(streams: list[tuple[Any, list[Any]]], batch: int) -> float:
    """The FeudalNav agent stage alone (no bus, nothing else running), one torch thread: ms per step of
    act_batch over groups of `batch` episodes (batch 1 = the agent's act, one step at a time)."""
    import torch

    from agent_worker.feudalnav.agent import act_batch, make_agent

    torch.set_num_threads(1)
    agents = [make_agent() for _ in streams]
    for a, (goal, _) in zip(agents, streams):
        a.reset(goal, seed=0)
    act_batch(agents[:1], [streams[0][1][0]])  # warm-up
    n = len(streams[0][1])
    t0 = time.perf_counter()
    for t in range(n):
        for g in range(0, len(agents), batch):
            act_batch(agents[g : g + batch], [views[t] for _, views in streams[g : g + batch]])
    return 1000 * (time.perf_counter() - t0) / (n * len(agents))


def feudalnav_stage_beside_sim_ms(data_dir: Path, eps: list[Episode], width: int | None, height: int | None,
                                  streams: list[tuple[Any, list[Any]]]) -> float:
    """The agent stage (batch 1) while a sim-stage loop renders in another process: what two busy cores cost each
    other on this machine (shared caches, memory bandwidth, or vCPUs that are one physical core's threads)."""
    import multiprocessing

    with multiprocessing.get_context("spawn").Pool(1, initializer=die_with_parent, initargs=(os.getpid(),)) as pool:
        pending = pool.apply_async(_sim_stage_loop, ((str(data_dir / "houses"), eps[0], width, height, 100_000),))
        time.sleep(3.0)  # the loop is rendering
        ms = feudalnav_stage_ms(streams, 1)
        pool.terminate()
        del pending
    return ms


def feudalnav_pipelining(data_dir: Path, episodes: list[Episode], env: dict[str, str], logs: Path, args: Any,
                         processes: int) -> dict[str, Any]:
    """The real agent: its stage alone, the in-process loop, and the service with one agent worker (which
    batches the episodes in flight, half of them at a time unless --max-batch says otherwise) and one sim worker.

    The shared VM's speed drifts by tens of percent within minutes, so a rate measured minutes away from another
    makes a poor ratio. Each service run is therefore bracketed: the agent stage alone (batch 1, and at the batch
    the run's worker uses) just before and just after it, and the run's ratio is to the mean of the two; the
    in-process loop runs beside the best shape the same way. Figures: per shape, the median over --repeats turns."""
    from statistics import median

    from bench_feudalnav import walk_views

    eps = sorted(episodes, key=lambda e: e.key)[: args.feudalnav_episodes]
    cap = args.feudalnav_max_steps
    streams = walk_views(data_dir / "houses", eps, 20)
    # (threads K per runner, runner processes, agent worker --max-batch (0 = auto: half the episodes in flight),
    # sim worker --nice)
    configs = [(1, 1, 0, 0), (2, 1, 0, 0), (2, processes, 0, 0), (3, processes, 0, 0), (2, processes, 64, 0), (2, processes, 0, 10)]

    def batch_of(k: int, p: int, mb: int) -> int:
        return min(mb, k * p) if mb else max(1, (k * p + 1) // 2)

    def stage(batch: int) -> tuple[float, float]:
        """(batch-1 ms, batch ms) per step now."""
        return feudalnav_stage_ms(streams, 1), feudalnav_stage_ms(streams, batch)

    runs: list[dict[str, Any]] = []
    seq_runs: list[dict[str, Any]] = []
    beside: list[float] = []
    for rep in range(args.repeats):
        beside.append(feudalnav_stage_beside_sim_ms(data_dir, eps, args.width, args.height, streams))
        for k, procs, mb, nice in configs:
            b = batch_of(k, procs, mb)
            before = stage(b)
            r = service_run(data_dir, env, logs, 1, k, 1, args.width, args.height, cap, agent_name="feudalnav",
                            processes=procs, max_episodes=len(eps), agent_args=["--max-batch", str(mb)] if mb else [],
                            sim_args=["--nice", str(nice)] if nice else [])
            after = stage(b)
            one_ms, b_ms = (before[0] + after[0]) / 2, (before[1] + after[1]) / 2
            r.update(turn=rep + 1, max_batch=mb, sim_nice=nice, batch=b, agent_step_ms=one_ms, agent_batch_ms=b_ms,
                     over_agent_step=r["steps_per_s"] * one_ms / 1000, over_agent_at_batch=r["steps_per_s"] * b_ms / 1000)
            runs.append(r)
            print(f"turn {rep + 1}: feudalnav service 1 sim x{k} x{procs}p max-batch {mb or 'auto'} nice {nice}: "
                  f"{r['steps_per_s']:.1f} steps/s = {r['over_agent_step']:.2f} of the agent step alone ({one_ms:.1f} ms around it), "
                  f"{r['over_agent_at_batch']:.2f} of the agent alone at batch {b} ({b_ms:.1f} ms/step); "
                  f"cpu steal {100 * (r['cpu_steal'] or 0):.0f} %", flush=True)
        # the in-process loop, bracketed by the turn's best shape
        best_k, best_p, best_mb, best_nice = max(configs, key=lambda c: next(r["steps_per_s"] for r in runs[::-1] if
                                                                             (r["concurrency"], r["processes"], r["max_batch"], r["sim_nice"]) == c))
        seq = in_process(data_dir, eps, args.width, args.height, cap, agent_name="feudalnav")
        r = service_run(data_dir, env, logs, 1, best_k, 1, args.width, args.height, cap, agent_name="feudalnav", processes=best_p,
                        max_episodes=len(eps), agent_args=["--max-batch", str(best_mb)] if best_mb else [],
                        sim_args=["--nice", str(best_nice)] if best_nice else [])
        seq.update(turn=rep + 1, service_beside=r["steps_per_s"], service_shape=[best_k, best_p, best_mb, best_nice],
                   service_over_in_process=r["steps_per_s"] / seq["steps_per_s"])
        seq_runs.append(seq)
        print(f"turn {rep + 1}: in-process {seq['steps_per_s']:.1f} steps/s, service 1x{best_k}x{best_p}p right after it "
              f"{r['steps_per_s']:.1f} = {seq['service_over_in_process']:.2f}x; agent beside a sim loop {beside[-1]:.1f} ms/step", flush=True)
    shapes = []
    for c in configs:
        mine = [r for r in runs if (r["concurrency"], r["processes"], r["max_batch"], r["sim_nice"]) == c]
        shapes.append({"concurrency": c[0], "processes": c[1], "max_batch": c[2], "sim_nice": c[3], "batch": mine[0]["batch"],
                       "steps_per_s_median": median(r["steps_per_s"] for r in mine),
                       "over_agent_step_median": median(r["over_agent_step"] for r in mine),
                       "over_agent_at_batch_median": median(r["over_agent_at_batch"] for r in mine)})
    best = max(shapes, key=lambda x: x["over_agent_step_median"])
    sim_stage = stage_rates(data_dir, eps, args.width, args.height)["sim_steps_per_s"]
    out = {"machine": machine(), "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "repeats": args.repeats,
           "episodes": len(eps), "max_steps": cap, "sim_stage_steps_per_s": sim_stage,
           "agent_step_ms_median": median(r["agent_step_ms"] for r in runs),
           "agent_step_ms_beside_sim_median": median(beside),
           "shapes": shapes, "best_shape": best,
           "best_over_agent_step": best["over_agent_step_median"], "best_over_agent_at_batch": best["over_agent_at_batch_median"],
           "service_over_in_process_median": median(x["service_over_in_process"] for x in seq_runs),
           "raw": {"service": runs, "in_process": seq_runs, "beside_sim_ms": beside}}
    print(f"feudalnav (medians over {args.repeats} turns): best shape 1x{best['concurrency']}x{best['processes']}p "
          f"max-batch {best['max_batch'] or 'auto'}: {best['steps_per_s_median']:.1f} steps/s = {best['over_agent_step_median']:.2f} of the "
          f"agent step alone, {best['over_agent_at_batch_median']:.2f} of the agent alone at batch {best['batch']}; "
          f"{out['service_over_in_process_median']:.2f}x the in-process loop; agent step {out['agent_step_ms_median']:.1f} ms alone, "
          f"{out['agent_step_ms_beside_sim_median']:.1f} ms beside a sim loop; sim stage {sim_stage:.0f} steps/s", flush=True)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--houses", type=int, default=2)
    ap.add_argument("--per-cell", type=int, default=2)
    ap.add_argument("--max-steps", type=int, default=200, help="cap per episode (keeps the run short)")
    ap.add_argument("--agent-compute-ms", type=float, default=15.0, help="CPU time per step of the pipelining agent")
    ap.add_argument("--feudalnav", action="store_true", help="also pipeline the real FeudalNav agent (committed weights)")
    ap.add_argument("--feudalnav-only", action="store_true",
                    help="run only the FeudalNav section and replace it in --out (the other sections are kept as recorded)")
    ap.add_argument("--feudalnav-episodes", type=int, default=8, help="episodes of the FeudalNav runs")
    ap.add_argument("--feudalnav-max-steps", type=int, default=100, help="step cap of the FeudalNav runs")
    ap.add_argument("--peer", action="store_true", help="also time the alternative a user would pick (bench/eval_peer.py): "
                    "feudalnav eval --processes auto against the service at feudalnav up's defaults, FeudalNav")
    ap.add_argument("--peer-only", action="store_true", help="run only that comparison and replace it in --out")
    ap.add_argument("--peer-rounds", type=int, default=3, help="turns of eval --processes auto against the service")
    ap.add_argument("--processes", type=int, default=2, help="runner processes of the multi-process sim worker runs")
    ap.add_argument("--repeats", type=int, default=2, help="turns of each measurement; the best counts")
    ap.add_argument("--width", type=int)
    ap.add_argument("--height", type=int)
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "service.json")
    args = ap.parse_args()
    env = {k: v for k, v in os.environ.items() if not k.startswith("FEUDALNAV_")}
    env.update(FEUDALNAV_API_TOKEN=TOKEN, PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1")
    times_start = cpu_times()
    with tempfile.TemporaryDirectory() as tmp:
        data_dir, logs = Path(tmp) / "data", Path(tmp) / "logs"
        logs.mkdir()
        episodes = make_data(data_dir, args.houses, args.per_cell)
        env["FEUDALNAV_DATA_DIR"] = str(data_dir)
        if args.peer_only:
            from eval_peer import peer_comparison

            record = json.loads(args.out.read_text()) if args.out.is_file() else {}
            record["peer"] = {"machine": machine(), **peer_comparison(data_dir, env, logs, TOKEN, args.peer_rounds)}
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(json.dumps(record, indent=2) + "\n")
            print(f"recorded the peer section in {args.out}")
            return 0
        if args.feudalnav_only:
            record = json.loads(args.out.read_text()) if args.out.is_file() else {}
            record["feudalnav"] = feudalnav_pipelining(data_dir, episodes, env, logs, args, args.processes)
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(json.dumps(record, indent=2) + "\n")
            print(f"recorded the feudalnav section in {args.out}")
            return 0
        print(f"{len(episodes)} episodes, max {args.max_steps} steps, agent random", flush=True)
        # The machine may be shared: the stages, the in-process loop and the service are measured in turns,
        # `--repeats` times, and each figure is the best of its turns (the run least disturbed by others).
        P = args.processes
        stage_runs, par_runs, seq_runs, runs = [], [], [], []
        costs: list[dict[str, Any]] = []
        for rep in range(args.repeats):
            stage_runs.append(stage_rates(data_dir, episodes, args.width, args.height))
            par_runs.append(sim_stage_parallel(data_dir, episodes, args.width, args.height, P))
            seq_runs.append(in_process(data_dir, episodes, args.width, args.height, args.max_steps))
            runs.append(service_run(data_dir, env, logs, 1, 2, 1, args.width, args.height, args.max_steps))
            runs.append(service_run(data_dir, env, logs, 1, 1, 1, args.width, args.height, args.max_steps, processes=P))
            print(f"turn {rep + 1}: sim stage {stage_runs[-1]['sim_steps_per_s']:.0f} (x{P} processes {par_runs[-1]:.0f}), "
                  f"in-process {seq_runs[-1]['steps_per_s']:.0f}, service 1x2 {runs[-2]['steps_per_s']:.0f}, "
                  f"1x1 x{P} processes {runs[-1]['steps_per_s']:.0f} steps/s", flush=True)
        stages = max(stage_runs, key=lambda r: r["sim_steps_per_s"])
        sim_parallel = max(par_runs)
        sequential = max(seq_runs, key=lambda r: r["steps_per_s"])
        for _ in range(args.repeats):
            costs.append(bus_cost([tuple(stages["resolution"]), (640, 480)], env, logs))
        costs = [min((c[i] for c in costs), key=lambda x: x["bus_cost_median_ms"]) for i in range(len(costs[0]))]
        for sims, k, procs in ((1, 1, 1), (1, 4, 1), (2, 2, 1), (1, 2, P)):
            r = service_run(data_dir, env, logs, sims, k, 1, args.width, args.height, args.max_steps, processes=procs)
            runs.append(r)
            print(f"service {sims} sim x {k} threads x {procs} processes: {r['steps_per_s']:.0f} steps/s ({r['state']})", flush=True)
        ms = args.agent_compute_ms
        pipe_runs = [service_run(data_dir, env, logs, 1, k, 1, args.width, args.height, args.max_steps, compute_ms=ms, processes=procs)
                     for k, procs in ((1, 1), (2, 1), (3, 1), (2, P))]
        pipe_runs.append(service_run(data_dir, env, logs, 1, 2, 1, args.width, args.height, args.max_steps, compute_ms=ms,
                                     processes=P, sim_args=["--nice", "10"]))
        pipe_runs[-1]["sim_nice"] = 10
        pipe_runs.append(service_run(data_dir, env, logs, 1, 2, 1, args.width, args.height, args.max_steps, compute_ms=ms,
                                     processes=P, compute_kind="python"))
        pipelining = {"agent_compute_ms": ms, "agent_stage_steps_per_s": 1000.0 / ms, "sim_stage_steps_per_s": stages["sim_steps_per_s"],
                      "in_process": max((in_process(data_dir, episodes, args.width, args.height, args.max_steps, compute_ms=ms) for _ in range(args.repeats)),
                                        key=lambda r: r["steps_per_s"]),
                      "service": pipe_runs}
        native = [r for r in pipe_runs if r["compute_kind"] == "native"]
        print(f"pipelining, agent {ms:g} ms/step: in-process {pipelining['in_process']['steps_per_s']:.0f}, service "
              + ", ".join(f"1x{r['concurrency']}p{r['processes']}{' nice' if r.get('sim_nice') else ''} {r['compute_kind']} {r['steps_per_s']:.0f}"
                          for r in pipe_runs) + " steps/s", flush=True)
        feudalnav = None
        if args.feudalnav:
            feudalnav = feudalnav_pipelining(data_dir, episodes, env, logs, args, P)
        peer = None
        if args.peer:
            from eval_peer import peer_comparison

            peer = peer_comparison(data_dir, env, logs, TOKEN, args.peer_rounds)
        no_images = {"in_process": in_process(data_dir, episodes, args.width, args.height, args.max_steps, images=False),
                     "service_1x2": service_run(data_dir, env, logs, 1, 2, 1, args.width, args.height, args.max_steps, images=False)}
    raw = {"stages": stage_runs, "sim_stage_parallel": par_runs, "in_process": seq_runs, "service": list(runs)}
    best: dict[tuple[int, int, int], dict[str, Any]] = {}
    for r in runs:
        key = (r["sim_workers"], r["concurrency"], r["processes"])
        if key not in best or r["steps_per_s"] > best[key]["steps_per_s"]:
            best[key] = r
    runs = [best[k] for k in sorted(best)]
    slower_stage = min(stages["sim_steps_per_s"], stages["agent_steps_per_s"])
    best_run = max(runs, key=lambda r: r["steps_per_s"])
    one_by_two = best[(1, 2, 1)]
    one_proc_p = best[(1, 1, P)]
    slower_pipe = min(pipelining["agent_stage_steps_per_s"], pipelining["sim_stage_steps_per_s"])
    summary = {
        "service_over_in_process_1x2": one_by_two["steps_per_s"] / sequential["steps_per_s"],
        "service_1x2_over_slower_stage": one_by_two["steps_per_s"] / slower_stage,
        f"service_1x1_{P}processes_over_slower_stage": one_proc_p["steps_per_s"] / slower_stage,
        f"service_1x1_{P}processes_over_sim_stage_{P}processes": one_proc_p["steps_per_s"] / sim_parallel,
        f"service_1x1_{P}processes_over_in_process": one_proc_p["steps_per_s"] / sequential["steps_per_s"],
        "best_service_over_in_process": best_run["steps_per_s"] / sequential["steps_per_s"],
        "best_service_config": [best_run["sim_workers"], best_run["concurrency"], best_run["processes"]],
        "pipelined_best_over_slower_stage": max(r["steps_per_s"] for r in native) / slower_pipe,
        "pipelined_best_over_in_process": max(r["steps_per_s"] for r in native) / pipelining["in_process"]["steps_per_s"],
        "pipelined_python_compute_over_slower_stage": pipe_runs[-1]["steps_per_s"] / slower_pipe,
        "bus_cost_median_ms_default_resolution_shm": next(c["bus_cost_median_ms"] for c in costs if c["resolution"] == stages["resolution"] and c["shared_memory"]),
    }
    record = {"machine": machine(), "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
              "cpu_steal_whole_run": steal_fraction(times_start, cpu_times()), "episodes": len(episodes),
              "max_steps": args.max_steps, "agent": "random", "stages": stages, f"sim_stage_{P}_processes_steps_per_s": sim_parallel,
              "in_process": sequential, "bus_cost": costs,
              "service": runs, "no_images": no_images, "pipelining": pipelining, "feudalnav": feudalnav, "peer": peer, "summary": summary,
              "repeats": args.repeats, "raw": raw}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(record, indent=2) + "\n")

    print()
    print(f"{'measure':48} {'value':>12}")
    print("-" * 61)
    print(f"{'sim stage alone (steps/s)':48} {stages['sim_steps_per_s']:12.1f}")
    print(f"{'sim stage alone, ' + str(P) + ' processes (steps/s)':48} {sim_parallel:12.1f}")
    print(f"{'agent stage alone (steps/s)':48} {stages['agent_steps_per_s']:12.1f}")
    print(f"{'in-process loop, images (steps/s)':48} {sequential['steps_per_s']:12.1f}")
    for c in costs:
        label = f"bus cost/step {c['resolution'][0]}x{c['resolution'][1]} shm={'on' if c['shared_memory'] else 'off'} (ms, med/p90)"
        print(f"{label:48} {c['bus_cost_median_ms']:6.2f}/{c['bus_cost_p90_ms']:5.2f}")
    for r in runs:
        label = f"service {r['sim_workers']} sim x{r['concurrency']} x{r['processes']}p, {r['agent_workers']} agent (steps/s)"
        print(f"{label:48} {r['steps_per_s']:12.1f}")
    print(f"{'pipelining: agent ' + format(ms, 'g') + ' ms/step, stage (steps/s)':48} {pipelining['agent_stage_steps_per_s']:12.1f}")
    print(f"{'pipelining: in-process loop (steps/s)':48} {pipelining['in_process']['steps_per_s']:12.1f}")
    for r in pipelining["service"]:
        label = (f"pipelining: service 1 sim x{r['concurrency']} x{r['processes']}p{' nice ' + str(r['sim_nice']) if r.get('sim_nice') else ''}, "
                 f"{r['compute_kind']} (steps/s)")
        print(f"{label:48} {r['steps_per_s']:12.1f}")
    print(f"{'in-process loop, no images (steps/s)':48} {no_images['in_process']['steps_per_s']:12.1f}")
    print(f"{'service 1 sim x2, no images (steps/s)':48} {no_images['service_1x2']['steps_per_s']:12.1f}")
    for k, v in summary.items():
        print(f"{k:48} {v!s:>12}" if isinstance(v, list) else f"{k:48} {v:12.2f}")
    print(f"machine: {record['machine']['cpu']}, {record['machine']['cores_usable']} usable cores, load {record['machine']['load_average_1min']:.1f}, "
          f"cpu steal over the run {100 * (record['cpu_steal_whole_run'] or 0):.0f} %")
    print(f"recorded in {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""The step overhead of an agent worker written from docs/protocol.md (examples/remote_agent/server.py: zenoh and
numpy only, run where feudalnav cannot be imported) against the project's own agent worker serving the same policy.

Both serve `depth_walker` (examples/remote_agent/policy.py) to one sim worker on the same generated split, with the
same job (seed, options), so both runs make the same steps; the figure is the wall time per step of each, and their
ratio. The two take turns, `--rounds` times, on one api (this VM's speed drifts within minutes: a ratio of runs side
by side, never an absolute time, is the claim); a first, uncounted job warms the sim worker. Records bench/results/remote_agent.json.

    python bench/bench_remote_agent.py [--rounds 2] [--houses 2] [--per-cell 2]
"""

from __future__ import annotations

import argparse
import asyncio
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples" / "remote_agent"))
from harness import isolated_argv  # noqa: E402
from benchlib import machine_info, record  # noqa: E402
from service_tree import HEADERS, SPLIT, TOKEN, api, cli, http, make_data, run_job, spawn, stop  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "remote_agent"

# the project's agent worker (agent_worker.serve.worker.serve) with the example's policy registered as depth_walker
BUILTIN = """
import sys, threading, signal, zenoh
sys.path.insert(0, {example!r})
from harness import SPEC
from services import agent_registry, bus
from services.agent_registry import Registry, agents
from agent_worker.serve.worker import AgentWorkerSettings, serve

reg = Registry({{**agents(), "depth_walker": SPEC}})
agent_registry.registry = lambda: reg
settings = AgentWorkerSettings(connect=[{connect!r}], worker_id={worker!r}, agents=["depth_walker"])
stop = threading.Event()
signal.signal(signal.SIGTERM, lambda *_: stop.set())
with zenoh.open(bus.client_config(settings.connect)) as session:
    serve(session, settings, stop, declare_token=True)
"""


def wait_served(url: str, worker: str, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        agents = http().get(f"{url}/agents", timeout=5).json()
        if any(a["name"] == "depth_walker" and worker in a["served_by"] for a in agents):
            return
        time.sleep(0.2)
    raise RuntimeError(f"{worker} never offered depth_walker")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--houses", type=int, default=2)
    parser.add_argument("--per-cell", type=int, default=2)
    parser.add_argument("--concurrency", type=int, default=2)
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix="bench-remote-"))
    data, logs = work / "data", work / "logs"
    logs.mkdir(parents=True)
    episodes = make_data(data, args.houses, args.per_cell)
    env = {**{k: v for k, v in os.environ.items() if not k.startswith("FEUDALNAV_")}, "FEUDALNAV_API_TOKEN": TOKEN,
           "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    body = {"agent": "depth_walker", "split": SPLIT, "seed": 1, "variant": {"stop_probability": 0.01}}
    runs: list[dict[str, object]] = []
    with api(data, env, logs, max_steps=500) as a:
        sim = spawn(cli("sim-worker", "--connect", a.router, "--id", "sim-0", "--data-dir", str(data), "--concurrency",
                        str(args.concurrency)), logs / "sim.log", env)
        a.workers.append(sim)
        # round -1 warms the sim worker (house loads, textures) and is not counted
        for rnd in range(-1, args.rounds):
            for kind in ("builtin", "remote") if rnd >= 0 else ("builtin",):
                worker = f"{kind}-{rnd}" if rnd >= 0 else "warm-up"
                if kind == "builtin":
                    argv = [sys.executable, "-c", BUILTIN.format(example=str(EXAMPLE), connect=a.router, worker=worker)]
                else:
                    argv = isolated_argv("--connect", a.router, "--id", worker)
                proc = spawn(argv, logs / f"{worker}.log", env)
                try:
                    wait_served(a.url, worker)

                    async def one() -> dict[str, object]:
                        async with httpx.AsyncClient(base_url=a.url, headers=HEADERS, timeout=60) as client:
                            check = await client.post("/jobs", json={**body, "max_episodes": 1, "priority": -100}, headers=HEADERS)
                            if check.status_code != 201:  # the job would be refused: say why, not a KeyError
                                raise RuntimeError(f"POST /jobs: {check.status_code} {check.text}")
                            await client.delete(f"/jobs/{check.json()['id']}", headers=HEADERS)
                            return await run_job(client, body)

                    result = asyncio.run(one())
                finally:
                    stop([proc])
                if result["state"] != "done":
                    raise RuntimeError(f"{worker}: job ended {result['state']}; logs in {logs}")
                result.update(kind=kind, round=rnd, ms_per_step=1000.0 * float(result["wall_s"]) / max(1, int(result["steps"])))
                if rnd >= 0:
                    runs.append(result)
                print(f"{worker}: {result['steps']} steps in {result['wall_s']:.1f} s = {result['ms_per_step']:.2f} ms/step", flush=True)
    ratios = [float(r["ms_per_step"]) / float(b["ms_per_step"]) for b, r in zip(runs[0::2], runs[1::2])]
    same = len({r["steps"] for r in runs}) == 1
    summary = {"remote_over_builtin_ms_per_step": statistics.median(ratios), "per_round": ratios,
               "same_steps_every_run": same, "episodes": episodes}
    print(f"remote / built-in time per step: {summary['remote_over_builtin_ms_per_step']:.3f} (median of {len(ratios)} rounds: "
          f"{', '.join(f'{x:.3f}' for x in ratios)}); same steps in every run: {same}")
    path = record("remote_agent", {"machine": machine_info(("numpy", "eclipse-zenoh")), "args": vars(args), "runs": runs,
                                   "summary": summary})
    print(f"recorded {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

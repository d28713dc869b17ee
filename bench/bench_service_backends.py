"""The service on each inference backend (issue 27): `feudalnav up` at its defaults, FeudalNav with the committed
weights, every step rendering, the same job with the agent workers on `--agent-backend torch`, `onnx` and
`onnx-int8`, in turns (this VM's speed drifts within minutes: the ratio of each turn is taken side by side, the summary is the median).

Per run: steps/s from submit to done (after a one-episode warm-up job that loads the weights and exports the graphs),
the agent worker's mean batch (its steps / batches, from its own count), and the CPU seconds per step of each part
of the service (api with its router, sim worker with its runner processes, agent worker; /proc), whose sum bounds the
service on this machine: cores / (CPU per step) steps/s if every core did only this work. The service's steps/s as a
fraction of that bound says how much of the machine it leaves idle. (The parts are measured in the running service,
not each alone: what they cost there, contention included.)

Run: python bench/bench_service_backends.py [--houses 2] [--per-cell 2] [--rounds 2] [--backends torch,onnx,onnx-int8]
     python bench/bench_service_backends.py --concurrency 3,4,5,6   (the onnx backend at each `up -k K`)
Records bench/results/service_backends.json (or service_backends_concurrency.json).
"""

from __future__ import annotations

import argparse
import csv
import io
import os
import re
import signal
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any


ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from benchlib import machine_info, record  # noqa: E402
from service_tree import SPLIT, TOKEN, http, make_data, start_up, stop, tree_cpu_s  # noqa: E402

from services.agent_options import INFERENCE_BACKENDS  # noqa: E402

PARTS = ("api", "sim-worker", "agent-worker")


def children(pid: int) -> dict[str, int]:
    """`feudalnav up`'s children by part (their command line names the subcommand)."""
    out = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            if int(stat.read_text().rsplit(")", 1)[1].split()[1]) != pid:
                continue
            argv = (stat.parent / "cmdline").read_bytes().split(b"\0")
        except (OSError, IndexError, ValueError):
            continue
        for part in PARTS:
            if part.encode() in argv:
                out[part] = int(stat.parent.name)
    return out


def cpu(parts: dict[str, int]) -> dict[str, float]:
    return {name: tree_cpu_s(pid) for name, pid in parts.items()}


def run_job(url: str, body: dict[str, Any]) -> tuple[float, int]:
    headers = {"Authorization": f"Bearer {TOKEN}"}
    t0 = time.perf_counter()
    job = http().post(f"{url}/jobs", json=body, headers=headers, timeout=30).json()
    while http().get(f"{url}/jobs/{job['id']}", timeout=30).json()["state"] not in ("done", "failed", "cancelled"):
        time.sleep(0.2)
    wall = time.perf_counter() - t0
    text = http().get(f"{url}/jobs/{job['id']}/results.csv", timeout=30).text
    return wall, sum(int(row["num_steps"]) for row in csv.DictReader(io.StringIO(text)))


def service_run(data: Path, env: dict[str, str], logs: Path, backend: str, tag: str, concurrency: int | None = None) -> dict[str, Any]:
    log = logs / f"up-{tag}.log"
    shape = ["--concurrency", str(concurrency)] if concurrency else []
    proc, url = start_up(data, env, log, TOKEN, "--agent-backend", backend, *shape)
    try:
        run_job(url, {"agent": "feudalnav", "split": SPLIT, "max_episodes": 1})  # weights loaded, graphs exported
        parts = children(proc.pid)
        before = cpu(parts)
        wall, steps = run_job(url, {"agent": "feudalnav", "split": SPLIT})
        after = cpu(parts)
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        stop([proc])
    per_step = {k: (after[k] - before[k]) / steps for k in parts}
    batches = re.findall(r"(\d+) steps in (\d+) batches", log.read_text())
    mean_batch = sum(int(s) for s, _ in batches) / max(1, sum(int(b) for _, b in batches)) if batches else None
    cores = len(os.sched_getaffinity(0))
    bound = cores / sum(per_step.values())
    return {"backend": backend, "concurrency": concurrency, "wall_s": wall, "steps": steps, "steps_per_s": steps / wall, "cpu_s_per_step": per_step,
            "agent_mean_batch": mean_batch, "cpu_bound_steps_per_s": bound, "fraction_of_bound": steps / wall / bound}


def concurrency_turns(data: Path, env: dict[str, str], logs: Path, shapes: list[int], rounds: int, out: str) -> int:
    turns = []
    for turn in range(rounds):
        runs = {k: service_run(data, env, logs, "onnx", f"k{k}-{turn}", concurrency=k) for k in shapes}
        for k, r in runs.items():
            print(f"turn {turn + 1} K={k}: {r['steps_per_s']:.1f} steps/s; mean batch {r['agent_mean_batch'] or float('nan'):.2f}; "
                  f"{r['fraction_of_bound']:.2f} of the CPU bound", flush=True)
        turns.append({str(k): r for k, r in runs.items()})
    summary = {str(k): statistics.median(t[str(k)]["steps_per_s"] for t in turns) for k in shapes}
    path = record(out, {"turns": turns, "median_steps_per_s": summary, "machine": machine_info(("torch", "onnxruntime"))})
    print(f"median steps/s by K: {summary}; recorded {path}")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--houses", type=int, default=2)
    ap.add_argument("--per-cell", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--out", default="service_backends")
    ap.add_argument("--backends", default=",".join(INFERENCE_BACKENDS),
                    help="comma-separated, in turn order; ratios are taken to the first")
    ap.add_argument("--concurrency", default="",
                    help="K,K,...: instead, the onnx backend at each of these episodes in flight per sim runner (`up -k`), "
                         "in turns; recorded as <out>_concurrency")
    args = ap.parse_args()
    shapes = [int(k) for k in args.concurrency.split(",") if k]
    backends = args.backends.split(",")
    if len(backends) < 2 or not set(backends) <= set(INFERENCE_BACKENDS):
        ap.error(f"--backends: two or more of {INFERENCE_BACKENDS}")
    base = backends[0]
    turns: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="bench-backends-") as tmp:
        data, logs = Path(tmp) / "data", Path(tmp) / "logs"
        logs.mkdir(parents=True)
        n = make_data(data, args.houses, args.per_cell)
        env = {k: v for k, v in os.environ.items() if not k.startswith("FEUDALNAV_")}
        print(f"{n} episodes; {len(os.sched_getaffinity(0))} cores", flush=True)
        if shapes:
            return concurrency_turns(data, env, logs, shapes, args.rounds, f"{args.out}_concurrency")
        for turn in range(args.rounds):
            runs = {b: service_run(data, env, logs, b, f"{b}-{turn}") for b in backends}
            for r in runs.values():
                print(f"turn {turn + 1} {r['backend']:5s}: {r['steps_per_s']:.1f} steps/s ({r['steps']} steps, {r['wall_s']:.0f} s); "
                      f"CPU ms/step " + ", ".join(f"{k} {1000 * v:.1f}" for k, v in r["cpu_s_per_step"].items())
                      + f"; mean batch {r['agent_mean_batch'] or float('nan'):.2f}; {r['fraction_of_bound']:.2f} of the CPU bound "
                      f"{r['cpu_bound_steps_per_s']:.1f}", flush=True)
            turns.append({"runs": runs, **{f"{b}_over_{base}": runs[b]["steps_per_s"] / runs[base]["steps_per_s"]
                                           for b in backends[1:]}})
    summary = {**{f"{b}_over_{base}": statistics.median(t[f"{b}_over_{base}"] for t in turns) for b in backends[1:]},
               "per_turn": [{b: t[f"{b}_over_{base}"] for b in backends[1:]} for t in turns],
               "fraction_of_bound": {b: statistics.median(t["runs"][b]["fraction_of_bound"] for t in turns) for b in backends}}
    path = record(args.out, {"turns": turns, "summary": summary, "machine": machine_info(("torch", "onnxruntime", "eclipse-zenoh"))})
    for b in backends[1:]:
        print(f"service {b} / {base}: {summary[f'{b}_over_{base}']:.2f} "
              f"(median of {', '.join(f'{t[b]:.2f}' for t in summary['per_turn'])})")
    print(f"fraction of the CPU bound: {summary['fraction_of_bound']}")
    print(f"recorded {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

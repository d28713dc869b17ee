"""The alternative a user would pick against the service (issue 28), for bench/bench_service.py --peer: on the same
episodes, FeudalNav with the committed weights, every step rendering,

- `feudalnav eval --processes auto` (one process per usable core, each with its share of torch threads), timed as a
  user waits for it: from the command to its table;
- the service at `feudalnav up`'s defaults, the job submitted over REST and timed from submit to done; once cold
  (the agent worker loads torch and the weights at its first episode) and once warm (a service that stays up);
- one process on two threads (a single eval's default on 2 cores) against one;
- two plain `feudalnav eval` processes side by side, each on half of the episodes, against one after the other, with
  one thread each and with two each (a plain eval's default on 2 cores; stopped at 3x the sequential time).

Each figure is steps/s over the same steps (the runs are deterministic: the step counts are checked equal)."""

from __future__ import annotations

import csv
import io
import json
import os
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any


from service_tree import SPLIT, cli, http, start_up, stop


def _steps(out: Path) -> int:
    return sum(int(json.loads(line)["metrics"]["num_steps"]) for line in (out / "results.jsonl").read_text().splitlines())


def eval_run(data_dir: Path, env: dict[str, str], logs: Path, tag: str, *extra: str) -> dict[str, Any]:
    out = logs / f"eval-{tag}"
    argv = cli("eval", "--agent", "feudalnav", "--split", SPLIT, "--subset", "all", "--data-dir", str(data_dir),
               "--no-pictures", "--quiet", "--out", str(out), *extra)
    t0 = time.perf_counter()
    done = subprocess.run(argv, env=env, capture_output=True, text=True, check=False)
    wall = time.perf_counter() - t0
    if done.returncode != 0:
        raise RuntimeError(f"eval {tag} failed: {done.stderr[-2000:]}")
    steps = _steps(out)
    return {"run": tag, "wall_s": wall, "steps": steps, "steps_per_s": steps / wall}


def side_by_side(data_dir: Path, env: dict[str, str], logs: Path, halves: tuple[str, str], *extra: str,
                 give_up_after: float = 3.0) -> dict[str, Any]:
    """Two plain evals at once (the --per-cell halves), against the same two one after the other; the pair is
    stopped once it has taken `give_up_after` times the sequential time (recorded as at least that)."""
    def start(half: str) -> subprocess.Popen[str]:
        out = logs / f"eval-half-{half.replace(':', '_')}"
        argv = cli("eval", "--agent", "feudalnav", "--split", SPLIT, "--subset", "all", "--per-cell", half,
                   "--data-dir", str(data_dir), "--no-pictures", "--quiet", "--out", str(out), *extra)
        return subprocess.Popen(argv, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)

    t0 = time.perf_counter()
    for half in halves:
        proc = start(half)
        if proc.wait() != 0:
            raise RuntimeError(f"eval --per-cell {half} failed: {proc.stderr.read()[-2000:]}")  # type: ignore[union-attr]
    sequential = time.perf_counter() - t0
    t0 = time.perf_counter()
    procs = [start(h) for h in halves]
    gave_up = False
    for proc in procs:
        try:
            rc = proc.wait(timeout=max(1.0, give_up_after * sequential - (time.perf_counter() - t0)))
        except subprocess.TimeoutExpired:
            gave_up = True
            for p in procs:
                p.kill()
                p.wait()
            break
        if rc != 0:
            raise RuntimeError(f"eval side by side failed: {proc.stderr.read()[-2000:]}")  # type: ignore[union-attr]
    together = time.perf_counter() - t0
    return {"options": list(extra), "sequential_s": sequential, "side_by_side_s": together, "gave_up": gave_up,
            "side_by_side_over_sequential": together / sequential}


def up_runs(data_dir: Path, env: dict[str, str], logs: Path, token: str) -> list[dict[str, Any]]:
    """`feudalnav up` at its defaults; the same job twice (cold, then warm)."""
    proc, url = start_up(data_dir, env, logs / "up.log", token)
    headers = {"Authorization": f"Bearer {token}"}
    out = []
    try:
        for tag in ("cold", "warm"):
            t0 = time.perf_counter()
            job = http().post(f"{url}/jobs", json={"agent": "feudalnav", "split": SPLIT}, headers=headers, timeout=30).json()
            while (state := http().get(f"{url}/jobs/{job['id']}", timeout=30).json())["state"] not in ("done", "failed", "cancelled"):
                time.sleep(0.2)
            wall = time.perf_counter() - t0
            text = http().get(f"{url}/jobs/{job['id']}/results.csv", headers=headers, timeout=30).text
            steps = sum(int(row["num_steps"]) for row in csv.DictReader(io.StringIO(text)))
            out.append({"run": f"service {tag}", "state": state["state"], "wall_s": wall, "steps": steps, "steps_per_s": steps / wall})
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        stop([proc])
    return out


def peer_comparison(data_dir: Path, env: dict[str, str], logs: Path, token: str, rounds: int = 3) -> dict[str, Any]:
    """`rounds` turns of (eval --processes auto, the service cold then warm), each turn's ratio side by side, then the
    thread comparisons once. This VM's speed drifts within minutes (two single runs of this comparison gave 1.31 and
    0.86): the summary is the median over the turns."""
    env = {k: v for k, v in env.items() if k not in ("OMP_NUM_THREADS", "MKL_NUM_THREADS")}  # what a user's shell has
    turns = []
    for turn in range(rounds):
        peer_t = eval_run(data_dir, env, logs, f"processes-auto-{turn}", "--processes", "auto")
        service_t = up_runs(data_dir, env, logs, token)
        turns.append({"eval_processes_auto": peer_t, "service": service_t,
                      "service_warm_over_eval_processes_auto": service_t[-1]["steps_per_s"] / peer_t["steps_per_s"],
                      "service_cold_over_eval_processes_auto": service_t[0]["steps_per_s"] / peer_t["steps_per_s"]})
        print(f"turn {turn + 1}: eval --processes auto {peer_t['steps_per_s']:.1f}, service cold {service_t[0]['steps_per_s']:.1f}, "
              f"warm {service_t[-1]['steps_per_s']:.1f} steps/s: {turns[-1]['service_warm_over_eval_processes_auto']:.2f}", flush=True)
    peer, service = turns[-1]["eval_processes_auto"], turns[-1]["service"]
    single = eval_run(data_dir, env, logs, "one-process", "--torch-threads", "1")
    single_2 = eval_run(data_dir, env, logs, "one-process-2-threads", "--torch-threads", "2")
    pair = side_by_side(data_dir, env, logs, ("0:1", "1:2"), "--torch-threads", "1")  # the per-cell halves, one thread each
    pair_2 = side_by_side(data_dir, env, logs, ("0:1", "1:2"), "--torch-threads", "2")
    steps = {r["steps"] for t in turns for r in [t["eval_processes_auto"], *t["service"]]} | {single["steps"], single_2["steps"]}
    warm = service[-1]
    summary = {"service_warm_over_eval_processes_auto": statistics.median(t["service_warm_over_eval_processes_auto"] for t in turns),
               "service_cold_over_eval_processes_auto": statistics.median(t["service_cold_over_eval_processes_auto"] for t in turns),
               "per_turn_warm": [t["service_warm_over_eval_processes_auto"] for t in turns],
               "eval_processes_auto_over_one_process": peer["steps_per_s"] / single["steps_per_s"],
               "one_process_two_threads_over_one": single_2["steps_per_s"] / single["steps_per_s"],
               "same_steps_every_run": len(steps) == 1, **pair,
               "two_threads_each": {k: pair_2[k] for k in ("side_by_side_over_sequential", "gave_up")}}
    print(f"peer: service (warm) / eval --processes auto {summary['service_warm_over_eval_processes_auto']:.2f} (median of "
          f"{rounds} turns: {', '.join(f'{x:.2f}' for x in summary['per_turn_warm'])}); last turn eval --processes auto "
          f"{peer['steps_per_s']:.1f}, one process {single['steps_per_s']:.1f}, service warm {warm['steps_per_s']:.1f} steps/s; two evals side by side / one after the other "
          f"{pair['side_by_side_over_sequential']:.2f} (with two torch threads each "
          f"{'more than ' if pair_2['gave_up'] else ''}{pair_2['side_by_side_over_sequential']:.2f}); one process on two threads / "
          f"one {summary['one_process_two_threads_over_one']:.2f}; same steps: {summary['same_steps_every_run']}", flush=True)
    return {"cores": len(os.sched_getaffinity(0)), "turns": turns, "eval_one_process": single,
            "eval_one_process_two_threads": single_2, "side_by_side": [pair, pair_2], "summary": summary,
            "python": sys.version.split()[0]}

"""Two users of one service (issue 26): alice submits 600 episodes, then bob 12; how long bob waits for his first
result and for his job's end, with fair share (api/scheduler/fair_share.py) against the order of before
(`FEUDALNAV_FAIR_SHARE=false`: priority, then the job served longest ago, whoever owns it), in the same run.

Alice's 600 episodes come in three shapes, each run in both orders:
- `one-job`: one job of 600 episodes;
- `sweep`: six jobs of 100 (a Table 2 row each), as a variant sweep is submitted;
- `priority`: one job of 600 at priority 1 (any priority above bob's 0).
The agent is the random one on an agent worker, episodes capped at 100 steps, every step rendered (`--always-render`:
the sim's cost of an agent that sees), so an episode lasts about a second and the figures are the scheduler's
doing; the sim worker is `feudalnav up`'s shape (one runner process per usable core, UP_CONCURRENCY episodes in
flight each). Bob submits once alice's episodes fill every slot and some have ended; his wait is read
from the api's database (his job's created_at to its first result's created_at, and to its finished_at). Alice's
jobs are cancelled between shapes, and the api restarted between orders, on the same data folder.

Run: python bench/bench_fair_share.py [--alice 600] [--bob 12] [--shapes one-job,sweep,priority]
Records bench/results/fair_share.json.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sqlite3
import subprocess
import sys
import tempfile
import time
from datetime import datetime
from pathlib import Path
from typing import Any

import httpx

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from benchlib import machine_info, record  # noqa: E402
from service_tree import SPLIT, TOKEN, Api, api, cli, make_data, start_workers, stop_workers  # noqa: E402

from services.cli import usable_cores  # noqa: E402
from services.service_cli import UP_CONCURRENCY  # noqa: E402

AGENT, MAX_STEPS = "random", 100  # episodes of up to 100 steps, every step rendered (the sim's cost of a real agent)
SHAPES = {"one-job": [(600, 0)], "sweep": [(100, 0)] * 6, "priority": [(600, 1)]}  # (episodes, priority) per job


def add_user(data: Path, env: dict[str, str], name: str) -> str:
    out = subprocess.run(cli("users", "add", name, "--role", "submitter", "--data-dir", str(data)), env=env, cwd=ROOT,
                         capture_output=True, text=True, check=True)
    return out.stdout.strip()


def job_times(db: Path, job_id: int) -> dict[str, float | None]:
    with contextlib.closing(sqlite3.connect(f"file:{db}?mode=ro", uri=True)) as con:
        created, finished = con.execute("SELECT created_at, finished_at FROM jobs WHERE id = ?", (job_id,)).fetchone()
        first = con.execute("SELECT min(created_at) FROM results WHERE job_id = ?", (job_id,)).fetchone()[0]
    t0 = datetime.fromisoformat(created).timestamp()
    return {"first_result_s": datetime.fromisoformat(first).timestamp() - t0 if first else None,
            "done_s": datetime.fromisoformat(finished).timestamp() - t0 if finished else None}


def leased_by(db: Path, owner: str) -> int:
    with contextlib.closing(sqlite3.connect(f"file:{db}?mode=ro", uri=True)) as con:
        return int(con.execute("SELECT count(*) FROM episode_tasks t JOIN jobs j ON j.id = t.job_id WHERE j.owner = ? AND "
                               "t.state = 'leased'", (owner,)).fetchone()[0])


def results_of(db: Path, owner: str) -> int:
    with contextlib.closing(sqlite3.connect(f"file:{db}?mode=ro", uri=True)) as con:
        return int(con.execute("SELECT count(*) FROM results r JOIN jobs j ON j.id = r.job_id WHERE j.owner = ?", (owner,)).fetchone()[0])


def run_shape(a: Api, shape: str, alice_episodes: int, bob_episodes: int, tokens: dict[str, str], slots: int,
              timeout_s: float) -> dict[str, Any]:
    db = a.data_dir / "feudalnav.sqlite"
    scale = alice_episodes / 600
    alice_jobs = []
    with httpx.Client(base_url=a.url, timeout=30) as c:
        for episodes, priority in SHAPES[shape]:
            r = c.post("/jobs", json={"agent": AGENT, "split": SPLIT, "max_episodes": max(1, round(episodes * scale)),
                                      "priority": priority}, headers={"Authorization": f"Bearer {tokens['alice']}"})
            r.raise_for_status()
            alice_jobs.append(int(r.json()["id"]))
        before = results_of(db, "alice")
        deadline = time.monotonic() + 120
        while (leased_by(db, "alice") < slots or results_of(db, "alice") < before + slots) and time.monotonic() < deadline:
            time.sleep(0.1)  # every slot busy with alice's episodes, and a round of them ended
        r = c.post("/jobs", json={"agent": AGENT, "split": SPLIT, "max_episodes": bob_episodes},
                   headers={"Authorization": f"Bearer {tokens['bob']}"})
        r.raise_for_status()
        bob = int(r.json()["id"])
        deadline = time.monotonic() + timeout_s
        while c.get(f"/jobs/{bob}").json()["state"] not in ("done", "failed", "cancelled") and time.monotonic() < deadline:
            time.sleep(0.1)
        alice_done_while = results_of(db, "alice") - before
        for job_id in alice_jobs:
            c.delete(f"/jobs/{job_id}", headers={"Authorization": f"Bearer {tokens['alice']}"})
        while leased_by(db, "alice") and time.monotonic() < deadline + 60:
            time.sleep(0.1)  # the cancelled leases end before the next shape starts
    out = {"shape": shape, "alice_jobs": len(alice_jobs), "bob_job": bob, **job_times(db, bob),
           "alice_results_until_bob_done": alice_done_while}
    print(f"  {shape:9s} bob's first result after {out['first_result_s'] or float('nan'):6.2f} s, "
          f"done after {out['done_s'] or float('nan'):7.2f} s", flush=True)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--alice", type=int, default=600, help="alice's episodes (each shape scaled to it)")
    ap.add_argument("--bob", type=int, default=12)
    ap.add_argument("--shapes", default=",".join(SHAPES))
    ap.add_argument("--timeout", type=float, default=900.0, help="longest wait for bob's job, per shape and order")
    ap.add_argument("--out", default="fair_share")
    args = ap.parse_args()
    shapes = [s for s in args.shapes.split(",") if s]
    unknown = [s for s in shapes if s not in SHAPES]
    if unknown:
        ap.error(f"--shapes: unknown {unknown}; choose from {list(SHAPES)}")
    processes = usable_cores()
    slots = processes * UP_CONCURRENCY
    runs: dict[str, list[dict[str, Any]]] = {}
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="bench-fair-") as tmp:
        data, logs = Path(tmp) / "data", Path(tmp) / "logs"
        logs.mkdir(parents=True)
        per_cell = -(-args.alice // 6)
        n = make_data(data, houses=2, per_cell=per_cell)
        print(f"{n} episodes generated; {slots} slots ({processes} runner processes x {UP_CONCURRENCY})", flush=True)
        base = {k: v for k, v in os.environ.items() if not k.startswith("FEUDALNAV_")}
        base.update(FEUDALNAV_API_TOKEN=TOKEN, FEUDALNAV_DATA_DIR=str(data), OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
        tokens = {name: add_user(data, base, name) for name in ("alice", "bob")}
        for order, fair in (("fair_share", "true"), ("before", "false")):
            print(f"{order}:", flush=True)
            env = {**base, "FEUDALNAV_FAIR_SHARE": fair}
            with api(data, env, logs, max_steps=MAX_STEPS) as a:
                start_workers(a, order, agent_connect=a.router, sim_connect=a.router, concurrency=UP_CONCURRENCY,
                              processes=processes, sim_args=("--always-render",))
                runs[order] = [run_shape(a, s, args.alice, args.bob, tokens, slots, args.timeout) for s in shapes]
                stop_workers(a)
    summary = {}
    for i, shape in enumerate(shapes):
        fair, before = runs["fair_share"][i], runs["before"][i]
        summary[shape] = {
            "first_result_s": {"fair_share": fair["first_result_s"], "before": before["first_result_s"]},
            "done_s": {"fair_share": fair["done_s"], "before": before["done_s"]},
            "done_before_over_fair": (before["done_s"] / fair["done_s"]) if fair["done_s"] and before["done_s"] else None,
        }
    body = {"alice_episodes": args.alice, "bob_episodes": args.bob, "slots": slots, "runs": runs, "summary": summary,
            "wall_s": time.perf_counter() - t0, "machine": machine_info()}
    path = record(args.out, body)
    for shape, s in summary.items():
        print(f"{shape:9s} bob done after {s['done_s']['fair_share']:.1f} s with fair share, "
              f"{s['done_s']['before'] or float('nan'):.1f} s in the order of before")
    print(f"recorded {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""SQLite under crashes: the api SIGKILLed during a burst of result writes, restarted on the same data dir.

A random-agent job with many short episodes (40 steps: results come in bursts) runs on a sim worker with two runner
processes; each round waits for a fresh result to be stored, SIGKILLs the api, reads what the file holds, and
restarts the api. After each restart `PRAGMA integrity_check` is "ok", the journal is WAL, every result stored
before the kill is still there (count and ids never decrease) and no episode has two results; at the end every job
is done with exactly one result per episode (a small job is submitted whenever the last one runs out of episodes
before the last kill).

The issue asks for 20 kills, which is the default here;
FEUDALNAV_DB_CRASH_ROUNDS sets another number (e.g. 3 for a quick run, 100 for a soak).
"""

from __future__ import annotations

import os
import signal
import sqlite3
import time
from pathlib import Path

import pytest

from services.db import DATABASE_FILE_NAME
from tests.test_service_support import Service, make_data

pytestmark = pytest.mark.slow

ROUNDS = int(os.environ.get("FEUDALNAV_DB_CRASH_ROUNDS", "20"))
API_ARGS = ("--max-steps", "40")
EXTRA_EPISODES = 6  # a job submitted when the last one ran out before the last kill: small, so the end waits little


def read_db(path: Path) -> tuple[str, str, dict[int, tuple[int, str]], list[tuple]]:
    """integrity_check, journal_mode, {result id: (job, episode key)}, episodes with more than one result."""
    con = sqlite3.connect(path, timeout=30)
    try:
        integrity = con.execute("PRAGMA integrity_check").fetchone()[0]
        journal = con.execute("PRAGMA journal_mode").fetchone()[0]
        ids = {i: (j, k) for i, j, k in con.execute("SELECT id, job_id, episode_key FROM results")}
        dups = con.execute("SELECT job_id, episode_key, count(*) FROM results GROUP BY job_id, episode_key HAVING count(*) > 1").fetchall()
        dups += con.execute("SELECT task_id, count(*) FROM results GROUP BY task_id HAVING count(*) > 1").fetchall()
        return integrity, journal, ids, dups
    finally:
        con.close()


def test_sigkill_api_during_result_writes(tmp_path: Path) -> None:
    data_dir = tmp_path / "data"
    episodes = make_data(data_dir, houses=1, per_cell=2 + ROUNDS // 4)  # 1-5 results a round: one job about lasts the kills
    db = data_dir / DATABASE_FILE_NAME
    svc = Service(data_dir=data_dir, log_dir=tmp_path)
    try:
        svc.start_api(60.0, *API_ARGS)
        svc.start_agent()
        svc.start_sim("sim-0", 2, "--processes", "2")
        jobs = [svc.submit(agent="random", seed=1)["id"]]
        stored: dict[int, tuple[int, str]] = {}
        kills = 0
        counts: list[int] = []
        while kills < ROUNDS:
            deadline = time.monotonic() + 120
            polls = 0
            while len(read_db(db)[2]) <= len(stored):  # a fresh result written since the restart
                assert time.monotonic() < deadline, svc.logs()
                polls += 1
                if polls % 10 == 0 and svc.job(jobs[-1])["state"] == "done":
                    break  # its last results came before the restart: none will come
                time.sleep(0.05)
            if svc.job(jobs[-1])["state"] == "done":  # out of episodes before the last kill: another job
                jobs.append(svc.submit(agent="random", seed=len(jobs) + 1, max_episodes=EXTRA_EPISODES)["id"])
                continue
            api = svc.procs["api"]
            api.signal(signal.SIGKILL)
            api.proc.wait(timeout=10)  # type: ignore[union-attr]
            kills += 1
            before = read_db(db)[2]
            assert set(stored) <= set(before), f"round {kills}: a result was lost by the kill"
            stored = before
            counts.append(len(stored))
            svc.start_api(60.0, *API_ARGS)
            integrity, journal, after, dups = read_db(db)
            assert integrity == "ok", (kills, integrity)
            assert journal == "wal", journal
            assert set(stored) <= set(after) and all(after[i] == stored[i] for i in stored), f"round {kills}: a result was lost"
            assert not dups, f"round {kills}: duplicated results {dups}"
            stored = after
        print(f"{kills} kills over {len(jobs)} job(s); results stored at each: {counts}")
        for job_id in jobs:
            done = svc.wait_job(job_id, timeout=300)
            assert done["state"] == "done", svc.logs()
            with svc.client() as c:
                assert c.get(f"/jobs/{job_id}/results").json()["episodes"] == (len(episodes) if job_id == jobs[0] else EXTRA_EPISODES)
        integrity, journal, final, dups = read_db(db)
        assert integrity == "ok" and journal == "wal" and not dups
        assert set(stored) <= set(final)
        assert sorted(k for j, k in final.values() if j == jobs[0]) == sorted(e.key for e in episodes)  # one result per episode
        for job_id in jobs[1:]:
            keys = [k for j, k in final.values() if j == job_id]
            assert len(keys) == len(set(keys)) == EXTRA_EPISODES and set(keys) <= {e.key for e in episodes}, keys
    finally:
        svc.stop()

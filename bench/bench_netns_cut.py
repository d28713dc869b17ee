"""Time from a cut network link to the requeue of the cut-off sim worker's leases (issue 11, "Across hosts").

The scenario of tests/test_service_netns.py (tests/netns_support.py): api + router, a sim worker and an agent
worker in three network namespaces joined by veth links; a job of the random agent (16 episodes in two generated
houses, at most 200 steps each, every step rendered; turns recorded before 2026-12-25 ran the test split's 12 smoke
episodes of at most 60 steps) whose sim link goes down (`ip link set ... down`) once it is under way, for `--cut` seconds, and
comes back. Run with the api's lease timeout at its default (900 s), where it is
Zenoh's link lease (10 s unless `--zenoh-lease`, FEUDALNAV_ZENOH_LEASE_S, says otherwise) that notices the worker
has gone (the test runs with 30 s and a 4 s link lease: the same path), and short (8 s), where the lease timeout
comes first, at the price of leases of running episodes timing out. Needs root. Turns recorded before with another
pair of lease timeout and link lease are kept.
Then, on loopback with the default lease timeout, the same job with its sim worker or its agent worker SIGKILLed
once it is under way (`--kills` turns each), as tests/test_service_faults.py does, timing the requeue.
Records bench/results/netns_cut.json: per turn, each lease's time from the cut (or kill) to the api listing it
queued again, why, and the time from the restored link to the first result stored.
"""

from __future__ import annotations

import argparse
import json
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

from benchlib import RESULTS_DIR, machine_info, record  # noqa: E402

from tests.netns_support import (  # noqa: E402
    MAX_STEPS, SEED, SPLIT, NetnsService, build_job, netns_lab, netns_unavailable, run_cut_scenario,
)

from services.bus_auth import BusAuthSettings  # noqa: E402

ZENOH_DEFAULT_LEASE_S: float = BusAuthSettings.model_fields["zenoh_lease_s"].default  # Zenoh's own
from tests.test_service_support import Service  # noqa: E402


def one_turn(data_dir: Path, log_dir: Path, lease_timeout_s: float, cut_s: float, zenoh_lease_s: float) -> dict[str, Any]:
    with netns_lab() as lab:
        svc = NetnsService(data_dir=data_dir, log_dir=log_dir, lab=lab, lease_timeout_s=lease_timeout_s, zenoh_lease_s=zenoh_lease_s)
        try:
            job, fig = run_cut_scenario(svc, cut_s)
            rows = svc.episodes(job)
            with svc.client() as c:
                stored = c.get(f"/jobs/{job}/results").json()["episodes"]
            assert stored == len(rows) and all(r["state"] == "done" for r in rows), (job, rows)
        finally:
            svc.stop()
    return {"lease_timeout_s": lease_timeout_s, "zenoh_lease_s": zenoh_lease_s, "cut_s": cut_s, **fig.as_json()}


def turn_key(turn: dict[str, Any]) -> str:
    """The summary's key of a turn: its lease timeout, and its link lease where not Zenoh's 10 s (older records
    have none: they ran at 10 s)."""
    zenoh_lease = turn.get("zenoh_lease_s", ZENOH_DEFAULT_LEASE_S)
    return f"{turn['lease_timeout_s']:g}" + (f", zenoh lease {zenoh_lease:g}" if zenoh_lease != ZENOH_DEFAULT_LEASE_S else "")


def kill_turn(data_dir: Path, log_dir: Path, victim: str) -> dict[str, Any]:
    """On loopback, the api's default lease timeout: SIGKILL `victim` (sim-0 or agent-0) mid-job, time until the api
    lists every lease it held queued again, start a replacement, and check the job ends with one result per episode."""
    svc = Service(data_dir=data_dir, log_dir=log_dir)
    try:
        svc.start_api(60.0, "--max-steps", str(MAX_STEPS))
        svc.start_agent("agent-0")
        svc.start_sim("sim-0", 2, "--always-render")  # as start_tree: episodes long enough to kill mid-job
        job = svc.submit(agent="random", split=SPLIT, seed=SEED)["id"]
        deadline = time.monotonic() + 120
        while not ((c := svc.job(job)["counts"]).get("done", 0) >= 1 and c.get("leased", 0) >= 1):
            assert time.monotonic() < deadline, svc.logs()
            time.sleep(0.05)
        leased = {e["episode_key"] for e in svc.episodes(job) if e["state"] == "leased"}  # before: requeued in ms
        svc.procs[victim].signal(signal.SIGKILL)
        t_kill = time.monotonic()
        requeued: dict[str, float] = {}
        finished: set[str] = set()  # done between the listing and the kill: not a requeue
        while set(requeued) | finished != leased and time.monotonic() - t_kill < 20:
            for e in svc.episodes(job):
                if e["episode_key"] in leased and e["episode_key"] not in requeued and e["state"] != "leased":
                    (finished.add(e["episode_key"]) if e["state"] == "done" else
                     requeued.__setitem__(e["episode_key"], round(time.monotonic() - t_kill, 3)))
            time.sleep(0.02)
        (svc.start_sim if victim.startswith("sim") else svc.start_agent)(victim.replace("-0", "-1"))
        assert svc.wait_job(job, timeout=180)["state"] == "done", svc.logs()
        rows = svc.episodes(job)
        with svc.client() as c:
            assert c.get(f"/jobs/{job}/results").json()["episodes"] == len(rows)
        return {"victim": victim, "leased_at_kill": len(leased), "kill_to_requeue_s": requeued,
                "leases_redone": sum(e["attempts"] for e in rows) - len(rows)}
    finally:
        svc.stop()


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--repeats", type=int, default=2, help="turns per lease timeout (0: none, keep the cuts recorded)")
    p.add_argument("--lease-timeouts", type=float, nargs="+", default=[900.0, 8.0])
    p.add_argument("--cut", type=float, default=15.0, help="seconds the link stays down (default 15: beyond Zenoh's lease)")
    p.add_argument("--zenoh-lease", type=float, default=ZENOH_DEFAULT_LEASE_S,
                   help="the processes' link lease, FEUDALNAV_ZENOH_LEASE_S (default Zenoh's 10 s)")
    p.add_argument("--kills", type=int, default=3, help="turns of SIGKILL of each worker kind on loopback (0: none)")
    p.add_argument("--no-record", action="store_true")
    args = p.parse_args()
    why = netns_unavailable()
    if why is not None:  # as the test: skipped, with the reason (bench/run_all.py goes on)
        print(f"bench_netns_cut: skipped: {why}", file=sys.stderr)
        return 0
    turns: list[dict[str, Any]] = []
    recorded = json.loads((RESULTS_DIR / "netns_cut.json").read_text()) if (RESULTS_DIR / "netns_cut.json").is_file() else {}
    rerun = {turn_key({"lease_timeout_s": t, "zenoh_lease_s": args.zenoh_lease}) for t in args.lease_timeouts} if args.repeats else set()
    turns = [t for t in recorded.get("turns", []) if turn_key(t) not in rerun]  # the other pairs' turns are kept
    with tempfile.TemporaryDirectory(prefix="bench-netns-") as tmp:
        data_dir = Path(tmp) / "data"
        build_job(data_dir)
        for lease_timeout in args.lease_timeouts if args.repeats else ():
            for k in range(args.repeats):
                log_dir = Path(tmp) / f"logs-{lease_timeout:g}-{k}"
                log_dir.mkdir()
                turns.append(one_turn(data_dir, log_dir, lease_timeout, args.cut, args.zenoh_lease))
        kills = [] if args.kills else recorded.get("kills", [])  # no kill turns: keep the recorded ones
        for victim in ("sim-0", "agent-0") if args.kills else ():
            for k in range(args.kills):
                log_dir = Path(tmp) / f"logs-kill-{victim}-{k}"
                log_dir.mkdir()
                kills.append(kill_turn(data_dir, log_dir, victim))
                print(kills[-1])
    summary = {}
    for key in dict.fromkeys(turn_key(t) for t in turns):
        group = [turn for turn in turns if turn_key(turn) == key]
        times = [t for turn in group for t in turn["cut_to_requeue_s"].values()]
        back = [turn["restore_to_first_new_result_s"] for turn in group]
        if not times:
            continue
        summary[key] = {
            "leases": len(times), "cut_to_requeue_s_min": min(times), "cut_to_requeue_s_median": statistics.median(times),
            "cut_to_requeue_s_max": max(times), "restore_to_first_new_result_s_max": max(b for b in back if b is not None),
            "leases_redone": [turn["leases_redone"] for turn in group],
        }
    for victim in ("sim-0", "agent-0"):
        times = [t for k in kills if k["victim"] == victim for t in k["kill_to_requeue_s"].values()]
        if times:
            summary[f"sigkill {victim}"] = {"leases": len(times), "kill_to_requeue_s_max": max(times),
                                            "kill_to_requeue_s_median": statistics.median(times)}
    payload = {"machine": machine_info(("numpy", "eclipse-zenoh")), "max_steps": MAX_STEPS, "summary": summary, "turns": turns,
               "kills": kills}
    print(summary)
    if not args.no_record:
        print(f"recorded {record('netns_cut', payload)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

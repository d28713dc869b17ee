"""FeudalNav's final numbers: the test `standard` subset (600 episodes) through the service, as a user runs it.

Starts `feudalnav up` (the embedded default shape for this machine), then `feudalnav submit --agent feudalnav
--subset standard --wait --json`, then the same episodes with a uniform random walk that never stops (random,
stop_probability=0: the reach baseline), and records both jobs' Table 1 with the diagnostics (reach, stop
precision, false stops, goal AUC), the wall time of each job and the machine in bench/results/test_standard.json.

With --feedback, also the paper's Table 3 on that job: its failures rerun with the simulated partner (hf_mode
simulated), the lift with its paired interval, the failures recovered by kind and the interventions per rerun
(bench/paper_tables.table3). With --paired-with JOB, also FeudalNav's success and SPL minus those of an earlier job of the same data dir on the
same episodes (an earlier version's defaults, say), paired by episode: the difference with a 95 % stratified paired
bootstrap interval, per curvature and over both.

Run: python bench/bench_test_standard.py [--subset standard] [--skip-random] [--data-dir DIR] [--paired-with JOB]
     [--feedback]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from benchlib import cpu_times, machine_info, record, steal_fraction  # noqa: E402

from services.service_cli import table_text, wait_healthy  # noqa: E402
from services.settings import CommonSettings  # noqa: E402
from services.signals import parent_death_preexec  # noqa: E402


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def feudalnav(*args: str) -> list[str]:
    return [sys.executable, "-m", "services.cli", *args]


def submit(api: str, data_dir: Path, split: str, subset: str, agent: str, variant: list[str],
           extra: tuple[str, ...] = ()) -> tuple[dict[str, Any], float]:
    argv = feudalnav("submit", "--agent", agent, "--split", split, "--subset", subset, "--wait", "--json",
                     "--api", api, "--data-dir", str(data_dir), *[a for v in variant for a in ("--variant", v)], *extra)
    t0 = time.perf_counter()
    out = subprocess.run(argv, check=True, capture_output=True, text=True, cwd=ROOT, preexec_fn=parent_death_preexec())
    return json.loads(out.stdout), time.perf_counter() - t0


def job_results(api: str, job_id: int) -> tuple[dict[str, Any], float]:
    """An earlier job's results and its wall time from its own timestamps (started to finished)."""
    import datetime as dt

    import httpx

    job = httpx.get(f"{api}/jobs/{job_id}", timeout=30).json()
    if job["state"] != "done":
        raise SystemExit(f"job {job_id} is {job['state']}, not done")
    t = [dt.datetime.fromisoformat(job[k].replace("Z", "+00:00")) for k in ("started_at", "finished_at")]
    return httpx.get(f"{api}/jobs/{job_id}/results", timeout=30).json(), (t[1] - t[0]).total_seconds()


def service_api(api: str, data_dir: Path) -> Any:
    """paper_tables' client of the api, with the token `feudalnav submit` would use."""
    from paper_tables import Api

    from services.service_cli import resolve_token

    return Api(api, resolve_token(argparse.Namespace(token=None, data_dir=data_dir)))


def paired_with(api: Any, job_id: int, earlier: int) -> dict[str, Any]:
    """Job ``job_id`` minus job ``earlier``, episode by episode: success and SPL differences (points) with their
    95 % intervals, per curvature and over both (the six cells as strata)."""
    from paper_paired import BOTH, compare, per_episode

    a, b = ({"per_episode": per_episode(api.episodes(j))} for j in (earlier, job_id))
    out: dict[str, Any] = {"job": job_id, "earlier_job": earlier}
    for curvature in ("straight", "curved", BOTH):
        for metric in ("success", "spl"):
            d = compare(a, b, curvature, metric)
            if d is None:
                raise SystemExit(f"--paired-with {earlier}: no episode in common with job {job_id}")
            out[f"{curvature}_{metric}"] = {"difference": round(100 * d.difference, 2), "low": round(100 * d.low, 2),
                                            "high": round(100 * d.high, 2), "episodes": d.episodes,
                                            "better": d.better, "worse": d.worse}
    return out


def table3_of(api: str, data_dir: Path, args: argparse.Namespace, base_job: int) -> dict[str, Any]:
    """The base job's failures rerun with the simulated partner, and Table 3 of the two jobs."""
    from paper_tables import table3

    hf, seconds = submit(api, data_dir, args.split, args.subset, "feudalnav", args.variant,
                         ("--failures-of", str(base_job), "--hf-mode", "simulated"))
    out = {**table3(service_api(api, data_dir), base_job, int(hf["job_id"])), "seconds": round(seconds, 1)}
    lift = out["lift"]
    print(f"Table 3: {out['recovered']} of {out['rerun_episodes']} failures recovered; lift success "
          f"{lift['success'][0]:+.1f} [{lift['success'][1]:+.1f}, {lift['success'][2]:+.1f}], SPL {lift['spl'][0]:+.1f} "
          f"[{lift['spl'][1]:+.1f}, {lift['spl'][2]:+.1f}]; interventions per rerun by difficulty: "
          + ", ".join(f"{d} {c['interventions_per_trial']:.2f}" for d, c in out["cells"].items()
                      if c["interventions_per_trial"] is not None), flush=True)
    return out


def earlier_random_walk(path: Path, split: str, subset: str) -> dict[str, Any]:
    """The random walk's job of an earlier record, refused when it was of other episodes."""
    try:
        body = json.loads(path.read_text())
        job = body["jobs"]["random_walk"]
    except (OSError, ValueError, KeyError) as err:
        raise SystemExit(f"--random-walk-from {path}: no random_walk job in it ({err})") from None
    if (body.get("split"), body.get("subset")) != (split, subset):
        raise SystemExit(f"--random-walk-from {path}: made on {body.get('split')}/{body.get('subset')}, not {split}/{subset}")
    return {**job, "reused_from": {"file": path.name, "when": body.get("when"), "machine": body.get("machine")}}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--split", default="test")
    ap.add_argument("--subset", default="standard")
    ap.add_argument("--skip-random", action="store_true")
    ap.add_argument("--random-walk-from", type=Path, default=None, metavar="JSON",
                    help="take the random walk's job from this earlier record of the same split and subset instead of "
                    "running it again (it does not depend on FeudalNav's weights; seeds are per episode)")
    ap.add_argument("--variant", action="append", default=[], metavar="KEY=VALUE", help="FeudalNav variant flag")
    ap.add_argument("--data-dir", type=Path, default=None)
    ap.add_argument("--name", default="test_standard", help="bench/results/<name>.json")
    ap.add_argument("--agent-workers", type=int, default=None, help="passed to feudalnav up (default: up's own)")
    ap.add_argument("--feedback", action="store_true",
                    help="also FeudalNav's failures rerun with the simulated partner: Table 3 and its lift")
    ap.add_argument("--paired-with", type=int, default=None, metavar="JOB",
                    help="also FeudalNav's job minus this earlier job of the same data dir, paired by episode")
    ap.add_argument("--feudalnav-job", type=int, default=None,
                    help="take FeudalNav's results from this finished job of the same data dir instead of submitting")
    args = ap.parse_args()
    data_dir = args.data_dir or CommonSettings().data_dir
    subprocess.run(feudalnav("episodes", "--split", args.split, "--subset", args.subset, "--data-dir", str(data_dir)),
                   check=True, cwd=ROOT, capture_output=True)
    port, zport = free_port(), free_port()
    api = f"http://127.0.0.1:{port}"
    log = open(data_dir / "bench_test_standard_up.log", "wb")
    shape = [] if args.agent_workers is None else ["--agent-workers", str(args.agent_workers)]
    up = subprocess.Popen(feudalnav("up", "--data-dir", str(data_dir), "--port", str(port), "--zenoh-port", str(zport), *shape),
                          stdout=log, stderr=subprocess.STDOUT, cwd=ROOT, start_new_session=True, preexec_fn=parent_death_preexec())
    jobs: dict[str, Any] = {}
    paired: dict[str, Any] | None = None
    feedback: dict[str, Any] | None = None
    try:
        if not wait_healthy(api, 180.0, up):
            raise SystemExit(f"feudalnav up did not answer at {api}; see {log.name}")
        runs = [("feudalnav", "feudalnav", args.variant)]
        if args.random_walk_from is not None:
            jobs["random_walk"] = earlier_random_walk(args.random_walk_from, args.split, args.subset)
        elif not args.skip_random:
            runs.append(("random_walk", "random", ["stop_probability=0"]))
        for name, agent, variant in runs:
            before = cpu_times()
            if name == "feudalnav" and args.feudalnav_job is not None:
                results, seconds = job_results(api, args.feudalnav_job)
                before = None
            else:
                results, seconds = submit(api, data_dir, args.split, args.subset, agent, variant)
            steal = steal_fraction(before, cpu_times())
            print(table_text(results))
            print(f"{name}: {results.get('episodes')} episodes in {seconds:.0f} s\n", flush=True)
            jobs[name] = {"agent": agent, "variant": variant, "seconds": round(seconds, 1), "cpu_steal": steal,
                          "results": results}
        if args.feedback:
            feedback = table3_of(api, data_dir, args, int(jobs["feudalnav"]["results"]["job_id"]))
        if args.paired_with is not None:
            paired = paired_with(service_api(api, data_dir), int(jobs["feudalnav"]["results"]["job_id"]),
                                 args.paired_with)
            for key, d in paired.items():
                if isinstance(d, dict):
                    print(f"{key} - job {args.paired_with}: {d['difference']:+.1f} [{d['low']:+.1f}, {d['high']:+.1f}] "
                          f"over {d['episodes']} episodes ({d['better']} better, {d['worse']} worse)")
    finally:
        os.kill(up.pid, signal.SIGTERM)
        try:
            up.wait(60)
        except subprocess.TimeoutExpired:
            os.killpg(up.pid, signal.SIGKILL)
    figures: dict[str, Any] = {} if paired is None else {"paired_with": paired}
    if feedback is not None:
        figures["table3"] = feedback
    if "random_walk" in jobs:
        def reach(name: str, difficulty: str) -> list[float]:
            return [c["reach"] for c in jobs[name]["results"]["table"] if c["difficulty"] == difficulty]
        figures["reach_over_random_walk_hard"] = [f / r if r else None
                                                  for f, r in zip(reach("feudalnav", "hard"), reach("random_walk", "hard"))]
        print(f"reach on the hard cells, FeudalNav over the random walk (straight, curved): {figures['reach_over_random_walk_hard']}")
    path = record(args.name, {"machine": machine_info(("torch", "pybullet", "eclipse-zenoh")), "split": args.split,
                              "subset": args.subset, "service": "feudalnav up " + (" ".join(shape) or "(embedded default shape)"),
                              "jobs": jobs, **figures})
    print(f"recorded {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

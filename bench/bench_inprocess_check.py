"""The in-process loop as the check on a service job: the same episodes, agent, options and seeds must give the
same results, episode by episode.

Reads a finished job's per-episode results from the service's database (``--data-dir``, default the project's
data folder), reruns the first ``--per-cell`` episodes of each cell of that job in process
(sim_worker.evaluation.in_process, ``--processes`` processes), and compares success, SPL, steps, collisions, the stop and the
final distance. Records bench/results/inprocess_check.json.

Run: python bench/bench_inprocess_check.py [--job N] [--per-cell 4] [--data-dir DIR]
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench_feudalnav import run_variant  # noqa: E402
from benchlib import machine_info, record  # noqa: E402

from services.settings import CommonSettings  # noqa: E402

COMPARED = ("success", "spl", "num_steps", "collisions", "stopped", "distance_to_goal")


def service_results(data_dir: Path, job_id: int | None) -> tuple[dict[str, Any], dict[str, dict[str, Any]]]:
    """The job (latest finished FeudalNav job when ``job_id`` is None) and its results by episode key."""
    from sqlalchemy import select

    from services.db import default_database_url, make_engine, session_factory
    from services.db.models import Job, Result

    engine = make_engine(default_database_url(data_dir))
    with session_factory(engine)() as s:
        q = select(Job).where(Job.agent == "feudalnav").order_by(Job.id.desc())
        job = s.get(Job, job_id) if job_id is not None else s.scalars(q).first()
        if job is None:
            raise SystemExit(f"no FeudalNav job {'' if job_id is None else job_id} in {data_dir}")
        rows = s.scalars(select(Result).where(Result.job_id == job.id)).all()
        info = {"id": job.id, "variant": dict(job.variant), "checkpoint": job.checkpoint, "split": job.split,
                "subset": job.subset, "seed": job.seed, "hf_mode": job.hf_mode, "state": job.state}
        results = {r.episode_key: {k: getattr(r, k) for k in COMPARED} for r in rows}
    engine.dispose()
    return info, results


def same(a: Any, b: Any) -> bool:
    """Equal flags and counts; floats within 1e-6; the database's NULL stands for a non-finite distance."""
    if isinstance(a, bool) or isinstance(b, bool):
        return bool(a) == bool(b)
    fa, fb = (math.inf if v is None else float(v) for v in (a, b))
    if not (math.isfinite(fa) and math.isfinite(fb)):
        return math.isfinite(fa) == math.isfinite(fb)
    return abs(fa - fb) <= 1e-6


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--job", type=int, default=None, help="job id (default: the latest FeudalNav job)")
    ap.add_argument("--per-cell", type=int, default=4)
    ap.add_argument("--processes", type=int, default=max(1, len(os.sched_getaffinity(0))))
    ap.add_argument("--data-dir", type=Path, default=None)
    args = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    settings = CommonSettings(data_dir=args.data_dir) if args.data_dir else CommonSettings()
    job, by_key = service_results(settings.data_dir, args.job)
    if job["hf_mode"] != "none" or job["seed"] != 0:
        raise SystemExit(f"job {job['id']}: only jobs without feedback and with seed 0 can be rerun here ({job})")
    from sim_worker.episodes.splits import load_episodes

    episodes = load_episodes(job["split"], subset=job["subset"], episodes_dir=settings.episodes_dir)
    picked, per_cell = [], {}
    for e in episodes:
        cell = (e.curvature, e.difficulty)
        if e.key in by_key and per_cell.get(cell, 0) < args.per_cell:
            per_cell[cell] = per_cell.get(cell, 0) + 1
            picked.append(e)
    options = dict(job["variant"])
    if job["checkpoint"]:
        options["checkpoint"] = job["checkpoint"]
    results, seconds = run_variant(picked, options, settings.houses_dir, args.processes)
    mismatches = []
    for e, r in zip(picked, results):
        ours, theirs = r["metrics"], by_key[e.key]
        diff = {k: (theirs[k], ours.get(k)) for k in COMPARED if not same(theirs[k], ours.get(k))}
        if diff:
            mismatches.append({"episode": e.key, "service_vs_in_process": diff})
    print(f"job {job['id']}: {len(picked)} episodes rerun in process in {seconds:.0f} s; "
          f"{len(picked) - len(mismatches)} identical, {len(mismatches)} differ")
    for m in mismatches:
        print(" ", m)
    path = record("inprocess_check", {"machine": machine_info(("torch", "pybullet")), "job": job,
                                      "episodes": len(picked), "identical": len(picked) - len(mismatches),
                                      "compared": list(COMPARED), "mismatches": mismatches,
                                      "in_process_seconds": round(seconds, 1)})
    print(f"recorded {path}")
    return 1 if mismatches else 0


if __name__ == "__main__":
    raise SystemExit(main())

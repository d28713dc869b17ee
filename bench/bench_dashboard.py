"""Dashboard page render times for a job of 600 episodes, and the jobs page's queries against the number of jobs.

Issue targets: no page takes longer than 300 ms to render for a job of 600 episodes; the jobs page issues a
constant number of queries whatever the number of jobs.

By default it builds a synthetic service database in a temporary folder: one generated house, the 6 cells x 100
episodes of a split on it, and a job whose 600 results carry what FeudalNav's do (trajectories of 40-500 steps with
collisions, per-step goal confidences, a landmark node every 6 steps, and in the first job the 32 kept frames per
episode that a job may ask for, as far as its byte cap lets them in), stored through the scheduler as sim workers
store them; then a second job of the same episodes for the compare page. The episode pages measured: the longest
path, and the longest path among the episodes with the most frames stored. `--data-dir DIR --job N [--compare M]` measures an existing data
folder instead (its database is copied first, never written). Each page is fetched in process (FastAPI's test
client: routing, the queries, the template; no network), `--repeats` times after one warm-up; the median and p90
are recorded. The query counts are SQL statements seen by the engine while the jobs page renders, with the jobs there
are, then 10, 50 and 200 jobs in the database. Records bench/results/dashboard.json.
"""

from __future__ import annotations

import argparse
import base64
import math
import shutil
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

from benchlib import cpu_times, machine_info, record, steal_fraction  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402
from fastapi.testclient import TestClient  # noqa: E402
from sqlalchemy import event  # noqa: E402

from api.app import create_app  # noqa: E402
from api.scheduler import JobSpec, Scheduler  # noqa: E402
from api.settings import ApiSettings  # noqa: E402
from services.db import make_engine, session_factory, upgrade_to_head  # noqa: E402
from services.messages import MAX_KEEP_FRAMES  # noqa: E402
from services.episodes import Episode, episode_file_name, write_episode_file  # noqa: E402
from services.metrics import CURVATURES, DIFFICULTIES  # noqa: E402
from services.nav_types import Pose  # noqa: E402
from sim_worker.house.generator import generate_house  # noqa: E402
from sim_worker.house.schema import save_house  # noqa: E402

TARGET_MS = 300.0
SPLIT = "bench"
FRAME_W, FRAME_H = 160, 120  # sim_worker/service/frames.py: frames are kept 160 px wide
TOKEN = "bench-token-0123456789"


def frame_b64(rng: np.random.Generator) -> str:
    """A kept frame as the sim worker sends it (sim_worker/service/frames.py: 160 px wide, JPEG quality 80): smooth walls
    with texture noise, about the size of a rendered view's."""
    yy, xx = np.mgrid[0:FRAME_H, 0:FRAME_W]
    base = np.stack([(xx * 1.2 + c * 40) % 255 for c in range(3)], -1) * 0.6 + 60
    img = np.clip(base + rng.normal(0, 12, base.shape) + (yy > FRAME_H * 0.6)[..., None] * 40, 0, 255).astype(np.uint8)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 80])
    assert ok
    return base64.b64encode(buf.tobytes()).decode()


def synthetic_data(data_dir: Path, per_cell: int, seed: int) -> tuple[int, int]:
    """A house, per_cell episodes per cell on it, and two jobs of all of them with FeudalNav-like results."""
    rng = np.random.default_rng(seed)
    house = generate_house("bench_000", seed, "test")
    save_house(house, data_dir / "houses" / SPLIT / "bench_000.json")
    x0, y0, x1, y1 = house.bounds
    for curvature in CURVATURES:
        for difficulty in DIFFICULTIES:
            episodes = []
            for i in range(per_cell):
                length = float(rng.uniform(*{"easy": (1.5, 3), "medium": (3, 5), "hard": (5, 10)}[difficulty]))
                sx, sy = rng.uniform(x0 + 1, x1 - 1), rng.uniform(y0 + 1, y1 - 1)
                gx, gy = rng.uniform(x0 + 1, x1 - 1), rng.uniform(y0 + 1, y1 - 1)
                episodes.append(Episode(scene_id=house.name, episode_id=f"{curvature}-{difficulty}-{i:05d}", start=Pose(sx, sy, 0.0),
                                        goal=Pose(gx, gy, 1.0), length_shortest=length, curvature=curvature,
                                        difficulty=difficulty, geodesic_distance=length,
                                        euclidean_distance=min(length, math.hypot(gx - sx, gy - sy)), seed=i))
            write_episode_file(data_dir / "episodes" / SPLIT / episode_file_name(curvature, difficulty), episodes)
    settings = ApiSettings(data_dir=data_dir, api_token=TOKEN)
    engine = make_engine(settings.resolved_database_url)
    upgrade_to_head(engine)
    scheduler = Scheduler(session_factory(engine), settings)
    # the first job keeps the most frames a job may ask for, so its episode pages are as heavy as they get
    jobs = [scheduler.create_job(JobSpec(agent="feudalnav", split=SPLIT, variant=variant, keep_frames=keep))
            for variant, keep in (({}, MAX_KEEP_FRAMES), ({"mpm": False}, 0))]
    images = [frame_b64(rng) for _ in range(8)]
    while (grant := scheduler.request_lease("sim-bench", ["agent-bench"])) is not None:
        steps = int(rng.integers(40, 501))
        xy = np.cumsum(rng.normal(0, 0.18, (steps + 1, 2)), axis=0) + [(x0 + x1) / 2, (y0 + y1) / 2]
        yaw = np.cumsum(rng.choice([0.0, 0.26, -0.26], steps + 1))
        trajectory = [[float(x), float(y), float(a), int(rng.integers(0, 4)) if k else -1, int(rng.random() < 0.05)]
                      for k, ((x, y), a) in enumerate(zip(xy, yaw))]
        success = float(rng.random() < 0.25)
        closest = float(rng.uniform(0.1, 1.0)) if success or rng.random() < 0.3 else float(rng.uniform(1.0, 8.0))
        metrics = dict(success=success, spl=success * float(rng.uniform(0.3, 1.0)), soft_spl=float(rng.uniform(0, 1)),
                       distance_to_goal=closest + 0.2, euclidean_to_goal=closest, num_steps=steps,
                       collisions=sum(r[4] for r in trajectory), path_length=0.25 * steps, length_shortest=4.0,
                       stopped=bool(rng.random() < 0.5), reach=float(closest <= 1.0), min_euclidean_to_goal=closest)
        trace = {"confidence": [round(float(c), 3) for c in rng.random(steps)],
                 "within": [int(v) for v in rng.random(steps) < 0.1]}
        landmarks = [[k, step, trajectory[step][0], trajectory[step][1]] for k, step in enumerate(range(0, steps, 6))]
        frames = ([{"step": int(step), "w": FRAME_W, "h": FRAME_H, "jpeg": images[k % len(images)],
                    "waypoint": [float(rng.random()), 0.5]}
                   for k, step in enumerate(np.linspace(0, steps, MAX_KEEP_FRAMES).astype(int))]
                  if grant.job_id == jobs[0] else None)
        ack = scheduler.report_result(grant.lease_id, grant.job_id, grant.episode_key, metrics, trajectory,
                                      goal_trace=trace, landmarks=landmarks, frames=frames)
        assert ack.stored, ack
    engine.dispose()
    return jobs[0], jobs[1]


def stored_frames(episode: dict[str, Any]) -> tuple[int, int]:
    """(frames stored with their image, path length) of an episode's REST answer: what makes its page heavy."""
    return (sum(1 for f in episode.get("frames") or [] if not f.get("dropped")), len(episode.get("trajectory") or []))


def timed(client: TestClient, url: str, repeats: int) -> dict[str, Any]:
    response = client.get(url)  # warm-up: template compilation, caches
    assert response.status_code == 200, (url, response.status_code, response.text[:300])
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        response = client.get(url)
        times.append(1e3 * (time.perf_counter() - t0))
        assert response.status_code == 200
    times.sort()
    return {"url": url, "median_ms": round(statistics.median(times), 1), "p90_ms": round(times[int(0.9 * (len(times) - 1))], 1),
            "max_ms": round(times[-1], 1), "bytes": len(response.content)}


def count_queries(client: TestClient, engine: Any, url: str) -> int:
    seen: list[str] = []

    def on_execute(*args: Any) -> None:
        seen.append(args[2])

    event.listen(engine, "before_cursor_execute", on_execute)
    try:
        assert client.get(url).status_code == 200
    finally:
        event.remove(engine, "before_cursor_execute", on_execute)
    return len(seen)


def add_small_jobs(scheduler: Scheduler, n: int, split: str, subset: str | None) -> None:
    """n more jobs of 2 episodes each, run to the end (results stored), so that every job has rows to aggregate."""
    for _ in range(n):
        scheduler.create_job(JobSpec(agent="random", split=split, subset=subset, max_episodes=2))
    while (g := scheduler.request_lease("sim-bench", ["agent-bench"])) is not None:
        m = dict(success=1.0, spl=0.5, soft_spl=0.5, distance_to_goal=0.5, euclidean_to_goal=0.5, num_steps=3, collisions=0,
                 path_length=0.75, length_shortest=0.7, stopped=True, reach=1.0, min_euclidean_to_goal=0.5)
        scheduler.report_result(g.lease_id, g.job_id, g.episode_key, m, [[0, 0, 0, -1, 0]])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data-dir", type=Path, help="measure this data folder's database (copied first) instead")
    parser.add_argument("--job", type=int, help="with --data-dir: the job of about 600 episodes")
    parser.add_argument("--compare", type=int, help="with --data-dir: a second job for the compare page")
    parser.add_argument("--per-cell", type=int, default=100, help="synthetic episodes per cell (default 100: 600 in all)")
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--name", default="dashboard", help="results file name (bench/results/NAME.json)")
    args = parser.parse_args()

    work = Path(tempfile.mkdtemp(prefix="bench-dashboard-"))
    try:
        if args.data_dir:
            if args.job is None:
                parser.error("--data-dir needs --job")
            shutil.copy(args.data_dir / "feudalnav.sqlite", work / "feudalnav.sqlite")
            for sub in ("houses", "episodes"):
                if (args.data_dir / sub).exists():
                    (work / sub).symlink_to((args.data_dir / sub).resolve())
            job, other = args.job, args.compare or args.job
            source = f"copy of {args.data_dir / 'feudalnav.sqlite'}"
        else:
            t0 = time.perf_counter()
            job, other = synthetic_data(work, args.per_cell, args.seed)
            source = f"synthetic: {6 * args.per_cell} episodes per job, built in {time.perf_counter() - t0:.0f} s"
        settings = ApiSettings(data_dir=work, api_token=TOKEN, lease_check_interval_s=3600.0)
        engine = make_engine(settings.resolved_database_url)
        upgrade_to_head(engine)
        scheduler = Scheduler(session_factory(engine), settings)
        pages: list[dict[str, Any]] = []
        before = cpu_times()
        with TestClient(create_app(settings, scheduler, resume_on_start=False)) as client:
            status = client.get(f"/jobs/{job}").json()
            episodes = client.get(f"/jobs/{job}/episodes", params={"limit": 1000}).json()["items"]
            longest = max((e for e in episodes if e["state"] == "done"),
                          key=lambda e: len(client.get(f"/episodes/{e['id']}").json()["trajectory"] or []))
            steps = len(client.get(f"/episodes/{longest['id']}").json()["trajectory"])
            # the heaviest page: the longest path among the episodes whose frames all fit under the job's byte cap
            framed = max((e for e in episodes if e["state"] == "done"),
                         key=lambda e: (stored_frames(client.get(f"/episodes/{e['id']}").json()), e["id"]))
            framed_info = client.get(f"/episodes/{framed['id']}").json()
            urls: list[tuple[str, Callable[[], str]]] = [
                ("jobs", lambda: "/dashboard"),
                ("job", lambda: f"/dashboard/jobs/{job}"),
                ("job, last episode page", lambda: f"/dashboard/jobs/{job}?offset={max(0, status['total'] - 100)}"),
                ("compare", lambda: f"/dashboard/compare?jobs={job},{other}"),
                ("episode (longest path)", lambda: f"/dashboard/episodes/{longest['id']}"),
                ("episode (most frames)", lambda: f"/dashboard/episodes/{framed['id']}"),
            ]
            for name, url in urls:
                pages.append({"page": name, **timed(client, url(), args.repeats)})
            job_page_queries = count_queries(client, engine, f"/dashboard/jobs/{job}")
            queries: list[dict[str, int]] = []
            jobs_now = len(client.get("/jobs", params={"limit": 1000}).json())
            for want in sorted({jobs_now, 10, 50, 200}):
                if want < jobs_now:
                    continue
                add_small_jobs(scheduler, want - jobs_now, status["split"], status["subset"])
                jobs_now = want
                queries.append({"jobs": want, "queries": count_queries(client, engine, "/dashboard"),
                                "median_ms": timed(client, "/dashboard", max(5, args.repeats // 4))["median_ms"]})
        steal = steal_fraction(before, cpu_times())
        engine.dispose()
    finally:
        shutil.rmtree(work, ignore_errors=True)

    print(f"{source}; job {job}: {status['total']} episodes; the longest episode {steps} steps")
    print(f"{'page':<26}{'median ms':>10}{'p90 ms':>9}{'max ms':>9}{'KiB':>8}")
    for p in pages:
        print(f"{p['page']:<26}{p['median_ms']:>10.1f}{p['p90_ms']:>9.1f}{p['max_ms']:>9.1f}{p['bytes'] / 1024:>8.0f}")
    print(f"job page: {job_page_queries} queries")
    print("jobs page: " + ", ".join(f"{q['jobs']} jobs {q['queries']} queries ({q['median_ms']:.0f} ms)" for q in queries))
    worst = max(p["p90_ms"] for p in pages)
    constant = len({q["queries"] for q in queries}) == 1
    print(f"target: every page under {TARGET_MS:.0f} ms: {'met' if worst < TARGET_MS else 'NOT met'} (worst p90 {worst:.0f} ms); "
          f"constant queries: {'yes' if constant else 'NO'}")
    path = record(args.name, {
        "source": source, "job_episodes": status["total"], "longest_episode_steps": steps, "repeats": args.repeats,
        "most_frames_episode": {"frames_stored": stored_frames(framed_info)[0], "steps": stored_frames(framed_info)[1],
                                "landmarks": len(framed_info.get("landmarks") or [])},
        "pages": pages, "job_page_queries": job_page_queries, "jobs_page_queries": queries,
        "target_ms": TARGET_MS, "worst_p90_ms": worst, "target_met": worst < TARGET_MS, "constant_queries": constant,
        "steal_fraction": steal, "machine": machine_info(("fastapi", "jinja2", "sqlalchemy")),
    })
    print(f"recorded {path}")
    return 0 if worst < TARGET_MS and constant else 1


if __name__ == "__main__":
    raise SystemExit(main())

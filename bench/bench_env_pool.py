"""What a sim worker's episode thread pays for a house environment: building one (a new pybullet client with the
house's meshes and textures, sim_worker/world/env.py HouseEnv) against taking it again from the runner process's pool
(EnvPool), both set against one render at the same resolution, measured side by side on the bench's houses.

Before the pool, every episode thread built every house it ran, and each thread the slot governor added began
with none; with it, a build happens once per house and thread in use at a time. Records bench/results/env_pool.json.
Run: python bench/bench_env_pool.py [--houses 2] [--builds 4] [--renders 40]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from benchlib import machine_info, record  # noqa: E402
from sim_worker.world.env import EnvPool  # noqa: E402
from sim_worker.episodes.splits import make_custom_split  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--houses", type=int, default=2)
    ap.add_argument("--builds", type=int, default=4, help="builds timed per house after its first")
    ap.add_argument("--renders", type=int, default=40, help="renders timed per house")
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "data"
        episodes = make_custom_split(data, "bench", houses=args.houses, per_cell=1, name_prefix="bench", first_seed=500)
        starts = {e.scene_id: e.start for e in episodes}
        for scene, start in sorted(starts.items()):
            pool = EnvPool.of_houses(data / "houses", slots=args.builds + 2)
            t0 = time.perf_counter()
            first = pool.take(None, None, scene)  # its textures made and written to the cache, as a house's first ever
            first_s = time.perf_counter() - t0
            builds, held = [], [first]
            for _ in range(args.builds):  # held at once, as by threads at work: each take builds, as every thread did
                t0 = time.perf_counter()
                held.append(pool.take(None, None, scene))
                builds.append(time.perf_counter() - t0)
            assert pool.built == args.builds + 1
            for env in held:
                pool.give_back(env)
            takes = []
            for _ in range(args.builds):  # what a thread pays with the pool once the house is built
                t0 = time.perf_counter()
                env = pool.take(None, None, scene)
                takes.append(time.perf_counter() - t0)
                pool.give_back(env)
            env = pool.take(None, None, scene)
            env.reset(start)
            renders = []
            for _ in range(args.renders):
                t0 = time.perf_counter()
                env.observe()
                renders.append(time.perf_counter() - t0)
            pool.give_back(env)
            pool.close()
            build_s, take_s, render_s = statistics.median(builds), statistics.median(takes), statistics.median(renders)
            rows.append({"scene": scene, "first_build_s": first_s, "build_s": build_s, "take_again_s": take_s,
                         "render_s": render_s, "build_over_render": build_s / render_s, "take_over_render": take_s / render_s})
            print(f"{scene}: first build {first_s:.2f} s, build {1000 * build_s:.0f} ms = {build_s / render_s:.0f} renders, "
                  f"taken again {1e6 * take_s:.1f} us = {take_s / render_s:.4f} renders (render {1000 * render_s:.1f} ms)", flush=True)
    body = {"machine": machine_info(("numpy", "pybullet")), "houses": rows,
            "build_over_render_median": statistics.median(r["build_over_render"] for r in rows)}
    print(f"recorded in {record('env_pool', body)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

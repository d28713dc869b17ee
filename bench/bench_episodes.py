"""Episode generation cost: grid build, one FMM field, one follower candidate, episodes per house.

Prints a table and records it with the machine in bench/results/episodes.json. Uses the first houses of the
test split (generated from their fixed seeds) so that the numbers are those of the real build.
Run: python bench/bench_episodes.py [--houses 3] [--per-cell 20]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from benchlib import machine_info  # noqa: E402

from services.nav_types import Pose  # noqa: E402
from sim_worker.episodes.generate import CELLS, generate_house_episodes  # noqa: E402
from sim_worker.episodes.splits import DEFAULT_PER_CELL  # noqa: E402
from sim_worker.world.follower import follow  # noqa: E402
from sim_worker.world.geodesic import distance_field  # noqa: E402
from sim_worker.house.schema import House  # noqa: E402
from sim_worker.world.navgrid import NavGrid  # noqa: E402

TEST_HOUSES = 14


def machine() -> dict[str, object]:
    return machine_info(("numpy", "scikit-fmm"))


def bench_houses(n: int) -> list[House]:
    """The first n houses of the real test split."""
    from sim_worker.house.splits import house_for, split_house_names

    return [house_for(name) for name in split_house_names("test")[:n]]


def timed(fn, repeat: int) -> float:  # type: ignore[no-untyped-def]
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--houses", type=int, default=3)
    ap.add_argument("--per-cell", type=int, default=20, help="episodes per cell and house to generate")
    args = ap.parse_args()

    rows = []
    for house in bench_houses(args.houses):
        grid_s = timed(lambda: NavGrid.from_house(house), 3)
        grid = NavGrid.from_house(house)
        rng = np.random.default_rng(0)
        sources = [grid.sample_free(rng) for _ in range(10)]
        fmm_s = statistics.median(timed(lambda s=s: distance_field(grid, s), 1) for s in sources)
        follow_s = []
        for k in range(10):
            a, b = grid.sample_free(rng), grid.sample_free(rng)
            t = time.perf_counter()
            follow(grid, Pose(a[0], a[1], float(rng.uniform(-3.14, 3.14))), b)
            follow_s.append(time.perf_counter() - t)
        t = time.perf_counter()
        state = generate_house_episodes(house, "test", {c: args.per_cell for c in CELLS}, grid=grid)
        gen_s = time.perf_counter() - t
        rows.append(
            {
                "house": house.name,
                "grid_cells": list(grid.shape),
                "free_area_m2": round(grid.free_area_m2, 1),
                "grid_build_ms": grid_s * 1e3,
                "fmm_field_ms": fmm_s * 1e3,
                "follower_run_ms": statistics.median(follow_s) * 1e3,
                "candidates": state.candidates_run,
                "starts": state.starts_made,
                "house_seconds": gen_s,
                "ms_per_episode": gen_s / (len(CELLS) * args.per_cell) * 1e3,  # per episode kept in a cell
                "ms_per_candidate": gen_s / max(1, state.candidates_run) * 1e3,
            }
        )

    per_ep = statistics.mean(r["ms_per_episode"] for r in rows) / 1e3
    full_n = DEFAULT_PER_CELL["test"]
    estimate_s = per_ep * len(CELLS) * full_n  # single core; the streams of a house are filled together
    print(f"episode generation, {args.per_cell} per cell and house ({len(rows)} test-like houses)")
    head = f"{'house':<14}{'cells':>10}{'grid ms':>9}{'FMM ms':>8}{'follow ms':>10}{'cand':>6}{'house s':>9}{'ms/ep':>7}"
    print(head)
    for r in rows:
        cells = f"{r['grid_cells'][0]}x{r['grid_cells'][1]}"
        print(
            f"{r['house']:<14}{cells:>10}{r['grid_build_ms']:>9.1f}{r['fmm_field_ms']:>8.1f}"
            f"{r['follower_run_ms']:>10.1f}{r['candidates']:>6}{r['house_seconds']:>9.1f}{r['ms_per_episode']:>7.0f}"
        )
    print(
        f"estimate, full test split ({full_n} per cell over {TEST_HOUSES} houses): {estimate_s / 60:.1f} min on one core"
    )
    out = ROOT / "bench" / "results" / "episodes.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "benchmark": "episodes",
        "when": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "machine": machine(),
        "per_cell_per_house": args.per_cell,
        "houses": rows,
        "mean_ms_per_episode": per_ep * 1e3,
        "estimated_full_test_split_minutes_one_core": estimate_s / 60,
    }
    out.write_text(json.dumps(payload, indent=1) + "\n")
    print(f"recorded in {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

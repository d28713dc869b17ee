"""Where FeudalNav's successful episodes lose their SPL: before the goal is first recognised, or after, offline.

Reads the per-episode records bench_dev.py writes (`<data>/runs/dev_<label>.jsonl`: trajectories and the per-step
goal confidence) and the val houses. For every successful episode the path is split at the first step whose goal
confidence (P(stop)) exceeds --sighting (the goal recognised), and the geodesic distance to the goal (fast
marching on the navigation grid) is read at that pose. Printed and recorded per cell and over all: SPL / success
as run; the SPL the episode would have had had the path before the sighting been as short as the geodesic progress
it made ("perfect exploration"), or the path after it as short as the geodesic left ("perfect homing"); and the share
of forward moves that come back within 0.5 m of a place left more than 12 steps before (revisits); the path walked
after the first step begun within 1 m of the goal (the success radius: "after arrival") and the SPL had the agent
stopped on arrival (what a stop rule that knew the distance would give), how far from the goal (geodesic) the
successes stopped, and how much of that walk the walk-aways make (successes that walked over WALK_AWAY_M after
arriving: they left the goal and came back). Each label's entry replaces its own in the record and keeps the
others'. It says which
part of the agent a path-length lever should work on; closed-loop changes are judged by bench_dev.py.

    python bench/bench_path_phases.py [LABEL ...] [--sighting 0.5] [--split val] [--data-dir DIR]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchlib import RESULTS_DIR, machine_info, record  # noqa: E402
from services.settings import CommonSettings  # noqa: E402
from sim_worker.episodes.splits import load_episodes  # noqa: E402
from sim_worker.house.splits import house_for  # noqa: E402
from sim_worker.world.geodesic import distance_field, sample_field  # noqa: E402
from sim_worker.world.navgrid import NavGrid  # noqa: E402

# today's defaults' runs on the three val samples, the defaults' before alpha_k 0.3, and seeking the unvisited's
# (the READMEs quote all three)
DEFAULT_LABELS = ("ak03_ngb", "val2_ak03_ngb", "val3_ak03_ngb", "clear15_goal", "val2_clear15_goal", "val3_clear15_goal",
                  "nov2", "val2_nov2", "val3_nov2")
CELLS = [f"{c}/{d}" for c in ("straight", "curved") for d in ("easy", "medium", "hard")]
REVISIT_M, REVISIT_GAP = 0.5, 12
WALK_AWAY_M = 3.0  # an after-arrival walk longer than this left the goal and came back: a walk-away


def revisit_share(xy: np.ndarray, forward: list[int]) -> tuple[int, int]:
    """(forward moves that end within REVISIT_M of a pose left more than REVISIT_GAP steps before, forward moves)."""
    hits = 0
    for i in forward:
        if i > REVISIT_GAP:
            hits += bool((np.hypot(*(xy[: i - REVISIT_GAP] - xy[i]).T) < REVISIT_M).any())
    return hits, len(forward)


def episode_phases(row: dict[str, Any], geodesic: list[float], sighting: float) -> dict[str, float] | None:
    """One successful episode's SPL as run and with either phase made perfect (None if it failed)."""
    m = row["metrics"]
    if m["success"] < 1.0:
        return None
    traj = row["trajectory"]
    steps = [math.hypot(traj[i + 1][0] - traj[i][0], traj[i + 1][1] - traj[i][1]) for i in range(len(traj) - 1)]
    conf = (row.get("goal_trace") or {}).get("confidence") or []
    seen = next((i for i, c in enumerate(conf) if c is not None and c > sighting), None)
    g0 = m["length_shortest"]
    before = sum(steps[:seen]) if seen is not None else sum(steps)
    after = sum(steps[seen:]) if seen is not None else 0.0
    left = geodesic[seen] if seen is not None else 0.0
    spl = lambda path: g0 / max(g0, path)  # noqa: E731
    within = (row.get("goal_trace") or {}).get("within") or []
    arrived = next((i for i, w in enumerate(within) if w), None)  # first step that began within 1 m of the goal
    inside = sum(steps[arrived:]) if arrived is not None else 0.0
    xy = np.array([p[:2] for p in traj])
    hits, moves = revisit_share(xy, [i for i in range(1, len(traj)) if int(traj[i][3]) == 1])
    return {"spl": spl(before + after), "perfect_exploration": spl(max(g0 - left, 0.0) + after),
            "perfect_homing": spl(before + min(left, after)), "revisits": hits, "forward": moves,
            "before_m": before, "after_m": after, "left_m": left, "after_arrival_m": inside,
            "stop_on_arrival": spl(before + after - inside), "walk_away": float(inside > WALK_AWAY_M),
            "stop_m": geodesic[-1]}


def earlier_runs(split: str, sighting: float) -> dict[str, Any]:
    """The runs bench/results/path_phases.json already holds for this split and sighting threshold: a run of other
    labels adds to them (a label read again replaces its entry), so the figures the docs quote stay on file."""
    path = RESULTS_DIR / "path_phases.json"
    if not path.is_file():
        return {}
    old = json.loads(path.read_text())
    if old.get("split") != split or old.get("sighting") != sighting:
        return {}
    return {label: {"when": old.get("when"), **run} if "when" not in run else run for label, run in old["runs"].items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("labels", nargs="*", help="bench_dev.py run labels (their dev_<label>.jsonl files; default: "
                    f"{' '.join(DEFAULT_LABELS)}, those of them recorded here)")
    ap.add_argument("--sighting", type=float, default=0.5, help="goal confidence that counts as recognised")
    ap.add_argument("--split", default="val")
    ap.add_argument("--data-dir", type=Path, default=None)
    args = ap.parse_args()
    if not 0.0 < args.sighting < 1.0:
        raise SystemExit(f"--sighting must be in (0, 1), got {args.sighting}")
    data_dir = args.data_dir or CommonSettings().data_dir
    labels = args.labels or [lab for lab in DEFAULT_LABELS if (data_dir / "runs" / f"dev_{lab}.jsonl").is_file()]
    if not labels:
        print(f"no run files of {', '.join(DEFAULT_LABELS)} in {data_dir / 'runs'}: nothing to read (bench_dev.py "
              "makes them)")
        return
    episodes = {e.key: e for subset in ("standard", "dev")  # bench_dev's samples come from these
                for e in load_episodes(args.split, subset, episodes_dir=data_dir / "episodes")}
    grids: dict[str, NavGrid] = {}
    geodesics: dict[str, np.ndarray] = {}  # per episode: the runs of every label share their episodes
    out: dict[str, Any] = {}
    for label in labels:
        path = data_dir / "runs" / f"dev_{label}.jsonl"
        if not path.is_file():
            raise SystemExit(f"no run file {path}: run `python bench/bench_dev.py --label {label}` first")
        per_cell: dict[str, list[dict[str, float]]] = {c: [] for c in CELLS}
        n = 0
        for line in path.read_text().splitlines():
            row = json.loads(line)
            n += 1
            e = episodes.get(row["episode_key"])
            if e is None:
                raise SystemExit(f"{path}: episode {row['episode_key']} is not in the {args.split} split")
            if row["metrics"]["success"] < 1.0:
                continue
            grid = grids.setdefault(e.scene_id, NavGrid.from_house(house_for(e.scene_id)))
            if e.key not in geodesics:
                geodesics[e.key] = distance_field(grid, (e.goal.x, e.goal.y))
            geo = [sample_field(grid, geodesics[e.key], (p[0], p[1])) for p in row["trajectory"]]
            ph = episode_phases(row, geo, args.sighting)
            if ph is not None:
                per_cell[f"{row['curvature']}/{row['difficulty']}"].append(ph)

        def summary(rows: list[dict[str, float]]) -> dict[str, Any]:
            if not rows:
                return {"successes": 0}
            mean = lambda k: round(float(np.mean([r[k] for r in rows])), 3)  # noqa: E731
            return {"successes": len(rows), "spl_per_success": mean("spl"),
                    "perfect_exploration": mean("perfect_exploration"), "perfect_homing": mean("perfect_homing"),
                    "before_m": mean("before_m"), "after_m": mean("after_m"), "left_at_sighting_m": mean("left_m"),
                    "after_arrival_m": mean("after_arrival_m"), "stop_on_arrival": mean("stop_on_arrival"),
                    "revisit_share": round(sum(r["revisits"] for r in rows)
                                           / max(sum(r["forward"] for r in rows), 1), 3),
                    "walk_aways": int(sum(r["walk_away"] for r in rows)),
                    "stop_m_median": round(float(np.median([r["stop_m"] for r in rows])), 3),
                    "walk_away_share": round(sum(r["after_arrival_m"] * r["walk_away"] for r in rows)
                                             / max(sum(r["after_arrival_m"] for r in rows), 1e-9), 3)}

        cells = {c: summary(rows) for c, rows in per_cell.items()}
        cells["all"] = summary([r for rows in per_cell.values() for r in rows])
        out[label] = {"when": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "episodes": n, "cells": cells}
        print(f"{label}: {n} episodes, {cells['all']['successes']} successes")
        print("| cell | successes | SPL / success | perfect exploration | perfect homing | path before / after m "
              "| geodesic left m | revisits | after arrival m | stop on arrival | walk-aways (share of after arrival) | stop m (median) |")
        print("|---|---|---|---|---|---|---|---|---|---|---|---|")
        for c, s in cells.items():
            if s["successes"]:
                print(f"| {c} | {s['successes']} | {s['spl_per_success']} | {s['perfect_exploration']} | "
                      f"{s['perfect_homing']} | {s['before_m']} / {s['after_m']} | {s['left_at_sighting_m']} | "
                      f"{s['revisit_share']} | {s.get('after_arrival_m', '-')} | {s.get('stop_on_arrival', '-')} | "
                      f"{s['walk_aways']} ({s['walk_away_share']}) | {s['stop_m_median']} |")
    path = record("path_phases", {"split": args.split, "sighting": args.sighting,
                                  "runs": {**earlier_runs(args.split, args.sighting), **out}, "machine": machine_info()})
    print(f"recorded in {path}")


if __name__ == "__main__":
    main()

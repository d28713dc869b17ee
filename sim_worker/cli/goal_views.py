"""`feudalnav goal-views`: render the views the learned goal matcher trains on (train) and is judged on (val)."""

from __future__ import annotations

import argparse
import json
import logging
import time
from multiprocessing import get_context
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)


def register(sub: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    p = sub.add_parser(
        "goal-views",
        help="render labelled views around episode-like goals (training data of the learned goal matcher)",
        description="Per house of the split: goals made as the NRNS protocol makes them (a shortest-path "
        "follower's final pose) and views around each at the evaluation camera, labelled against every goal "
        "of the house. One DIR/<house>.npz per house; a rerun keeps the houses already written.",
    )
    p.add_argument("--out", type=Path, required=True, help="output folder (created; resumed if it exists)")
    p.add_argument("--split", choices=("train", "val"), default="train",
                   help="train: the matcher's training data; val: its held-out check (test houses are refused)")
    p.add_argument("--goals-per-house", type=int, default=None, help="default 16")
    p.add_argument("--walls", type=int, default=None, help="views per goal facing a nearby obstacle (default 0)")
    p.add_argument("--houses", type=int, default=None, help="only the first N houses of the split")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--from-runs", type=Path, action="append", default=None, metavar="RESULTS",
                   help="instead of the recipe: mine the states of these `feudalnav eval --out DIR` results (DIR or its "
                   "results.jsonl, repeatable) where the stop decision matters, with their goals (sim_worker.goal_views.mined)")
    p.add_argument("--subset", default="standard", help="with --from-runs: the subset the runs were made on")
    p.add_argument("--alpha-m", type=float, default=None,
                   help="with --from-runs (required): the stop threshold the runs used; steps within 1 m and 30 deg "
                   "of the goal pose below it count as missed")
    p.add_argument("--processes", type=int, default=2)
    p.add_argument("--data-dir", type=Path, default=None, help="default: FEUDALNAV_DATA_DIR or ./data of the checkout")
    p.set_defaults(func=run_goal_views_cli)


def _one(task: tuple[Any, ...]) -> tuple[str, float]:
    from sim_worker.goal_views.around_goals import write_house_views

    house, out, cfg, textures = task
    t0 = time.perf_counter()
    write_house_views(house, out, cfg, textures)
    return house.name, time.perf_counter() - t0


def _mine_one(task: tuple[Any, ...]) -> tuple[str, float]:
    from sim_worker.goal_views.mined import write_mined_views

    house, results, episodes, out, cfg, textures = task
    t0 = time.perf_counter()
    write_mined_views(house, results, episodes, out, cfg, textures)
    return house.name, time.perf_counter() - t0


def _map(fn: Any, tasks: list[Any], processes: int) -> list[Any]:
    if processes == 1 or len(tasks) < 2:
        return [fn(t) for t in tasks]
    with get_context("spawn").Pool(processes) as pool:
        return list(pool.imap_unordered(fn, tasks))


def run_mined_views(args: argparse.Namespace, settings: Any, houses: list[Any], out: Path, textures: Path) -> int:
    from sim_worker.episodes.splits import build_episodes, load_episodes
    from sim_worker.goal_views.mined import MineConfig, group_by_house, kind_counts, read_results

    if args.alpha_m is None:
        raise ValueError("--from-runs needs --alpha-m, the stop threshold the runs were made with")
    cfg = MineConfig(alpha_m=args.alpha_m, seed=args.seed)
    results = read_results(args.from_runs)
    build_episodes(args.split, settings.houses_dir, settings.episodes_dir, subset=args.subset)
    episodes = load_episodes(args.split, subset=args.subset, episodes_dir=settings.episodes_dir)
    by_name = {h.name: h for h in houses}
    grouped = group_by_house(results, episodes, list(by_name))
    tasks = [(by_name[name], rs, es, out, cfg, textures) for name, (rs, es) in sorted(grouped.items())]
    t0 = time.perf_counter()
    done = _map(_mine_one, tasks, args.processes)
    counts: dict[str, int] = {}
    for name, _ in done:
        for k, v in kind_counts(out / f"{name}.npz").items():
            counts[k] = counts.get(k, 0) + v
    (out / "config.json").write_text(json.dumps({"mined_from": [str(p) for p in args.from_runs], "subset": args.subset,
                                                 "config": cfg.__dict__}, default=str) + "\n")
    print(json.dumps({"out": str(out), "split": args.split, "houses": len(done), "episodes": len(results),
                      "views": counts, "seconds": round(time.perf_counter() - t0, 1)}))
    return 0


def run_goal_views_cli(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from services.settings import CommonSettings
    from sim_worker.goal_views.around_goals import GoalViewsConfig
    from sim_worker.house import splits
    from sim_worker.house.textures import texture_dir_of

    if args.processes < 1:
        raise ValueError(f"--processes must be >= 1, got {args.processes}")
    cfg = GoalViewsConfig(seed=args.seed)
    if args.goals_per_house is not None:
        if args.goals_per_house < 1:
            raise ValueError(f"--goals-per-house must be >= 1, got {args.goals_per_house}")
        cfg = replace(cfg, goals_per_house=args.goals_per_house)
    if args.walls is not None:
        if args.walls < 0:
            raise ValueError(f"--walls must be >= 0, got {args.walls}")
        cfg = replace(cfg, walls=args.walls)
    settings = CommonSettings(data_dir=args.data_dir) if args.data_dir else CommonSettings()
    splits.build_split(args.split, settings.houses_dir)
    houses = list(splits.load_split(args.split, settings.houses_dir))[: args.houses]
    out = Path(args.out).expanduser().resolve()
    out.mkdir(parents=True, exist_ok=True)
    textures = texture_dir_of(settings.data_dir)
    if args.from_runs:
        return run_mined_views(args, settings, houses, out, textures)
    tasks = [(h, out, cfg, textures) for h in houses]
    t0 = time.perf_counter()
    done = _map(_one, tasks, args.processes)
    (out / "config.json").write_text(cfg.fingerprint() + "\n")
    print(json.dumps({"out": str(out), "split": args.split, "houses": len(done),
                      "seconds": round(time.perf_counter() - t0, 1)}))
    return 0

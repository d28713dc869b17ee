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
    p.add_argument("--processes", type=int, default=2)
    p.add_argument("--data-dir", type=Path, default=None, help="default: FEUDALNAV_DATA_DIR or ./data of the checkout")
    p.set_defaults(func=run_goal_views_cli)


def _one(task: tuple[Any, ...]) -> tuple[str, float]:
    from sim_worker.goal_views import write_house_views

    house, out, cfg, textures = task
    t0 = time.perf_counter()
    write_house_views(house, out, cfg, textures)
    return house.name, time.perf_counter() - t0


def run_goal_views_cli(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from services.settings import CommonSettings
    from sim_worker.goal_views import GoalViewsConfig
    from sim_worker.house import splits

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
    textures = settings.data_dir / "cache" / "textures"
    tasks = [(h, out, cfg, textures) for h in houses]
    t0 = time.perf_counter()
    if args.processes == 1:
        done = [_one(t) for t in tasks]
    else:
        with get_context("spawn").Pool(args.processes) as pool:
            done = list(pool.imap_unordered(_one, tasks))
    (out / "config.json").write_text(cfg.fingerprint() + "\n")
    print(json.dumps({"out": str(out), "split": args.split, "houses": len(done),
                      "seconds": round(time.perf_counter() - t0, 1)}))
    return 0

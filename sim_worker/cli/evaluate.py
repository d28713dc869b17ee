"""`feudalnav eval`: evaluate an agent in-process on a subset of episodes and print Table 1."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

from services.agent_registry import agent_spec
from services.cli import agent_name, parse_key_values, processes_or_auto, usable_cores
from services.episodes import GENERATED_SPLITS, SPLIT_NAME_PATTERN, parse_per_cell, per_cell_range
from services.metrics import CURVATURES, DIFFICULTIES, format_table
from services.partner_options import check_partner, partner_mode_problem
from services.settings import CommonSettings


def split_name(value: str) -> str:
    """An argparse type: a split name that can be a folder name (letters, digits, '_', '.', '-')."""
    if not SPLIT_NAME_PATTERN.match(value):
        raise argparse.ArgumentTypeError(f"{value!r} is not a split name (letters, digits, '_', '.', '-', at most 128)")
    return value


def add_episode_selection(p: argparse.ArgumentParser) -> None:
    p.add_argument("--split", default="test", type=split_name,
                   help=f"{', '.join(GENERATED_SPLITS)} (built when missing), or the name of a split of your own under "
                        "DATA/episodes (`feudalnav episodes --split NAME --houses DIR` builds one)")
    p.add_argument("--subset", default="smoke", help="smoke (2 per cell), standard (100 per cell), dev (val only: 10 per "
                   "cell, where thresholds and design choices are made) or all")
    p.add_argument("--curvature", action="append", choices=CURVATURES, help="repeatable; default both")
    p.add_argument("--difficulty", action="append", choices=DIFFICULTIES, help="repeatable; default all three")
    p.add_argument("--per-cell", default=None, metavar="A:B",
                   help="only episodes A..B-1 of each curvature x difficulty cell of the subset")
    p.add_argument("--max-episodes", type=int, default=None)
    p.add_argument("--data-dir", type=Path, default=None, help="default: FEUDALNAV_DATA_DIR or ./data of the checkout")


def settings_from(args: argparse.Namespace) -> CommonSettings:
    return CommonSettings(data_dir=args.data_dir) if args.data_dir else CommonSettings()


def select_episodes(args: argparse.Namespace, settings: CommonSettings) -> list[Any]:
    from sim_worker.episodes.splits import build_episodes, load_episodes

    subset = None if args.subset == "all" else args.subset
    if args.split in GENERATED_SPLITS:
        build_episodes(args.split, settings.houses_dir, settings.episodes_dir, subset=subset)
    elif not (settings.episodes_dir / args.split).is_dir():
        raise ValueError(f"--split {args.split}: no such split ({settings.episodes_dir / args.split} does not exist); "
                         f"`feudalnav episodes --split {args.split} --houses DIR` builds it from a folder of house files")
    episodes = load_episodes(
        args.split, subset=subset, curvatures=args.curvature, difficulties=args.difficulty,
        episodes_dir=settings.episodes_dir,
    )
    if args.per_cell:
        episodes = per_cell_range(episodes, *parse_per_cell(args.per_cell))
    if args.max_episodes is not None:
        if args.max_episodes < 1:
            raise ValueError(f"--max-episodes must be >= 1, got {args.max_episodes}")
        episodes = episodes[: args.max_episodes]
    return episodes


def run_eval(args: argparse.Namespace) -> int:
    import os

    from services.metrics import pooled_goal_auc
    from sim_worker.evaluation.in_process import EvalConfig, result_rows, write_results
    from sim_worker.evaluation.parallel import evaluate_parallel, set_torch_threads

    settings = settings_from(args)
    options = parse_key_values(args.option or [], "--option")
    agent_spec(args.agent).check_options(options)  # an OptionError names each option at fault, before any episode runs
    partner = parse_key_values(args.partner or [], "--partner")
    if (why := partner_mode_problem(partner, args.hf_mode)) is not None:
        raise ValueError(f"--partner: {why} (--hf-mode)")
    check_partner(partner)
    episodes = select_episodes(args, settings)
    config = EvalConfig(
        agent=args.agent, options=options, houses_dir=settings.houses_dir,
        width=args.width, height=args.height, renderer=args.renderer, seed=args.seed, hf_mode=args.hf_mode,
        partner=partner or None,
    )
    t0 = time.perf_counter()

    def progress(n: int, total: int, run: Any) -> None:
        m = run.metrics
        print(f"[{n}/{total}] {run.episode.key} {run.episode.curvature}/{run.episode.difficulty}: "
              f"success={int(m.success)} spl={m.spl:.2f} steps={m.num_steps} d={m.euclidean_to_goal:.2f} m "
              f"reach={int(m.reach)} closest={m.min_euclidean_to_goal:.2f} m",
              file=sys.stderr, flush=True)

    if args.torch_threads is not None and args.torch_threads < 0:
        raise ValueError(f"--torch-threads must be >= 0, got {args.torch_threads}")
    if args.processes == 1:
        if args.torch_threads is not None:
            set_torch_threads(args.torch_threads or usable_cores())
        elif "OMP_NUM_THREADS" not in os.environ:
            set_torch_threads(usable_cores())
    runs = evaluate_parallel(episodes, config, args.processes, progress=None if args.quiet else progress,
                             threads=args.torch_threads or None)
    elapsed = time.perf_counter() - t0
    out = args.out or settings.runs_dir / f"eval_{args.agent}_{args.split}_{args.subset}"
    title = f"agent={args.agent} split={args.split} subset={args.subset} ({len(runs)} episodes, {elapsed:.1f} s)"
    summary = write_results(runs, out, houses_dir=None if args.no_pictures else settings.houses_dir, title=title)
    print(format_table(summary, title, goal_auc=pooled_goal_auc(result_rows(runs))[0]))
    print(f"per-episode results: {out / 'results.csv'} and {out / 'results.jsonl'}; pictures: {out / 'trajectories'}")
    return 0


def register(sub: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    p = sub.add_parser("eval", help="evaluate an agent in-process and print the Table 1 layout")
    p.add_argument("--agent", required=True, type=agent_name, help="a registered agent (`feudalnav agents` lists them)")
    p.add_argument("--option", action="append", metavar="KEY=VALUE", help="agent option / variant flag (repeatable)")
    add_episode_selection(p)
    p.add_argument("--width", type=int, default=None, help="camera width (default: the renderer's default)")
    p.add_argument("--height", type=int, default=None)
    p.add_argument("--renderer", default="tiny", choices=("tiny", "egl"))
    p.add_argument("--seed", type=int, default=0, help="job seed; per-episode seeds derive from it")
    p.add_argument("--hf-mode", default="none", choices=("none", "simulated"),
                   help="simulated: a simulated human partner nudges the agent through its landmark graph")
    p.add_argument("--partner", action="append", metavar="KEY=VALUE",
                   help="a parameter of the simulated partner (repeatable; services.partner_options lists them)")
    p.add_argument("--out", type=Path, default=None, help="output folder (default: <data>/runs/eval_...)")
    p.add_argument("--no-pictures", action="store_true", help="skip the per-episode top-down pictures")
    p.add_argument("--processes", type=processes_or_auto("--processes"), default=1, metavar="N|auto",
                   help="spread the episodes over N processes (auto: one per usable core), each with its share of the "
                        "usable cores for torch; results are those of one process, episode by episode")
    p.add_argument("--torch-threads", type=int, default=None, metavar="N",
                   help="threads of the agent's networks (torch's, and ONNX Runtime's on the onnx backend) per process "
                        "(0: every usable core). Default: every usable core for one process (OMP_NUM_THREADS, when set, "
                        "decides), one each with --processes, which on 2 cores runs faster than processes of two "
                        "threads each (bench/eval_peer.py; its figures in bench/results/service.json, 'peer')")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=run_eval)

"""`feudalnav train`: every FeudalNav network from demonstrations in the LAVN layout."""

from __future__ import annotations

import argparse
from pathlib import Path


def _run(args: argparse.Namespace) -> int:
    from agent_worker.training.pipeline import TimeBudgetExceeded, train

    try:
        out = train(args.preset, Path(args.demos), Path(args.out), resume=args.resume, seed=args.seed,
                    max_minutes=args.max_minutes, progress=not args.no_progress,
                    threads=args.threads, only=args.only)
    except TimeBudgetExceeded as err:
        print(f"feudalnav train: {err}")
        return 3
    print(f"weights and REPORT.md in {out}")
    return 0


def _synthetic(args: argparse.Namespace) -> int:
    from agent_worker.data.synthetic_lavn import SyntheticSpec, write_synthetic_lavn

    spec = SyntheticSpec(n_envs=args.envs, trajs_per_env=args.trajs, frames_per_traj=args.frames, seed=args.seed)
    folders = write_synthetic_lavn(Path(args.out), spec)
    print(f"{len(folders)} synthetic trajectories in {args.out}")
    return 0


def register(sub: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    p = sub.add_parser("train", help="train the FeudalNav networks from LAVN-layout demonstrations")
    p.add_argument("--preset", choices=("tiny", "full"), default="tiny")
    p.add_argument("--demos", required=True, help="folder holding traj_<SCENE>/worker_graph.json trajectories")
    p.add_argument("--out", required=True, help="output folder: weights, manifest.json, REPORT.md (+ _work/)")
    p.add_argument("--resume", action="store_true", help="continue from the last finished stage or epoch")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-minutes", type=float, default=None,
                   help="stop at the next checkpoint after this long (exit 3); continue later with --resume")
    p.add_argument("--threads", type=int, default=None,
                   help="torch CPU threads (default: the preset's; tiny uses 1, full torch's default)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--only", choices=("bc", "waynet"), default=None,
                   help="only this stage (and the index it reads), added to the trained checkpoint already in --out: "
                   "bc trains the behaviour-cloning baseline beside committed FeudalNav weights; waynet trains the "
                   "preset's no-MPM WayNet variants the checkpoint lacks (ablation rows), its other weights kept")
    p.set_defaults(func=_run)

    q = sub.add_parser("synthetic-demos", help="write synthetic LAVN-layout demonstrations (tests, smoke runs)")
    q.add_argument("--out", required=True)
    q.add_argument("--envs", type=int, default=3)
    q.add_argument("--trajs", type=int, default=2, help="trajectories per environment")
    q.add_argument("--frames", type=int, default=40, help="frames per trajectory")
    q.add_argument("--seed", type=int, default=0)
    q.set_defaults(func=_synthetic)

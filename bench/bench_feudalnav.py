"""FeudalNav and its ablation variants on a test subset, in process, with the default (committed) weights.

For each variant: the Table 1 layout, overall success/SPL, and the agent's own time per step (act on rendered
views, the networks plus goal matching, one torch thread). Then the paper's human-feedback protocol: the
episodes the full model failed are run again with the simulated human partner (hf_mode "simulated"), and the
table is recomputed with those reruns in place. Episodes are spread over --processes spawned processes, one
torch thread each. Records everything with the machine to bench/results/feudalnav.json.

Run: python bench/bench_feudalnav.py [--subset smoke] [--processes 2] [--variants feudalnav no_mpm ...]
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchlib import machine_info, record  # noqa: E402

from services.episodes import Episode  # noqa: E402
from services.metrics import format_table, summarize  # noqa: E402
from services.settings import CommonSettings  # noqa: E402
from services.signals import die_with_parent  # noqa: E402

# the paper's ablations (WayNet inputs, no MPM, the Det worker) and the full model
VARIANTS: dict[str, dict[str, Any]] = {
    "feudalnav": {},
    "no_mpm": {"mpm": False},
    "rgb": {"waynet_input": "rgb"},
    "3rgbd": {"waynet_input": "3rgbd"},
    "det_worker": {"worker": "det"},
}


def _shard(job: tuple[list[Episode], dict[str, Any], str, str, str, dict[str, Any] | None]) -> list[dict[str, Any]]:
    from sim_worker.evaluation.in_process import EvalConfig, evaluate

    episodes, options, houses_dir, hf_mode, agent, partner = job
    threads = {} if agent == "random" else {"threads": 1}
    config = EvalConfig(agent=agent, options={**options, **threads}, houses_dir=Path(houses_dir), hf_mode=hf_mode,
                        partner=partner)
    return [r.result_dict() for r in evaluate(episodes, config)]


def run_variant(episodes: list[Episode], options: dict[str, Any], houses_dir: Path, processes: int,
                hf_mode: str = "none", agent: str = "feudalnav", partner: dict[str, Any] | None = None,
                shard: Callable[[tuple[Any, ...]], list[dict[str, Any]]] = _shard,
                ) -> tuple[list[dict[str, Any]], float]:
    """The episodes' results in their order and the seconds taken, on ``processes`` spawned processes that die with
    this one; ``shard`` runs one process's share (a module-level function: the pool pickles it)."""
    shards = [episodes[i::processes] for i in range(processes) if episodes[i::processes]]
    t0 = time.perf_counter()
    with multiprocessing.get_context("spawn").Pool(len(shards), initializer=die_with_parent, initargs=(os.getpid(),)) as pool:
        parts = pool.map(shard, [(s, options, str(houses_dir), hf_mode, agent, partner) for s in shards])
    seconds = time.perf_counter() - t0
    by_key = {r["episode_key"]: r for part in parts for r in part}
    return [by_key[e.key] for e in episodes], seconds


def walk_views(houses_dir: Path, episodes: list[Episode], n: int) -> list[tuple[Any, list[Any]]]:
    """Per episode its goal view and n views rendered along a random walk from its start."""
    import numpy as np

    from services.nav_types import Action
    from sim_worker.world.env import EnvCache

    cache = EnvCache(houses_dir)
    out = []
    try:
        for ep in episodes:
            env = cache.env(ep.scene_id)
            goal = env.observe(ep.goal)
            env.reset(ep.start)
            rng = np.random.default_rng(0)
            views = []
            for _ in range(n):
                views.append(env.observe())
                env.step(Action(int(rng.integers(1, 4))))
            out.append((goal, views))
    finally:
        cache.close()
    return out


def agent_step_ms(episode: Episode, options: dict[str, Any], houses_dir: Path, n: int = 60) -> float:
    """The agent alone: act() on n rendered views along a random walk from the episode's start."""
    from agent_worker.feudalnav.agent import make_agent

    [(goal, views)] = walk_views(houses_dir, [episode], n)
    agent = make_agent(**options, threads=1)
    agent.reset(goal, seed=0)
    agent.act(views[0])  # warm-up
    t0 = time.perf_counter()
    for v in views:
        agent.act(v)
    return 1000 * (time.perf_counter() - t0) / n


def _rows(results: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [{"curvature": r["curvature"], "difficulty": r["difficulty"], **r["metrics"]} for r in results]


def _overall(results: list[dict[str, Any]]) -> dict[str, float]:
    n = max(len(results), 1)
    return {"success_pct": 100 * sum(r["metrics"]["success"] for r in results) / n,
            "spl_pct": 100 * sum(r["metrics"]["spl"] for r in results) / n,
            "mean_steps": sum(r["metrics"]["num_steps"] for r in results) / n}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--subset", default="smoke")
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument("--processes", type=int, default=max(1, len(os.sched_getaffinity(0))))
    ap.add_argument("--max-episodes", type=int, default=None)
    ap.add_argument("--no-feedback", action="store_true", help="skip the simulated-human rerun of the failures")
    ap.add_argument("--checkpoint", default=None, help="weights folder (default: the committed agent_worker/weights)")
    ap.add_argument("--data-dir", type=Path, default=None)
    args = ap.parse_args()
    extra = {"checkpoint": args.checkpoint} if args.checkpoint else {}
    if args.processes < 1:
        ap.error("--processes must be >= 1")
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from sim_worker.episodes.splits import build_episodes, load_episodes

    settings = CommonSettings(data_dir=args.data_dir) if args.data_dir else CommonSettings()
    build_episodes("test", settings.houses_dir, settings.episodes_dir, subset=args.subset)
    episodes = load_episodes("test", subset=args.subset, episodes_dir=settings.episodes_dir)[: args.max_episodes]
    figures: dict[str, Any] = {}
    full_results: list[dict[str, Any]] | None = None
    for name in args.variants:
        options = {**VARIANTS[name], **extra}
        results, seconds = run_variant(episodes, options, settings.houses_dir, args.processes)
        step_ms = agent_step_ms(episodes[0], options, settings.houses_dir)
        figures[name] = {"options": options, "episodes": len(results), "seconds": seconds, **_overall(results),
                         "agent_step_ms": step_ms, "table": [c.__dict__ for c in summarize(_rows(results))]}
        print(format_table(summarize(_rows(results)), f"{name} {options} on test/{args.subset}: {len(results)} episodes, "
                           f"{seconds:.0f} s, agent {step_ms:.1f} ms/step"))
        print(f"{name}: success {figures[name]['success_pct']:.1f} %, SPL {figures[name]['spl_pct']:.1f} %\n", flush=True)
        if name == "feudalnav":
            full_results = results
    if full_results is not None and not args.no_feedback:
        failed = [e for e, r in zip(episodes, full_results) if not r["metrics"]["success"]]
        merged = list(full_results)
        reruns: list[dict[str, Any]] = []
        seconds = 0.0
        if failed:
            reruns, seconds = run_variant(failed, dict(extra), settings.houses_dir, args.processes, hf_mode="simulated")
            again = {r["episode_key"]: r for r in reruns}
            merged = [again.get(r["episode_key"], r) for r in full_results]
        interventions = sum(len(r["agent_info"].get("interventions", [])) for r in reruns)
        figures["feudalnav_with_simulated_feedback"] = {
            "rerun_episodes": len(failed), "rerun_seconds": seconds, "interventions": interventions,
            "recovered": sum(int(r["metrics"]["success"]) for r in reruns), **_overall(merged),
            "table": [c.__dict__ for c in summarize(_rows(merged))]}
        print(format_table(summarize(_rows(merged)), f"feudalnav + simulated human on its {len(failed)} failures "
                           f"({interventions} interventions)"))
    path = record("feudalnav", {"machine": machine_info(("torch", "pybullet", "numpy", "opencv-python-headless")),
                                "subset": args.subset, "processes": args.processes,
                                "checkpoint": args.checkpoint or "agent_worker/weights", "variants": figures})
    print(f"recorded {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""In-process evaluation: run an agent on a set of episodes and write per-episode results and pictures.

This is the reference the distributed service is checked against: same episodes, same agent, same
seeds give the same numbers, episode by episode.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from services.episodes import Episode, episode_seed
from services.metrics import CellSummary, format_table, pooled_goal_auc, summarize
from services.nav_types import MAX_EPISODE_STEPS
from services.results_csv import write_results_csv
from sim_worker.world.env import EnvCache, house_file
from sim_worker.house.schema import House, load_house
from sim_worker.evaluation.loop import EpisodeRun, build_agent, run_episode

log = logging.getLogger(__name__)

@dataclass(frozen=True)
class EvalConfig:
    agent: str
    options: Mapping[str, Any]
    houses_dir: Path
    width: int | None = None
    height: int | None = None
    renderer: str = "tiny"
    seed: int = 0
    max_steps: int = MAX_EPISODE_STEPS
    hf_mode: str = "none"  # or "simulated": a SimulatedHuman nudges the agent (sim_worker.evaluation.simulated_human)
    partner: Mapping[str, Any] | None = None  # the SimulatedHuman's parameters other than its defaults


def evaluate(
    episodes: Sequence[Episode],
    config: EvalConfig,
    progress: Callable[[int, int, EpisodeRun], None] | None = None,
    on_episode: Callable[[int, EpisodeRun], None] | None = None,
) -> list[EpisodeRun]:
    """Run every episode in order (grouped by house so each house is built once); `on_episode(i, run)` hears of
    each as it ends, with its index in `episodes`."""
    order = sorted(range(len(episodes)), key=lambda i: (episodes[i].scene_id, i))
    runs: dict[int, EpisodeRun] = {}
    cache = EnvCache(config.houses_dir, config.width, config.height, config.renderer, capacity=1)
    try:
        for n, i in enumerate(order, 1):
            ep = episodes[i]
            env = cache.env(ep.scene_id)
            agent = build_agent(config.agent, config.options, env, ep)
            run = run_episode(env, ep, agent, seed=episode_seed(config.seed, ep.key), max_steps=config.max_steps,
                              hf_mode=config.hf_mode, partner=config.partner)
            runs[i] = run
            if on_episode is not None:
                on_episode(i, run)
            if progress is not None:
                progress(n, len(episodes), run)
    finally:
        cache.close()
    return [runs[i] for i in range(len(episodes))]


def result_rows(runs: Sequence[EpisodeRun]) -> list[dict[str, Any]]:
    """One flat row per run (the metrics and the goal trace): summarize()'s input, as the service's rows."""
    rows = []
    for r in runs:
        row: dict[str, Any] = {
            "scene_id": r.episode.scene_id, "episode_id": r.episode.episode_id,
            "curvature": r.episode.curvature, "difficulty": r.episode.difficulty,
        }
        row.update(r.metrics.as_dict())
        row["goal_trace"] = r.goal_trace
        rows.append(row)
    return rows


def write_results(
    runs: Sequence[EpisodeRun], out_dir: Path, *, houses_dir: Path | None = None, title: str = ""
) -> list[CellSummary]:
    """results.jsonl (with trajectories and goal traces), results.csv, summary.json, table.txt (Table 1 and the
    diagnostics); with houses_dir, a PNG per episode."""
    out_dir.mkdir(parents=True, exist_ok=True)
    with open(out_dir / "results.jsonl", "w") as fh:
        for r in runs:
            fh.write(json.dumps(r.result_dict()) + "\n")
    rows = result_rows(runs)
    with open(out_dir / "results.csv", "w", newline="") as fh:
        write_results_csv(fh, rows)  # the api's per-episode CSV schema
    summary = summarize(rows)
    (out_dir / "summary.json").write_text(json.dumps([c.__dict__ for c in summary], indent=1) + "\n")
    (out_dir / "table.txt").write_text(format_table(summary, title, goal_auc=pooled_goal_auc(rows)[0]) + "\n")
    if houses_dir is not None:
        draw_trajectories(runs, out_dir / "trajectories", houses_dir)
    return summary


def draw_trajectories(runs: Sequence[EpisodeRun], out_dir: Path, houses_dir: Path) -> list[Path]:
    """A top-down picture per episode: the house, start, goal and the path the agent took."""
    from sim_worker.house.topdown import save_map_png

    out_dir.mkdir(parents=True, exist_ok=True)
    houses: dict[str, House] = {}
    written = []
    for r in runs:
        sid = r.episode.scene_id
        if sid not in houses:
            houses[sid] = load_house(house_file(houses_dir, sid))
        path = out_dir / f"{sid}_{r.episode.episode_id}.png"
        save_map_png(
            houses[sid], path,
            trajectory=[(s.x, s.y) for s in r.trajectory], start=r.episode.start, goal=r.episode.goal,
        )
        written.append(path)
    return written

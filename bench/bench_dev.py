"""FeudalNav in closed loop on the val `dev` subset (60 episodes, 10 per cell): where thresholds and design
choices are made. Prints, per run, the Table 1 layout and the diagnostics that say which half of the agent fails:
reach (the path came within 1 m of the goal), stop precision and false stops, the closest approach, dithering
(consecutive left-right / right-left turn pairs over the first 200 actions) and forward share, collisions.
Appends each run, labelled, with the machine, to bench/results/dev.json (runs of other labels are kept).

Run: python bench/bench_dev.py --label NAME [--agent feudalnav|bc|random] [--option KEY=VALUE ...] [--checkpoint DIR]
     [--processes 2]
     python bench/bench_dev.py --table | --pooled LABEL LABEL ...   (the recorded runs, as markdown / pooled)
     python bench/bench_dev.py --compare BASE LABEL [--compare BASE2 LABEL2 ...]   (paired: LABEL minus BASE, and all
     the pairs pooled, each with its 95 % stratified paired bootstrap interval)
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench_feudalnav import _rows, run_variant  # noqa: E402
from benchlib import RESULTS_DIR, machine_info  # noqa: E402
from paper_paired import BOTH, compare, per_episode  # noqa: E402
from paper_tables import FAILURE_KINDS, failure_kind  # noqa: E402

from services.cli import parse_key_values  # noqa: E402
from services.episodes import parse_per_cell, per_cell_range  # noqa: E402
from services.metrics import format_table, pooled_goal_auc, summarize  # noqa: E402
from services.nav_types import SUCCESS_DISTANCE_M  # noqa: E402
from services.settings import CommonSettings  # noqa: E402

TURNS = {2, 3}  # services.nav_types.Action: TURN_LEFT, TURN_RIGHT


def diagnostics(results: list[dict[str, Any]], goals: dict[str, tuple[float, float]]) -> dict[str, float]:
    """Figures over episodes from their trajectories: what the README and REPORT.md quote for the dev runs."""
    n = max(len(results), 1)
    reach, closest, dither, forward, stops, good_stops, coll, false_at = 0, [], [], [], 0, 0, [], []
    kinds, passed_best = dict.fromkeys(FAILURE_KINDS, 0), []
    for r in results:
        if (kind := failure_kind(r["metrics"])) is not None:
            kinds[kind] += 1
            trace = r.get("goal_trace") or {}
            near = [c for c, w in zip(trace.get("confidence", []), trace.get("within", [])) if w and c is not None]
            if kind == "passed" and near:
                passed_best.append(round(max(near), 3))
        gx, gy = goals[r["episode_key"]]
        traj = r["trajectory"]
        d = [math.hypot(p[0] - gx, p[1] - gy) for p in traj]
        closest.append(min(d))
        reach += int(min(d) <= SUCCESS_DISTANCE_M)
        acts = [int(p[3]) for p in traj[1:201]]
        pairs = list(zip(acts, acts[1:]))
        dither.append(sum(a in TURNS and b in TURNS and a != b for a, b in pairs) / max(len(pairs), 1))
        forward.append(sum(a == 1 for a in acts) / max(len(acts), 1))
        if r["metrics"]["stopped"]:
            stops += 1
            good_stops += int(r["metrics"]["euclidean_to_goal"] <= SUCCESS_DISTANCE_M)
            if r["metrics"]["euclidean_to_goal"] > SUCCESS_DISTANCE_M:
                false_at.append(r["metrics"]["euclidean_to_goal"])
        coll.append(r["metrics"]["collisions"])
    closest.sort()
    return {
        "success_pct": 100 * sum(r["metrics"]["success"] for r in results) / n,
        "spl_pct": 100 * sum(r["metrics"]["spl"] for r in results) / n,
        "reach_pct": 100 * reach / n,
        "stops": stops,
        "stop_precision_pct": 100 * good_stops / stops if stops else float("nan"),
        "false_stop_pct": 100 * (stops - good_stops) / n,
        "median_closest_m": closest[len(closest) // 2] if closest else float("nan"),
        # false stops just past the success radius: what a stop label ending before 1 m could turn into successes
        "false_stops_within_1_25m": sum(d <= 1.25 for d in false_at),
        "dither_pct": 100 * sum(dither) / n,
        "forward_pct": 100 * sum(forward) / n,
        "mean_collisions": sum(coll) / n,
        "max_collisions": max(coll, default=0),  # a few episodes pressing on an obstacle can carry the mean
        "failures": kinds,
        # per episode that came within 1 m and never stopped: the highest goal confidence it had there (against
        # alpha_m: how far the stop rule was from holding)
        "passed_best_confidence": sorted(passed_best, reverse=True),
        "mean_steps": sum(r["metrics"]["num_steps"] for r in results) / n,
        # agent_worker.feudalnav.unstuck: escapes started and forward moves that did not move the camera
        "mean_escapes": sum(r.get("agent_info", {}).get("escapes", 0) for r in results) / n,
        "mean_blocked_moves": sum(r.get("agent_info", {}).get("blocked_moves", 0) for r in results) / n,
        # agent_worker.feudalnav.clearance: forward moves turned aside
        "mean_clearance_turns": sum(r.get("agent_info", {}).get("clearance_turns", 0) for r in results) / n,
    }


def pooled(path: Path, labels: list[str]) -> dict[str, Any]:
    """Success, SPL, stop precision and false stops over the episodes of several recorded runs together (e.g. dev and
    the second val sample of one agent: 180 episodes, where one 60-episode run cannot tell two heads apart)."""
    runs = json.loads(path.read_text())["runs"]
    missing = [lab for lab in labels if lab not in runs]
    if missing:
        raise SystemExit(f"--pooled: no run {missing} in {path} (recorded: {', '.join(runs)})")
    chosen = [runs[lab] for lab in labels]
    n = sum(r["episodes"] for r in chosen)
    stops = sum(r["stops"] for r in chosen)
    good = sum(r["stops"] * r["stop_precision_pct"] / 100 for r in chosen if r["stops"])
    return {"runs": labels, "episodes": n,
            "success_pct": sum(r["success_pct"] * r["episodes"] for r in chosen) / n,
            "spl_pct": sum(r["spl_pct"] * r["episodes"] for r in chosen) / n,
            "stop_precision_pct": 100 * good / stops if stops else float("nan"),
            "false_stop_pct": 100 * (stops - good) / n}


def run_episodes(label: str, run: dict[str, Any], runs_dir: Path) -> dict[str, list[Any]]:
    """A recorded run's per-episode outcomes: from dev.json, or (runs recorded before it kept them) from the
    run's per-episode file in the data folder."""
    if run.get("per_episode"):
        return run["per_episode"]
    path = runs_dir / f"dev_{label}.jsonl"
    if not path.is_file():
        raise SystemExit(f"--compare: run {label!r} has no per-episode outcomes in dev.json and {path} is missing")
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return per_episode([{**r, **r["metrics"]} for r in rows])


def paired_lines(path: Path, pairs: list[list[str]], runs_dir: Path) -> list[str]:
    """Success and SPL of each LABEL minus its BASE, episode by episode, and of all pairs pooled (dev with the second
    val sample, say: each episode paired with itself, the six cells as strata)."""
    runs = json.loads(path.read_text())["runs"]
    for pair in pairs:
        for lab in pair:
            if lab not in runs:
                raise SystemExit(f"--compare: no run {lab!r} in {path} (recorded: {', '.join(runs)})")
    recs = [[{"per_episode": run_episodes(lab, runs[lab], runs_dir)} for lab in pair] for pair in pairs]
    pooled_recs = [{"per_episode": {f"{n}:{k}": v for n, (a, _) in enumerate(recs) for k, v in a["per_episode"].items()}},
                   {"per_episode": {f"{n}:{k}": v for n, (_, b) in enumerate(recs) for k, v in b["per_episode"].items()}}]
    lines = []
    for name, (a, b) in [*((f"{b} - {a}", r) for (a, b), r in zip(pairs, recs)),
                         *([("pooled", pooled_recs)] if len(pairs) > 1 else [])]:
        parts = []
        for metric in ("success", "spl"):
            d = compare(a, b, BOTH, metric)
            parts.append("-" if d is None else f"{metric} {100 * d.difference:+.1f} [{100 * d.low:+.1f}, "
                         f"{100 * d.high:+.1f}] over {d.episodes} episodes, {d.better} better, {d.worse} worse")
        lines.append(f"{name}: " + "; ".join(parts))
    return lines


def markdown_table(path: Path) -> str:
    """The recorded runs as the markdown table REPORT.md quotes."""
    runs = json.loads(path.read_text())["runs"]
    lines = ["| run | options | success % | SPL % | reach % | stops | stop precision % | false stops % | "
             "left-right pairs % | forward % | collisions | goal AUC |", "| --- " * 12 + "|"]
    for label, r in runs.items():
        opts = ", ".join(f"{k}={v}" for k, v in r["options"].items() if k != "checkpoint") or "defaults"
        if "checkpoint" in r["options"] and Path(r["options"]["checkpoint"]).name != "weights":
            opts += f" ({Path(r['options']['checkpoint']).name})"
        auc = r.get("goal_auc")
        if r.get("subset", "dev") != "dev":
            opts += f"; {r['subset']} episodes {r.get('per_cell', 'all')} of each cell"
        if r.get("agent", "feudalnav") != "feudalnav":
            opts = f"agent {r['agent']}; {opts}"
        if r.get("note"):
            opts += f"; {r['note']}"
        lines.append(f"| {label} | {opts} | {r['success_pct']:.1f} | {r['spl_pct']:.1f} | {r['reach_pct']:.1f} | "
                     f"{r['stops']} | {r['stop_precision_pct']:.1f} | {r['false_stop_pct']:.1f} | {r['dither_pct']:.1f} | "
                     f"{r['forward_pct']:.1f} | {r['mean_collisions']:.0f} | "
                     f"{'-' if auc is None or auc != auc else f'{auc:.2f}'} |")
    return "\n".join(lines)


def per_cell(episodes: list[Any], spec: str | None) -> list[Any]:
    """Episodes A..B-1 of each (curvature, difficulty) cell, in the subset's order (``spec`` "A:B"; None: all)."""
    if spec is None:
        return list(episodes)
    try:
        return per_cell_range(episodes, *parse_per_cell(spec))
    except ValueError as err:
        raise SystemExit(f"--per-cell: {err}") from None


def effective_options(agent: str, options: dict[str, Any]) -> dict[str, Any]:
    """The options the agent is really built with (its defaults filled in; FeudalNav's thresholds resolved)."""
    from dataclasses import asdict

    from services.agent_registry import make_agent

    resolved = make_agent(agent, options)
    if agent == "feudalnav":
        return {**asdict(resolved.options), "alpha_m": resolved.alpha_m, "alpha_k": resolved.alpha_k}
    return asdict(resolved.options) if agent == "bc" else dict(options)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--table", action="store_true", help="print bench/results/dev.json's runs as markdown and exit")
    ap.add_argument("--pooled", nargs="+", metavar="LABEL", help="print the recorded runs LABEL... pooled and exit")
    ap.add_argument("--compare", nargs=2, action="append", metavar=("BASE", "LABEL"),
                    help="print LABEL minus BASE (recorded runs on the same episodes), paired, and exit")
    ap.add_argument("--label", help="name of this run in bench/results/dev.json")
    ap.add_argument("--agent", default="feudalnav", choices=("feudalnav", "bc", "random"),
                    help="the agent (default feudalnav; bc: the behaviour-cloning baseline)")
    ap.add_argument("--option", action="append", default=[], metavar="KEY=VALUE", help="agent option (JSON value)")
    ap.add_argument("--checkpoint", default=None, help="weights folder (default: the committed agent_worker/weights)")
    ap.add_argument("--split", default="val", choices=("val", "test"))
    ap.add_argument("--subset", default="dev")
    ap.add_argument("--max-episodes", type=int, default=None)
    ap.add_argument("--per-cell", default=None, metavar="A:B",
                    help="only episodes A..B-1 of each cell of the subset (e.g. --subset standard --per-cell 10:30: the "
                    "20 val episodes per cell after dev's 10, a second sample for a decision dev alone cannot make)")
    ap.add_argument("--processes", type=int, default=max(1, len(os.sched_getaffinity(0))))
    ap.add_argument("--data-dir", type=Path, default=None)
    args = ap.parse_args()
    if args.table:
        print(markdown_table(RESULTS_DIR / "dev.json"))
        return 0
    if args.pooled:
        print(json.dumps({k: round(v, 1) if isinstance(v, float) else v
                          for k, v in pooled(RESULTS_DIR / "dev.json", args.pooled).items()}))
        return 0
    if args.compare:
        data_dir = args.data_dir or CommonSettings().data_dir
        print("\n".join(paired_lines(RESULTS_DIR / "dev.json", args.compare, data_dir / "runs")))
        return 0
    if not args.label:
        ap.error("--label is required to run")
    if args.processes < 1:
        ap.error("--processes must be >= 1")
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from sim_worker.episodes.splits import build_episodes, load_episodes

    try:
        options = parse_key_values(args.option, "--option")
    except ValueError as err:
        raise SystemExit(str(err)) from None
    if args.checkpoint:
        options["checkpoint"] = str(Path(args.checkpoint).resolve())
    settings = CommonSettings(data_dir=args.data_dir) if args.data_dir else CommonSettings()
    build_episodes(args.split, settings.houses_dir, settings.episodes_dir, subset=args.subset)
    episodes = load_episodes(args.split, subset=args.subset, episodes_dir=settings.episodes_dir)
    episodes = per_cell(episodes, args.per_cell)[: args.max_episodes]
    effective = effective_options(args.agent, options)
    results, seconds = run_variant(episodes, options, settings.houses_dir, args.processes, agent=args.agent)
    goals = {e.key: (e.goal.x, e.goal.y) for e in episodes}
    figures = diagnostics(results, goals)
    rows = [{**row, "goal_trace": r.get("goal_trace")} for row, r in zip(_rows(results), results)]
    figures["goal_auc"], figures["goal_steps"] = pooled_goal_auc(rows)
    table = summarize(rows)
    print(format_table(table, f"{args.label} {args.agent} {options} on {args.split}/{args.subset}: {len(results)} episodes, "
                       f"{seconds:.0f} s", goal_auc=figures["goal_auc"]))
    print(json.dumps({k: round(v, 2) if isinstance(v, float) else v for k, v in figures.items()}))
    runs_dir = settings.data_dir / "runs"
    runs_dir.mkdir(parents=True, exist_ok=True)
    with open(runs_dir / f"dev_{args.label}.jsonl", "w") as fh:  # per episode, trajectories and traces included
        for r in results:
            fh.write(json.dumps(r) + "\n")
    path = RESULTS_DIR / "dev.json"
    body = json.loads(path.read_text()) if path.is_file() else {"benchmark": "dev", "runs": {}}
    body["runs"][args.label] = {
        "when": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "split": args.split, "subset": args.subset,
        **({"per_cell": args.per_cell} if args.per_cell else {}),
        "episodes": len(results), "seconds": round(seconds, 1), "processes": args.processes, "agent": args.agent,
        "options": options,
        "effective_options": effective,
        "machine": machine_info(("torch", "pybullet")), **figures, "table": [c.__dict__ for c in table],
        # [curvature, difficulty, success, spl] by episode: what --compare pairs
        "per_episode": per_episode([{**r, **r["metrics"]} for r in results]),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(body, indent=1, default=float) + "\n")
    print(f"recorded {path} [{args.label}]")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

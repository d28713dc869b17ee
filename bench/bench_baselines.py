"""Oracle and random baselines on a test subset (default: standard, 100 episodes per cell).

Issue targets: the oracle reaches >= 99 % success, random stays below 10 %. Prints both Table 1 layouts
and records them with the machine to bench/results/baselines.json.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from benchlib import machine_info, record  # noqa: E402

from services.metrics import format_table, summarize  # noqa: E402
from services.settings import CommonSettings  # noqa: E402
from sim_worker.episodes.splits import build_episodes, load_episodes  # noqa: E402
from sim_worker.evaluation.in_process import EvalConfig, evaluate, result_rows  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--subset", default="standard")
    parser.add_argument("--agents", nargs="+", default=["oracle", "random"])
    parser.add_argument("--data-dir", type=Path, default=None)
    args = parser.parse_args()
    settings = CommonSettings(data_dir=args.data_dir) if args.data_dir else CommonSettings()
    build_episodes("test", settings.houses_dir, settings.episodes_dir, subset=args.subset)
    episodes = load_episodes("test", subset=args.subset, episodes_dir=settings.episodes_dir)
    figures = {}
    for agent in args.agents:
        t0 = time.perf_counter()
        runs = evaluate(episodes, EvalConfig(agent=agent, options={}, houses_dir=settings.houses_dir))
        seconds = time.perf_counter() - t0
        summary = summarize(result_rows(runs))
        print(format_table(summary, f"{agent} on test/{args.subset}: {len(runs)} episodes, {seconds:.0f} s"))
        overall = 100.0 * sum(r.metrics.success for r in runs) / len(runs)
        print(f"{agent}: overall success {overall:.1f} %\n")
        figures[agent] = {
            "episodes": len(runs), "seconds": seconds, "overall_success_pct": overall,
            "table": [c.__dict__ for c in summary],
            "failures": [r.episode.key for r in runs if not r.metrics.success][:50],
        }
    path = record("baselines", {"machine": machine_info(("pybullet", "numpy")), "subset": args.subset, "agents": figures})
    print(f"recorded {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

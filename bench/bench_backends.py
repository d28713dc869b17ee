"""The same answers from the inference backends (issue 27, item 3): each agent's episodes run in process with
`backend=torch`, `onnx` and `onnx-int8` (--backends) on the same episodes and seeds, each compared with torch step by
step: how many episodes took
another action anywhere, at which step they first parted, how far the goal confidences were apart before that (as the goal traces keep them: rounded to
services.metrics.CONFIDENCE_DECIMALS, 3; tests/test_agent_backends.py compares the networks' raw outputs), and
success / SPL of both with 95 % intervals (Wilson; normal approximation), with each backend's wall time.

Run: python bench/bench_backends.py [--targets feudalnav:test/smoke,feudalnav:val/dev,bc:test/smoke] [--processes 2]
    [--backends torch,onnx,onnx-int8] [--out backends]
Records bench/results/<out>.json.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench_feudalnav import run_variant  # noqa: E402
from benchlib import machine_info, record  # noqa: E402

from services.agent_options import INFERENCE_BACKENDS  # noqa: E402
from services.metrics import mean_interval, wilson_interval  # noqa: E402
from services.settings import CommonSettings  # noqa: E402

TARGETS = "feudalnav:test/smoke,feudalnav:val/dev,bc:test/smoke"


def compare(a: list[dict[str, Any]], b: list[dict[str, Any]]) -> dict[str, Any]:
    """Episode by episode (same order): actions, and the goal confidences up to the first other action."""
    parted, first_steps, conf_diff, steps = [], [], 0.0, 0
    for x, y in zip(a, b):
        ax, ay = [int(p[3]) for p in x["trajectory"][1:]], [int(p[3]) for p in y["trajectory"][1:]]
        same = next((i for i, (p, q) in enumerate(zip(ax, ay)) if p != q), None)
        if same is None and len(ax) != len(ay):
            same = min(len(ax), len(ay))
        common = len(ax) if same is None else same
        steps += common
        cx = (x.get("goal_trace") or {}).get("confidence") or []
        cy = (y.get("goal_trace") or {}).get("confidence") or []
        diffs = [abs(p - q) for p, q in zip(cx[:common], cy[:common]) if p is not None and q is not None]
        conf_diff = max([conf_diff, *diffs])
        if same is not None:
            parted.append(x["episode_key"])
            first_steps.append(same)
    return {"episodes": len(a), "episodes_with_another_action": len(parted), "parted": parted,
            "first_other_action_at_step": first_steps, "steps_compared_before_parting": steps,
            "max_goal_confidence_difference_before_parting": conf_diff}


def figures(results: list[dict[str, Any]], seconds: float) -> dict[str, Any]:
    success = [float(r["metrics"]["success"]) for r in results]
    spl = [float(r["metrics"]["spl"]) for r in results]
    lo, hi = wilson_interval(sum(success), len(success))
    m, plo, phi = mean_interval(spl)
    steps = sum(int(r["metrics"]["num_steps"]) for r in results)
    return {"success_pct": 100 * sum(success) / len(success), "success_ci_pct": [100 * lo, 100 * hi],
            "spl_pct": 100 * m, "spl_ci_pct": [100 * plo, 100 * phi], "steps": steps, "seconds": seconds,
            "steps_per_s": steps / seconds}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--targets", default=TARGETS, help="AGENT:SPLIT/SUBSET,...")
    ap.add_argument("--processes", type=int, default=max(1, len(os.sched_getaffinity(0))))
    ap.add_argument("--backends", default=",".join(INFERENCE_BACKENDS), help="torch first, then those compared with it")
    ap.add_argument("--out", default="backends")
    args = ap.parse_args()
    backends = args.backends.split(",")
    if backends[0] != "torch" or len(backends) < 2 or not set(backends) <= set(INFERENCE_BACKENDS):
        ap.error(f"--backends: torch, then one or more of {INFERENCE_BACKENDS[1:]}")
    from sim_worker.episodes.splits import build_episodes, load_episodes

    settings = CommonSettings()
    out: list[dict[str, Any]] = []
    for target in args.targets.split(","):
        agent, _, where = target.partition(":")
        split, _, subset = where.partition("/")
        build_episodes(split, settings.houses_dir, settings.episodes_dir, subset=subset)
        episodes = load_episodes(split, subset=subset, episodes_dir=settings.episodes_dir)
        runs = {}
        for backend in backends:
            results, seconds = run_variant(episodes, {"backend": backend}, settings.houses_dir, args.processes, agent=agent)
            runs[backend] = (results, seconds)
            f = figures(results, seconds)
            print(f"{agent} {split}/{subset} {backend:5s}: success {f['success_pct']:.1f} % "
                  f"[{f['success_ci_pct'][0]:.1f}, {f['success_ci_pct'][1]:.1f}], SPL {f['spl_pct']:.1f} %, "
                  f"{f['steps']} steps in {seconds:.0f} s", flush=True)
        comparisons = {b: compare(runs["torch"][0], runs[b][0]) for b in backends[1:]}
        for b, c in comparisons.items():
            print(f"  {b}: {c['episodes_with_another_action']} of {c['episodes']} episodes took another action than torch "
                  f"(first at steps {c['first_other_action_at_step']}); goal confidences within "
                  f"{c['max_goal_confidence_difference_before_parting']:.3f} (3 decimals kept) over "
                  f"{c['steps_compared_before_parting']} steps", flush=True)
        out.append({"agent": agent, "split": split, "subset": subset,
                    # "comparison": onnx against torch, as in the records before onnx-int8
                    **({"comparison": comparisons["onnx"]} if "onnx" in comparisons else {}),
                    "comparisons": comparisons, **{b: figures(*runs[b]) for b in backends},
                    **{f"{b}_over_torch_wall": runs[b][1] / runs["torch"][1] for b in backends[1:]}})
    path = record(args.out, {"targets": out, "processes": args.processes, "machine": machine_info(("torch", "onnxruntime"))})
    print(f"recorded {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

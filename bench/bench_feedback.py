"""The paper's human-feedback protocol on val, in process: FeudalNav's failures rerun with the simulated partner,
for each way the agent may take the partner's clicks (agent options), with the lift and its paired interval.

- base: FeudalNav's defaults on the episodes (no partner);
- for each variant: the base's failures rerun with hf_mode "simulated" and the variant's options (`paper`: the
  MPM edit alone; `beacon`: feedback_beacon, the clicked node also a place to go); the reruns replace the
  failures, and the lift (with minus without, success and SPL, points) gets a 95 % interval from a paired bootstrap
  over all the episodes by difficulty (services.paired_stats), with the failures recovered by kind (stopped far
  from the goal / came within 1 m and never stopped / never came within 1 m), the interventions per rerun and the
  beacons reached.
Choices are made here, on val (`--subset dev`, or `--subset standard --per-cell 10:30`, the second val sample),
never on test. Records bench/results/feedback_<tag>.json.

Run: python bench/bench_feedback.py [--subset dev] [--per-cell A:B] [--processes 1] [--variants paper beacon] [--tag dev]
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
from paper_paired import lift  # noqa: E402
from paper_tables import FAILURE_KINDS, failure_kind, failures_by_kind  # noqa: E402

from services.episodes import parse_per_cell, per_cell_range  # noqa: E402
from services.settings import CommonSettings  # noqa: E402

VARIANTS: dict[str, dict[str, Any]] = {"paper": {"feedback_beacon": False}, "beacon": {"feedback_beacon": True}}


def _outcomes(results: list[dict[str, Any]]) -> dict[str, list[Any]]:
    """What paper_paired.lift pairs: episode_key -> [curvature, difficulty, success, spl]."""
    return {r["episode_key"]: [r["curvature"], r["difficulty"], float(r["metrics"]["success"]), float(r["metrics"]["spl"])]
            for r in results}


def _pct(results: list[dict[str, Any]], key: str) -> float:
    return 100.0 * sum(float(r["metrics"][key]) for r in results) / max(1, len(results))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--split", default="val")
    ap.add_argument("--subset", default="dev")
    ap.add_argument("--per-cell", default=None, metavar="A:B", help="only episodes A..B-1 of each cell")
    ap.add_argument("--processes", type=int, default=1)
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument("--tag", default="dev", help="the record's name: bench/results/feedback_<tag>.json")
    ap.add_argument("--data-dir", type=Path, default=None)
    args = ap.parse_args(argv)
    if args.processes < 1:
        ap.error("--processes must be >= 1")
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from sim_worker.episodes.splits import build_episodes, load_episodes

    settings = CommonSettings(data_dir=args.data_dir) if args.data_dir else CommonSettings()
    build_episodes(args.split, settings.houses_dir, settings.episodes_dir, subset=args.subset)
    episodes = load_episodes(args.split, subset=args.subset, episodes_dir=settings.episodes_dir)
    if args.per_cell:
        episodes = per_cell_range(episodes, *parse_per_cell(args.per_cell))
    base, base_s = run_variant(episodes, {}, settings.houses_dir, args.processes)
    failed = [(e, r) for e, r in zip(episodes, base) if not r["metrics"]["success"]]
    kinds = {r["episode_key"]: failure_kind(r["metrics"]) for _, r in failed}
    print(f"base: {len(episodes)} episodes, success {_pct(base, 'success'):.1f} %, SPL {_pct(base, 'spl'):.1f} %, "
          f"{len(failed)} failures ({base_s:.0f} s)", flush=True)
    figures: dict[str, Any] = {}
    for name in args.variants:
        reruns, seconds = run_variant([e for e, _ in failed], VARIANTS[name], settings.houses_dir, args.processes,
                                      hf_mode="simulated")
        again = {r["episode_key"]: r for r in reruns}
        merged = [again.get(r["episode_key"], r) for r in base]
        by_kind = failures_by_kind(kinds, {k: r["metrics"]["success"] >= 1.0 for k, r in again.items()})
        interventions = [len(r["agent_info"].get("interventions", [])) for r in reruns]
        figures[name] = {
            "options": VARIANTS[name], "rerun_episodes": len(reruns), "rerun_seconds": seconds,
            "success_pct": _pct(merged, "success"), "spl_pct": _pct(merged, "spl"),
            "lift_points": lift(_outcomes(base), _outcomes(reruns)), "failures": by_kind,
            "interventions_per_rerun": sum(interventions) / max(1, len(interventions)),
            "beacons_reached": sum(int(r["agent_info"].get("beacons_reached", 0)) for r in reruns)}
        f = figures[name]
        print(f"{name}: success {f['success_pct']:.1f} %, SPL {f['spl_pct']:.1f} %; lift "
              + "; ".join(f"{m} {v[0]:+.1f} [{v[1]:+.1f}, {v[2]:+.1f}]" for m, v in f["lift_points"].items())
              + "; recovered " + ", ".join(f"{k} {v['recovered']}/{v['episodes']}" for k, v in by_kind.items()) + "; "
              f"{f['interventions_per_rerun']:.2f} interventions per rerun, {f['beacons_reached']} beacons reached "
              f"({seconds:.0f} s)", flush=True)
    path = record(f"feedback_{args.tag}", {
        "machine": machine_info(("torch", "pybullet", "numpy")), "split": args.split, "subset": args.subset,
        "per_cell": args.per_cell, "episodes": len(episodes), "processes": args.processes,
        "base": {"success_pct": _pct(base, "success"), "spl_pct": _pct(base, "spl"), "failures": len(failed),
                 "seconds": base_s, "failure_kinds": {k: sum(v == k for v in kinds.values()) for k in FAILURE_KINDS}},
        "variants": figures})
    print(f"recorded {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

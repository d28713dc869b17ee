"""The paper's human-feedback protocol on val, in process: FeudalNav's failures rerun with the simulated partner,
for each way the agent may take the partner's clicks (agent options), with the lift and its paired interval.

- base: FeudalNav's defaults on the episodes (no partner);
- for each variant: the base's failures rerun with hf_mode "simulated", the variant's agent options and partner
  (`paper`: the MPM edit alone; `beacon`: feedback_beacon, the clicked node also a place to go; `not_here`: the
  beacon, and the partner also clicks "away" where the agent's goal confidence is high far from the goal, which
  feedback_not_here takes as "the goal is not here": sim_worker.evaluation.simulated_human); the reruns replace the
  failures, and the lift (with minus without, success and SPL, points) gets a 95 % interval from a paired bootstrap
  over all the episodes by difficulty (services.paired_stats), with the failures recovered by kind (stopped far
  from the goal / came within 1 m and never stopped / never came within 1 m), the interventions per rerun and the
  beacons reached.
Choices are made here, on val (`--subset dev`, or `--subset standard --per-cell 10:30` and `30:60`, the second and
third val samples), never on test; `--split test --subset standard` gives the final figure of what val chose, once.
Records bench/results/feedback_<tag>.json.

Run: python bench/bench_feedback.py [--subset dev] [--per-cell A:B] [--processes 1] [--variants paper beacon not_here] [--partner KEY=VALUE] [--tag dev]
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

# name -> (agent options, the simulated partner's parameters)
VARIANTS: dict[str, tuple[dict[str, Any], dict[str, Any]]] = {
    "paper": ({"feedback_beacon": False, "feedback_not_here": False}, {"not_here": False}),
    "beacon": ({"feedback_beacon": True, "feedback_not_here": False}, {"not_here": False}),
    "not_here": ({"feedback_beacon": True, "feedback_not_here": True}, {"not_here": True}),
}


def _outcomes(results: list[dict[str, Any]]) -> dict[str, list[Any]]:
    """What paper_paired.lift pairs: episode_key -> [curvature, difficulty, success, spl]."""
    return {r["episode_key"]: [r["curvature"], r["difficulty"], float(r["metrics"]["success"]), float(r["metrics"]["spl"])]
            for r in results}


def _pct(results: list[dict[str, Any]], key: str) -> float:
    return 100.0 * sum(float(r["metrics"][key]) for r in results) / max(1, len(results))


DIFFICULTIES = ("easy", "medium", "hard")


def _by_difficulty(results: list[dict[str, Any]]) -> dict[str, list[float]]:
    """Table 3's layout: difficulty -> [success %, SPL %], both curvatures pooled."""
    return {d: [_pct(rs, "success"), _pct(rs, "spl")]
            for d in DIFFICULTIES if (rs := [r for r in results if r["difficulty"] == d])}


def _variant_figures(base: list[dict[str, Any]], reruns: list[dict[str, Any]], kinds: dict[str, str]) -> dict[str, Any]:
    """The reruns in place of the failures: success / SPL overall and per difficulty, the lift with its interval, the
    failures recovered by kind, the interventions per rerun (overall and per difficulty) and each rerun's outcome."""
    again = {r["episode_key"]: r for r in reruns}
    merged = [again.get(r["episode_key"], r) for r in base]
    count = {r["episode_key"]: len(r["agent_info"].get("interventions", [])) for r in reruns}
    per_difficulty = {d: [count[r["episode_key"]] for r in reruns if r["difficulty"] == d] for d in DIFFICULTIES}
    return {
        "success_pct": _pct(merged, "success"), "spl_pct": _pct(merged, "spl"), "by_difficulty": _by_difficulty(merged),
        "lift_points": lift(_outcomes(base), _outcomes(reruns)),
        "failures": failures_by_kind(kinds, {k: r["metrics"]["success"] >= 1.0 for k, r in again.items()}),
        "interventions_per_rerun": sum(count.values()) / max(1, len(count)),
        "interventions_per_rerun_by_difficulty": {d: sum(v) / len(v) for d, v in per_difficulty.items() if v},
        "beacons_reached": sum(int(r["agent_info"].get("beacons_reached", 0)) for r in reruns),
        "reruns": {k: [float(r["metrics"]["success"]), float(r["metrics"]["spl"]), count[k]] for k, r in again.items()}}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--split", default="val")
    ap.add_argument("--subset", default="dev")
    ap.add_argument("--per-cell", default=None, metavar="A:B", help="only episodes A..B-1 of each cell")
    ap.add_argument("--processes", type=int, default=1)
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument("--partner", action="append", default=[], metavar="KEY=VALUE",
                    help="a parameter of the simulated partner (sim_worker.evaluation.simulated_human) for every variant")
    ap.add_argument("--tag", default="dev", help="the record's name: bench/results/feedback_<tag>.json")
    ap.add_argument("--data-dir", type=Path, default=None)
    args = ap.parse_args(argv)
    if args.processes < 1:
        ap.error("--processes must be >= 1")
    from services.cli import parse_key_values
    from services.partner_options import PARTNER_DEFAULTS, check_partner

    try:
        overrides = parse_key_values(args.partner, "--partner")
        check_partner(overrides)
    except ValueError as err:
        ap.error(f"--partner: {err}")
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
        options, partner = VARIANTS[name][0], {**VARIANTS[name][1], **overrides}
        reruns, seconds = run_variant([e for e, _ in failed], options, settings.houses_dir, args.processes,
                                      hf_mode="simulated", partner=partner)
        f = figures[name] = {"options": options, "partner": {**PARTNER_DEFAULTS, **partner}, "rerun_episodes": len(reruns),
                             "rerun_seconds": seconds, **_variant_figures(base, reruns, kinds)}
        print(f"{name}: success {f['success_pct']:.1f} %, SPL {f['spl_pct']:.1f} %; lift "
              + "; ".join(f"{m} {v[0]:+.1f} [{v[1]:+.1f}, {v[2]:+.1f}]" for m, v in f["lift_points"].items())
              + "; recovered " + ", ".join(f"{k} {v['recovered']}/{v['episodes']}" for k, v in f["failures"].items()) + "; "
              f"{f['interventions_per_rerun']:.2f} interventions per rerun, {f['beacons_reached']} beacons reached "
              f"({seconds:.0f} s)\n  by difficulty (success / SPL, interventions per rerun): " + ", ".join(
                  f"{d} {v[0]:.1f} / {v[1]:.1f} ({f['interventions_per_rerun_by_difficulty'].get(d, 0.0):.2f})"
                  for d, v in f["by_difficulty"].items()), flush=True)
    path = record(f"feedback_{args.tag}", {
        "machine": machine_info(("torch", "pybullet", "numpy")), "split": args.split, "subset": args.subset,
        "per_cell": args.per_cell, "episodes": len(episodes), "processes": args.processes,
        "base": {"success_pct": _pct(base, "success"), "spl_pct": _pct(base, "spl"), "failures": len(failed),
                 "by_difficulty": _by_difficulty(base),
                 "seconds": base_s, "failure_kinds": {k: sum(v == k for v in kinds.values()) for k in FAILURE_KINDS}},
        "variants": figures})
    print(f"recorded {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""`feudalnav train-goal`: the learned goal matcher of a checkpoint, trained on goal views, judged on held-out ones."""

from __future__ import annotations

import argparse
import json
import logging
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)
REPORT_BEGIN, REPORT_END = "<!-- goal-matcher:begin -->", "<!-- goal-matcher:end -->"
# stored with the head when --alpha-k is not given: the committed head's value, chosen in closed loop on val
# (agent README, "Homing from less certain sightings"); a new head is judged again in closed loop
DEFAULT_ALPHA_K = 0.3


def register(sub: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    p = sub.add_parser(
        "train-goal",
        help="train the learned goal matcher of a checkpoint (its frozen encoder) on `feudalnav goal-views` data",
        description="Trains the goal head over the checkpoint's encoder on the train-house views, judges it on the "
        "val-house views (ROC AUC against far and hard negatives, beside ORB and the plain SMoG cosine), writes "
        "goal_matcher.pt / goal_matcher.json into the checkpoint and its section of REPORT.md.",
    )
    p.add_argument("--checkpoint", type=Path, required=True, help="folder written by `feudalnav train`")
    p.add_argument("--views", type=Path, required=True, help="`feudalnav goal-views --split train` output")
    p.add_argument("--mined-views", type=Path, action="append", default=[], metavar="DIR",
                   help="also train on these `feudalnav goal-views --split train --from-runs` folders: the agent's "
                   "own states (false stops, missed goals) of train-house runs; repeatable")
    p.add_argument("--mined-weight", type=float, default=1.0, help="weight of the mined pairs in the stop loss")
    p.add_argument("--val-views", type=Path, required=True, help="`feudalnav goal-views --split val` output")
    p.add_argument("--epochs", type=int, default=None)
    p.add_argument("--hard-weight", type=float, default=None,
                   help="weight of hard negatives (1-2 m, same heading) in the stop loss (default: GoalTrainConfig's)")
    p.add_argument("--seed", type=int, default=None, help="seed of the head's initialisation and batches (default 0)")
    p.add_argument("--pairing", choices=("basic", "cross"), default=None,
                   help="how the head compares the two views (agent_worker.nn.goalnet.pair_features; default basic)")
    p.add_argument("--stop-radius", type=float, default=None,
                   help="train P(stop) on goal poses within this many metres (default 1.0, the success radius)")
    p.add_argument("--stop-yaw", type=float, default=None,
                   help="and within this heading difference, deg (default 30; success asks for none)")
    p.add_argument("--near-radius", type=float, default=None,
                   help="train P(near) on goal points in sight and in view within this many metres (default 3.0)")
    p.add_argument("--ensemble", type=int, default=1, metavar="N",
                   help="train N heads (seeds seed .. seed + N - 1) whose outputs the agent averages (default 1)")
    p.add_argument("--alpha-m", type=float, default=None,
                   help="stop threshold stored with the weights (default: chosen on the val views, see REPORT.md)")
    p.add_argument("--alpha-k", type=float, default=None,
                   help="P(near) from which a view places the goal point for homing (without homing: steers the "
                   f"waypoint); default {DEFAULT_ALPHA_K}, the committed head's, chosen in closed loop on val")
    p.add_argument("--mirror", action="store_true",
                   help="add every house mirrored (left-right) to the training pairs (off by default: see REPORT.md)")
    p.add_argument("--orb-pairs", type=int, default=300, help="val pairs per class for the ORB comparison (slow)")
    p.add_argument("--threads", type=int, default=0)
    p.set_defaults(func=_run)


def _views_goals_per_house(folder: Path) -> int | None:
    """Goals per house of a `feudalnav goal-views` folder (its config.json), None where it does not say."""
    try:
        return int(json.loads((folder / "config.json").read_text())["goals_per_house"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def choose_alpha_m(p_stop: Any, positive: Any, precision: float = 0.8) -> float:
    """The lowest threshold whose precision on the val pairs within 4 m reaches ``precision`` (rounded to 0.05)."""
    import numpy as np

    for t in np.arange(0.3, 0.96, 0.05):
        sel = p_stop >= t
        if sel.sum() and positive[sel].mean() >= precision:
            return float(round(t, 2))
    return 0.95


def _run(args: argparse.Namespace) -> int:
    import torch

    from agent_worker.feudalnav.models import load_state
    from agent_worker.nn.goalnet import save_goal_matcher
    from agent_worker.nn.manifest import WeightsManifest
    from agent_worker.training.goal import (GoalTrainConfig, auc_table, balanced_subset, encode_goal_views,
                                            encode_training_views, judge, make_pairs, orb_scores, train_goalnet)
    from agent_worker.nn.smog import Encoder

    if args.ensemble < 1:
        raise ValueError(f"--ensemble must be at least 1, got {args.ensemble}")
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    ck = args.checkpoint.expanduser().resolve()
    manifest_path = ck / "manifest.json"
    if not manifest_path.is_file():
        raise FileNotFoundError(f"{ck} is not a checkpoint (no manifest.json): run `feudalnav train` first")
    manifest = WeightsManifest.load(manifest_path)
    size = manifest.image_size
    enc = Encoder(3, manifest.width)
    load_state(enc, ck / "encoder.pt")
    enc.to(memory_format=torch.contiguous_format)
    t0 = time.perf_counter()
    given = {k: v for k, v in (("epochs", args.epochs), ("hard_weight", args.hard_weight),
                               ("stop_radius_m", args.stop_radius), ("stop_yaw_deg", args.stop_yaw),
                               ("near_radius_m", args.near_radius), ("pairing", args.pairing),
                               ("seed", args.seed)) if v is not None}
    cfg = GoalTrainConfig(**given)
    tv = encode_training_views([args.views], args.mined_views, enc, size, mirror=args.mirror,  # type: ignore[arg-type]
                               mined_weight=args.mined_weight, stop_radius_m=cfg.stop_radius_m,
                               stop_yaw_deg=cfg.stop_yaw_deg, near_radius_m=cfg.near_radius_m)
    tr_feats, tr_pairs = tv.feats, tv.pairs
    print(f"train: {len(tr_pairs)} pairs ({int(tv.mined.sum())} mined), {int(tr_pairs.stop.sum())} positives; "
          f"features {time.perf_counter() - t0:.0f} s")
    t1 = time.perf_counter()
    net, losses = train_goalnet(tr_feats, tr_pairs, cfg, progress=True)
    for k in range(1, args.ensemble):  # the members: the same recipe from other seeds
        member, _ = train_goalnet(tr_feats, tr_pairs, replace(cfg, seed=cfg.seed + k), progress=True)
        net.members.append(member.net)
    train_s = time.perf_counter() - t1
    va_feats, va_off, val_groups = encode_goal_views(args.val_views, enc, size, keep_rgb=True)  # type: ignore[arg-type]
    va_pairs = make_pairs(val_groups, va_off)
    within4 = va_pairs.euclid <= 4.0
    pos = (va_pairs.stop > 0.5)
    first = judge(net, va_feats, va_pairs, 0.5)
    alpha_m = args.alpha_m if args.alpha_m is not None else choose_alpha_m(first["pred"]["stop"][within4], pos[within4])
    alpha_k = DEFAULT_ALPHA_K if args.alpha_k is None else args.alpha_k
    j = judge(net, va_feats, va_pairs, alpha_m)
    sub = balanced_subset(va_pairs, args.orb_pairs)
    orb = orb_scores(val_groups, va_off, va_pairs, sub, ck / "matcher_calibration.json", manifest.match_side)
    sub_pairs = type(va_pairs)(**{k: getattr(va_pairs, k)[sub] for k in va_pairs.__dataclass_fields__})
    sub_auc = auc_table({"learned": j["pred"]["stop"][sub], "smog_cosine": j["cos"][sub], "orb": orb}, sub_pairs)
    report = {
        "pairs_train": len(tr_pairs), "positives_train": int(tr_pairs.stop.sum()), "pairs_val": len(va_pairs),
        "houses_train": tv.groups, "pairs_mined": int(tv.mined.sum()),
        "positives_mined": int(tr_pairs.stop[tv.mined].sum()), "mined_views": [str(m) for m in args.mined_views],
        "mined_weight": args.mined_weight, "houses_val": len(va_off), "losses": losses, "train_seconds": round(train_s, 1),
        "epochs": cfg.epochs, "hard_weight": cfg.hard_weight, "stop_radius_m": cfg.stop_radius_m,
        "stop_yaw_deg": cfg.stop_yaw_deg, "near_radius_m": cfg.near_radius_m, "pairing": cfg.pairing,
        "seed": cfg.seed, "ensemble": args.ensemble, "mirrored": args.mirror, "auc_val": j["auc"], "auc_val_orb_subset": sub_auc,
        "orb_subset_pairs": int(len(sub)),
        "near_auc_val": j["near_auc"], "x_median_px_val": j["x_median_px"], "stop_by_distance_val": j["bins"],
        "range_median_rel_error_val": j["range_median_rel_error"],
        "bins_alpha": alpha_m,
        "alpha_m_rule": "lowest threshold with precision >= 0.8 on val pairs within 4 m" if args.alpha_m is None
        else "given", "views": str(args.views), "val_views": str(args.val_views),
        "goals_per_house": _views_goals_per_house(args.views),
    }
    save_goal_matcher(net, ck, alpha_m=alpha_m, alpha_k=alpha_k, report=report)
    write_report_section(ck, report, alpha_m, alpha_k)
    print(json.dumps({"auc_val": j["auc"], "auc_orb_subset": sub_auc, "alpha_m": alpha_m, "alpha_k": alpha_k,
                      "near_auc": j["near_auc"], "x_median_px": j["x_median_px"],
                      "range_median_rel_error": j["range_median_rel_error"]}, default=float))
    return 0


def _range_sentence(err: float | None) -> str:
    if err is None or err != err:  # a 3-output head (no range) or no in-view pairs
        return "."
    return f"; distance to the goal point on those pairs (range output): median relative error {err:.2f}."


def _mined_sentence(r: dict[str, Any]) -> str:
    if not r.get("pairs_mined"):
        return ""
    return (f", {r['pairs_mined']} of them ({r['positives_mined']} positives) mined from the agent's own runs in train "
            f"houses (`feudalnav goal-views --from-runs`: its stops, its most confident views away from the goal, the "
            f"views at the goal it did not recognise; stop-loss weight {r['mined_weight']:g})")


def _goals_flag(r: dict[str, Any]) -> str:
    n = r.get("goals_per_house")
    return f" --goals-per-house {n}" if n not in (None, 16) else ""


def _pairing_sentence(r: dict[str, Any]) -> str:
    if r.get("pairing", "basic") == "basic":
        return ""
    return (" The head compares the two views' feature cells all against all (`train-goal --pairing cross`, "
            "agent_worker/nn/goalnet.pair_features).")


def _radius_sentence(r: dict[str, Any]) -> str:
    radius, yaw = r.get("stop_radius_m", 1.0), r.get("stop_yaw_deg", 30.0)
    return "" if (radius, yaw) == (1.0, 30.0) else (f" (P(stop) trained on goal poses within {radius:g} m and {yaw:g} deg, "
                                                    "judged at 1 m and 30 deg)")


def report_section(r: dict[str, Any], alpha_m: float, alpha_k: float) -> str:
    a, s = r["auc_val"], r["auc_val_orb_subset"]
    lines = [
        REPORT_BEGIN, "## Learned goal matcher (`matcher=learned`)", "",
        f"A head over the frozen encoder's features of (current view, goal view) (agent_worker/nn/goalnet.py), trained "
        f"{r['epochs']} epochs ({r['train_seconds']:.0f} s) on {r['pairs_train']} pairs ({r['positives_train']} positives) "
        f"of the train houses (`feudalnav goal-views --split train{_goals_flag(r)}`"
        f"{', each house also mirrored' if r.get('mirrored') else ''}; "
        f"{r['houses_train']} groups){_mined_sentence(r)}, judged on {r['pairs_val']} pairs of "
        f"the {r['houses_val']} val houses, views at the evaluation camera (120x90). Positive: the goal pose within 1 m "
        f"and 30 deg of heading{_radius_sentence(r)}.{_pairing_sentence(r)}", "",
        "| scorer | ROC AUC vs 1.5-6 m, any heading | ROC AUC vs 1-2 m, same heading |", "| --- | --- | --- |",
        f"| learned head, all val pairs | {a['learned']['far']:.3f} | {a['learned']['hard']:.3f} |",
        f"| SMoG cosine, all val pairs | {a['smog_cosine']['far']:.3f} | {a['smog_cosine']['hard']:.3f} |",
    ]
    for name, label in (("learned", "learned head"), ("smog_cosine", "SMoG cosine"), ("orb", "ORB calibrated confidence")):
        lines.append(f"| {label}, balanced subset ({r['orb_subset_pairs']} pairs) | {s[name]['far']:.3f} | {s[name]['hard']:.3f} |")
    lines += [
        "", f"- `near` head (goal point in sight within 3 m): ROC AUC {r['near_auc_val']:.3f}; goal column error "
        f"(in-view pairs within 5 m) median {r['x_median_px_val']:.1f} px of 120"
        + _range_sentence(r.get("range_median_rel_error_val")),
        f"- Thresholds stored with the weights: alpha_m = {alpha_m} ({r['alpha_m_rule']}), alpha_k = {alpha_k}.", "",
        f"| distance (same heading) | pairs | mean P(stop) | fraction >= {r.get('bins_alpha', alpha_m)} |",
        "| --- | --- | --- | --- |",
    ]
    lines += [f"| {b} m | {n} | {m:.3f} | {f:.3f} |" for b, n, m, f in r["stop_by_distance_val"]]
    lines.append(REPORT_END)
    return "\n".join(lines)


def write_report_section(ck: Path, r: dict[str, Any], alpha_m: float, alpha_k: float) -> None:
    from agent_worker.training.report import replace_section

    replace_section(ck / "REPORT.md", REPORT_BEGIN, REPORT_END, report_section(r, alpha_m, alpha_k))

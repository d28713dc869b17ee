"""Keep the held-out figures of goal heads that were tried: what `feudalnav train-goal` wrote into each checkpoint's
goal_matcher.json (ROC AUCs on the val pairs, training data and settings), gathered under a label into
bench/results/goal_heads.json, so the heads compared in REPORT.md stay on record after their folders are gone.
The closed-loop figures of the same heads are in bench/results/dev.json (bench/bench_dev.py --checkpoint DIR).

Run: python bench/goal_heads.py --label NAME --checkpoint DIR [--label NAME --checkpoint DIR ...]
     python bench/goal_heads.py --table
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

from benchlib import RESULTS_DIR  # noqa: E402

KEEP = ("pairs_train", "positives_train", "pairs_mined", "positives_mined", "mined_weight", "houses_train", "epochs",
        "hard_weight", "stop_radius_m", "stop_yaw_deg", "near_radius_m", "ensemble", "pairing", "seed", "mirrored",
        "train_seconds", "views", "auc_val", "auc_val_orb_subset", "near_auc_val", "x_median_px_val",
        "range_median_rel_error_val")


def head_record(checkpoint: Path) -> dict[str, Any]:
    path = checkpoint / "goal_matcher.json"
    try:
        cfg = json.loads(path.read_text())
        report = cfg["report"]
    except (OSError, ValueError, KeyError) as err:
        raise SystemExit(f"{path}: not a goal matcher written by `feudalnav train-goal` ({err})") from None
    return {"checkpoint": str(checkpoint), "alpha_m": cfg.get("alpha_m"), "pairing": cfg.get("pairing", "basic"),
            **{k: report[k] for k in KEEP if k in report}}


def table(runs: dict[str, Any]) -> str:
    lines = ["| head | views | pairing | seed | pairs (mined) | AUC far | AUC hard |", "| --- " * 7 + "|"]
    for label, r in runs.items():
        a = r["auc_val"]["learned"]
        lines.append(f"| {label} | {Path(r.get('views', '?')).name} | {r['pairing']} | {r.get('seed', 0)} | "
                     f"{r['pairs_train']} ({r.get('pairs_mined', 0)}) | {a['far']:.3f} | {a['hard']:.3f} |")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--label", action="append", default=[])
    ap.add_argument("--checkpoint", action="append", default=[], type=Path)
    ap.add_argument("--table", action="store_true", help="print the recorded heads as markdown")
    args = ap.parse_args()
    path = RESULTS_DIR / "goal_heads.json"
    body = json.loads(path.read_text()) if path.is_file() else {"benchmark": "goal_heads", "runs": {}}
    if args.table:
        print(table(body["runs"]))
        return 0
    if len(args.label) != len(args.checkpoint) or not args.label:
        ap.error("give --label and --checkpoint in pairs")
    for label, ck in zip(args.label, args.checkpoint):
        body["runs"][label] = {"when": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), **head_record(ck)}
        print(label, json.dumps(body["runs"][label]["auc_val"]))
    path.write_text(json.dumps(body, indent=1, default=float) + "\n")
    print(f"recorded {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""`feudalnav demos`: simulated point-click demonstrations in the train houses, in the LAVN layout."""

from __future__ import annotations

import argparse
import json
import logging
import os
from pathlib import Path
from typing import Any

from services.settings import CommonSettings

log = logging.getLogger(__name__)
GEODESIC_STRIDE = 3  # agent_worker.training.pipeline's full preset keeps every 3rd frame


def register(sub: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    p = sub.add_parser(
        "demos",
        help="make simulated point-click demonstrations (LAVN layout) in the train houses",
        description="A simulated teleoperator explores the TRAIN houses by clicking visible points; each "
                    "trajectory is written as <out>/Virtual/Sim/traj_<house>_<k>/worker_graph.json with its "
                    "images. Deterministic from --seed; rerun to resume (complete trajectories are kept).",
    )
    p.add_argument("--out", type=Path, required=True, help="output folder (created; resumed if it exists)")
    p.add_argument("--preset", choices=("tiny", "full"), default="full",
                   help="tiny: 4 trajectories x 60 frames (CI); full: 117 trajectories, 36,834 frames, "
                        "cap 500 (the paper's LAVN size). Default full")
    p.add_argument("--trajectories", type=int, default=None, help="override the preset's number of trajectories")
    p.add_argument("--max-frames", type=int, default=None, help="override the preset's frame cap per trajectory")
    p.add_argument("--total-frames", type=int, default=None,
                   help="total frames to spread over the trajectories (default: the preset's; 0 = all at the cap)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--width", type=int, default=None, help="image width (default 160, sim_worker.demos.record.DEMO_RESOLUTION)")
    p.add_argument("--height", type=int, default=None, help="image height (default 120, sim_worker.demos.record.DEMO_RESOLUTION)")
    p.add_argument("--max-seconds", type=float, default=None,
                   help="stop after this long; unfinished trajectories are made by the next run")
    p.add_argument("--processes", type=int, default=min(2, os.cpu_count() or 1), help="worker processes (default 2)")
    p.add_argument("--split", default="train",
                   help="only 'train' is accepted: demonstrations are training data and never use val/test houses")
    p.add_argument("--data-dir", type=Path, default=None, help="default: FEUDALNAV_DATA_DIR or ./data of the checkout")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run_demos_cli)

    g = sub.add_parser(
        "demo-geodesics",
        help="write true geodesic distances between the kept views of each demonstration (geodesics.npz)",
        description="For each trajectory under --demos: an FMM field from every stride-th frame on its house's "
                    "navigation grid, saved as <traj>/geodesics.npz; `feudalnav train` uses them for Figure 5. "
                    "`feudalnav demos` does this itself once every trajectory is made.",
    )
    g.add_argument("--demos", type=Path, required=True, help="the folder `feudalnav demos --out` wrote")
    g.add_argument("--stride", type=int, default=GEODESIC_STRIDE,
                   help=f"every k-th frame (default {GEODESIC_STRIDE}, the full training preset's frame stride)")
    g.add_argument("--force", action="store_true", help="recompute files that exist")
    g.set_defaults(func=run_geodesics_cli)


def _train_houses(houses_dir: Path) -> list[Any]:
    """The train split's houses, built first when their files are missing."""
    from sim_worker.house import splits

    try:
        return list(splits.load_split("train", houses_dir))
    except FileNotFoundError:
        pass
    except ValueError as err:  # a HouseFormatError: rebuild only when files are missing, never over bad ones
        if "not found" not in str(err):
            raise
    log.info("building the train houses in %s", houses_dir)
    splits.build_split("train", houses_dir)
    return list(splits.load_split("train", houses_dir))


def run_demos_cli(args: argparse.Namespace) -> int:
    from sim_worker.demos.record import DEMO_RESOLUTION, PRESETS, DemoConfig, plan_trajectories, run_demos
    from sim_worker.house.textures import texture_dir_of

    if args.split != "train":
        raise ValueError(f"--split {args.split!r}: demonstrations are made only in the train houses "
                         "(val and test houses must stay unseen by training)")
    preset = PRESETS[args.preset]
    n = preset.trajectories if args.trajectories is None else args.trajectories
    cap = preset.max_frames if args.max_frames is None else args.max_frames
    if args.total_frames is not None:
        total = args.total_frames or None
    elif args.trajectories is not None or args.max_frames is not None:
        total = None  # the preset's total belongs to the preset's own size: all run to the cap
    else:
        total = preset.total_frames
    for name, v in (("--trajectories", n), ("--max-frames", cap)):
        if v < 1:
            raise ValueError(f"{name} must be >= 1, got {v}")
    if args.max_seconds is not None and args.max_seconds <= 0:
        raise ValueError(f"--max-seconds must be > 0, got {args.max_seconds}")
    width = args.width or DEMO_RESOLUTION[0]
    height = args.height or DEMO_RESOLUTION[1]
    settings = CommonSettings(data_dir=args.data_dir) if args.data_dir else CommonSettings()
    houses = _train_houses(settings.houses_dir)
    specs = plan_trajectories([h.name for h in houses], n, cap, total, seed=args.seed)
    cfg = DemoConfig(width=width, height=height, seed=args.seed)
    out = Path(args.out).expanduser().resolve()
    report = run_demos(out, houses, specs, cfg, processes=args.processes, max_seconds=args.max_seconds,
                       progress=not args.no_progress, texture_dir=texture_dir_of(settings.data_dir))
    print(report.summary())
    if report.done:
        reasons: dict[str, int] = {}
        for r in report.done:
            for k, v in r.reasons.items():
                reasons[k] = reasons.get(k, 0) + v
        frames = max(report.frames_made, 1)
        shares = ", ".join(f"{k} {v / frames:.1%}" for k, v in sorted(reasons.items(), key=lambda kv: -kv[1]))
        collisions = sum(r.collisions for r in report.done)
        print(f"reasons: {shares}; collisions {collisions} ({collisions / frames:.2%} of actions)")
    geodesics = None
    if report.complete:  # the Figure-5 distances between kept views (sim_worker/demos/geodesics.py)
        from sim_worker.demos.geodesics import write_demo_geodesics

        geodesics = write_demo_geodesics(out, GEODESIC_STRIDE, house={h.name: h for h in houses}.__getitem__)
    else:
        print(f"run the same command again to make the remaining {len(report.unfinished)} trajectories")
    print(json.dumps({"out": str(out), "manifest": str(out / "manifest.json"), "planned": report.planned,
                      "complete": len(report.done) + len(report.skipped), "frames_made": report.frames_made,
                      "frames_per_second": round(report.frames_per_second, 2), "seconds": round(report.seconds, 1),
                      "geodesics": geodesics}))
    return 0


def run_geodesics_cli(args: argparse.Namespace) -> int:
    from sim_worker.demos.geodesics import write_demo_geodesics

    root = Path(args.demos).expanduser().resolve()
    print(json.dumps(write_demo_geodesics(root, args.stride, force=args.force)))
    return 0

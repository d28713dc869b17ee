"""`feudalnav episodes`: build the NRNS image-goal episodes of a split (its houses first if missing)."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from services.episodes import GENERATED_SPLITS, SUBSET_NAMES


def register(sub: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    p = sub.add_parser(
        "episodes",
        help="build the image-goal episodes of a split (NRNS protocol) and print what was made",
        description=(
            "Generate start/goal episodes by the NRNS protocol into DATA_DIR/episodes/SPLIT/ "
            "({straight|curved}_{easy|medium|hard}.json.gz, plus subsets/smoke and subsets/standard, and for val "
            "subsets/dev). "
            "Houses of the split are built first when missing. Existing files are kept unless --force; "
            "episode files this command did not make from the split's houses (hand-made, other houses) are never "
            "replaced without --force: it refuses and names them. "
            "Interrupted builds resume from DATA_DIR/episodes/SPLIT/.work/."
        ),
    )
    p.add_argument("--split", choices=GENERATED_SPLITS, default="test")
    p.add_argument(
        "--subset",
        choices=SUBSET_NAMES,
        default=None,
        help="build only this fixed subset of the split (smoke: 2 per cell, standard: 100 per cell; "
        "dev, of val only: 10 per cell, for thresholds and design choices); the same episodes as in the full split",
    )
    p.add_argument("--per-cell", type=int, default=None, help="episodes per cell for the full split "
                   "(default: test 1000, val 100, train 100)")
    p.add_argument("--workers", type=int, default=2, help="processes generating houses in parallel")
    p.add_argument("--force", action="store_true", help="regenerate even if the files exist, replacing files it did not make")
    p.add_argument("--data-dir", type=Path, default=None, help="overrides FEUDALNAV_DATA_DIR")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from services.settings import CommonSettings
    from sim_worker.episodes.splits import build_episodes

    settings = CommonSettings(data_dir=args.data_dir) if args.data_dir is not None else CommonSettings()
    if args.per_cell is not None and args.per_cell <= 0:
        raise ValueError(f"--per-cell must be > 0, got {args.per_cell}")
    report = build_episodes(
        args.split,
        settings.houses_dir,
        settings.episodes_dir,
        per_cell=args.per_cell,
        subset=args.subset,
        force=args.force,
        workers=max(1, args.workers),
    )
    what = f"{args.split}" + (f" subset {args.subset}" if args.subset else "")
    folder = Path(report.files[0]).parent if report.files else settings.episodes_dir
    print(f"episodes of {what} in {folder}")
    print(f"{'cell':<17}{'episodes':>9}{'houses':>8}{'mean geodesic (m)':>19}")
    for cell, s in report.cells.items():
        mean = "-" if math.isnan(s.mean_geodesic) else f"{s.mean_geodesic:.2f}"
        print(f"{cell:<17}{s.count:>9}{s.houses:>8}{mean:>19}")
    of_split = f"   (of the split's {report.houses} houses)" if report.houses != report.houses_used else ""
    print(f"{'total':<17}{report.episodes:>9}{report.houses_used:>8}{of_split}")
    if report.houses_generated:
        per_ep = report.generation_seconds / max(1, report.episodes)
        print(
            f"generated {report.houses_generated} houses' streams: {report.candidates_run} follower runs, "
            f"{report.generation_seconds:.1f} s of generation ({per_ep * 1e3:.0f} ms per episode written)"
        )
    else:
        print("nothing generated: made earlier from the same houses (use --force to rebuild)")
    for cell, missing in report.shortfall.items():
        print(f"warning: {cell} is {missing} short: the houses ran out of such episodes")
    print(f"time taken: {report.seconds:.1f} s")
    return 0

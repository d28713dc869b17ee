"""`feudalnav episodes`: build the NRNS image-goal episodes of a split (its houses first if missing)."""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any

from services.episodes import GENERATED_SPLITS, SUBSET_NAMES
from sim_worker.cli.evaluate import split_name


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
    p.add_argument("--split", default="test", type=split_name,
                   help=f"{', '.join(GENERATED_SPLITS)} (the generator's houses), or a name of your own with --houses")
    p.add_argument("--houses", type=Path, default=None, metavar="DIR",
                   help="build split NAME from the house files in DIR (docs/house-format.md): copied to DATA/houses/NAME, "
                        "episodes of all six cells where the houses allow it (default 20 per cell)")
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
    if args.houses is not None or args.split not in GENERATED_SPLITS:
        return run_user_split(args, settings)
    report = build_episodes(
        args.split,
        settings.houses_dir,
        settings.episodes_dir,
        per_cell=args.per_cell,
        subset=args.subset,
        force=args.force,
        workers=max(1, args.workers),
    )
    print_report(report, f"{args.split}" + (f" subset {args.subset}" if args.subset else ""), settings.episodes_dir)
    return 0


def run_user_split(args: argparse.Namespace, settings: Any) -> int:
    from sim_worker.episodes.user_splits import build_user_split

    if args.houses is None:
        raise ValueError(f"--split {args.split}: a split of your own needs --houses DIR, the folder of its house files")
    if args.subset is not None:
        raise ValueError("--subset: a split of your own is built whole (its smoke subset comes with it)")
    result = build_user_split(args.split, args.houses, settings.houses_dir, settings.episodes_dir, per_cell=args.per_cell,
                              force=args.force, workers=max(1, args.workers))
    print(f"{len(result.houses)} houses of {args.houses} in {settings.houses_dir / args.split}")
    print_report(result.build, args.split, settings.episodes_dir, shortfall=False)
    for cell, why in result.unfilled.items():
        print(f"{cell}: {result.build.cells[cell].count} of {result.build.per_cell}: {why}")
    return 0


def print_report(report: Any, what: str, episodes_dir: Path, shortfall: bool = True) -> None:
    folder = Path(report.files[0]).parent if report.files else episodes_dir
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
    for cell, missing in report.shortfall.items() if shortfall else ():
        print(f"warning: {cell} is {missing} short: the houses ran out of such episodes")
    print(f"time taken: {report.seconds:.1f} s")

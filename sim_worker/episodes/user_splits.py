"""A split of the user's own houses: `feudalnav episodes --split NAME --houses DIR` builds NRNS episodes for any
folder of house files in the documented format (docs/house-format.md).

The houses are checked (each file must load), copied into DATA/houses/NAME/ (where the sim workers find a scene by
name), and their episodes generated into DATA/episodes/NAME/ by the same protocol as the generated splits (the
"custom" split's candidate streams): all six cells where the houses allow it, and for each cell they could not
fill, why. Nothing of the user's is overwritten: a house file already in DATA/houses/NAME/ with other content, a
house name another split already uses, or episode files this command did not make refuse the build (--force
replaces what is in NAME's folders; another split's houses are never touched).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from services.episodes import GENERATED_SPLITS, SPLIT_NAME_PATTERN, subset_sizes
from sim_worker.episodes.generate import DIFFICULTY_BINS_M, STRAIGHT_MAX_RATIO, STRAIGHT_MAX_ROTATION_DEG
from sim_worker.episodes.manifest import check_ours, up_to_date
from sim_worker.episodes.splits import BuildReport, generate_split_episodes, split_dir, subset_dir, summarize_existing
from sim_worker.house.schema import House, load_house, save_house

DEFAULT_USER_PER_CELL = 20


class UserHousesError(ValueError):
    """A folder of houses that cannot become a split, or a build that would overwrite the user's files."""


@dataclass
class UserSplitReport:
    build: BuildReport
    houses: list[str]
    unfilled: dict[str, str] = field(default_factory=dict)  # cell -> why it holds fewer episodes than asked


def read_houses(folder: Path) -> list[House]:
    """Every house file of a folder (*.json, *.json.gz), each loaded and checked; names must be unique."""
    folder = Path(folder)
    if not folder.is_dir():
        raise UserHousesError(f"--houses {folder}: no such folder")
    paths = sorted([*folder.glob("*.json"), *folder.glob("*.json.gz")])
    if not paths:
        raise UserHousesError(f"--houses {folder}: no house files (*.json, *.json.gz) in it (docs/house-format.md)")
    houses = [load_house(p) for p in paths]  # HouseFormatError names the file and the field
    seen: dict[str, Path] = {}
    for path, house in zip(paths, houses):
        if house.name in seen:
            raise UserHousesError(f"house name {house.name!r} is used by both {seen[house.name]} and {path}: names must be unique")
        seen[house.name] = path
    return houses


def _same(path: Path, house: House) -> bool:
    try:
        return load_house(path).model_dump(mode="json") == house.model_dump(mode="json")
    except (OSError, ValueError):
        return False


def install_houses(split: str, houses: list[House], houses_dir: Path, force: bool) -> None:
    """Copy the houses into houses_dir/split/, refusing to replace different files there (without force) or to take
    a name another split's house has (a scene is found by name across splits)."""
    target = split_dir(houses_dir, split)
    problems, to_write = [], []
    for house in houses:
        path = target / f"{house.name}.json"
        if not path.exists() or not _same(path, house):
            to_write.append(house)
            if path.exists() and not force:
                problems.append(f"{path} holds another house of that name")
        for other in Path(houses_dir).glob(f"*/{house.name}.json"):
            if other.parent.name != split and not _same(other, house):
                problems.append(f"house name {house.name!r} is taken by split {other.parent.name!r} ({other}): rename it")
    if problems:
        raise UserHousesError("; ".join(problems) + ("" if force else ". Keep them by using another --split or --data-dir, "
                                                     "or pass --force to replace the files of this split"))
    target.mkdir(parents=True, exist_ok=True)
    for house in to_write:  # files that already hold the house are left as they are
        save_house(house, target / f"{house.name}.json")


def why_unfilled(cell: str) -> str:
    curvature, difficulty = cell.split("_", 1)
    lo, hi = DIFFICULTY_BINS_M[difficulty]
    shape = (f"straight (geodesic / straight-line distance < {STRAIGHT_MAX_RATIO}, heading change <= {STRAIGHT_MAX_ROTATION_DEG:g} deg)"
             if curvature == "straight" else "curved (not straight)")
    return f"the houses ran out of {shape} start-goal pairs {lo:g}-{hi:g} m apart by the shortest path"


def build_user_split(split: str, source: Path, houses_dir: Path, episodes_dir: Path, per_cell: int | None = None,
                     force: bool = False, workers: int = 2) -> UserSplitReport:
    """The episodes of a split made of the house files in `source` (see the module notes)."""
    if split in GENERATED_SPLITS:
        raise UserHousesError(f"--split {split} is a generated split, built from the generator's houses: name your split "
                              "otherwise (e.g. --split mine)")
    if not SPLIT_NAME_PATTERN.match(split):
        raise UserHousesError(f"--split {split!r}: a split name is letters, digits, '_', '.', '-'")
    n = per_cell if per_cell is not None else DEFAULT_USER_PER_CELL
    if n <= 0:
        raise UserHousesError(f"--per-cell must be > 0, got {n}")
    houses = read_houses(source)
    targets = [split_dir(episodes_dir, split)] + [subset_dir(episodes_dir, split, s) for s, size in subset_sizes(split).items() if size <= n]
    if not force:
        check_ours(split, targets, houses)  # ForeignEpisodesError before anything is written
    install_houses(split, houses, houses_dir, force)
    if not force and up_to_date(split_dir(episodes_dir, split), houses, n, n):
        report = summarize_existing(split, episodes_dir)
    else:
        report = generate_split_episodes(houses, split, episodes_dir, per_cell=n, workers=workers)
    report.per_cell = n
    unfilled = {cell: why_unfilled(cell) for cell, s in report.cells.items() if s.count < n}
    (split_dir(episodes_dir, split) / "unfilled.json").write_text(json.dumps(unfilled, indent=1) + "\n")
    return UserSplitReport(report, [h.name for h in houses], unfilled)

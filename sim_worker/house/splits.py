"""Fixed house splits from fixed seeds: 72 train, 14 val, 14 test (the NRNS test split has 14 scenes).

Seeds are `SPLIT_SEED_BASE[split] + index`, so the splits never share a seed, and the generator also
mixes the split and the house name into its random stream: no test house shares anything drawn at
random with a training house. Training code must only ever list `split_house_names("train")`.
"""

from __future__ import annotations

from pathlib import Path

from services.episodes import GENERATED_SPLITS
from sim_worker.house.generator import generate_house
from sim_worker.house.schema import House, HouseFormatError, load_house, save_house

SPLIT_SIZES = dict(zip(GENERATED_SPLITS, (72, 14, 14)))
SPLIT_SEED_BASE = {"train": 100_000, "val": 200_000, "test": 300_000}


def _check_split(split: str) -> None:
    if split not in SPLIT_SIZES:
        raise ValueError(f"unknown split {split!r}: expected one of {list(SPLIT_SIZES)}")


def split_house_names(split: str) -> list[str]:
    """`<split>_000`, `<split>_001`, ... in order."""
    _check_split(split)
    return [f"{split}_{i:03d}" for i in range(SPLIT_SIZES[split])]


def house_seed(name: str) -> int:
    """The fixed seed of a split house, from its name (`test_003` -> 300003)."""
    split, _, index = name.rpartition("_")
    if split not in SPLIT_SIZES or not index.isdigit() or not (0 <= int(index) < SPLIT_SIZES[split]):
        raise ValueError(f"not a split house name: {name!r} (expected e.g. 'test_000'; sizes {SPLIT_SIZES})")
    return SPLIT_SEED_BASE[split] + int(index)


def house_for(name: str) -> House:
    """Generate one split house by name."""
    split = name.rpartition("_")[0]
    return generate_house(name, house_seed(name), split)


def split_dir(split: str, houses_dir: Path) -> Path:
    _check_split(split)
    return Path(houses_dir) / split


class ForeignHouseError(ValueError):
    """A house file in a split's folder that the generator did not write; it is not replaced without `force`."""


def build_split(split: str, houses_dir: Path, force: bool = False) -> list[Path]:
    """Write `<houses_dir>/<split>/<name>.json` for every house of the split; returns the paths.

    Existing files are kept when they hold exactly what the generator would write; a file the generator wrote
    for that name (its seed and split) that differs now (an older generator, an edit) is written again. A file
    it did not write (hand-made, converted, unreadable) is never replaced: ForeignHouseError names it and how
    to proceed, before anything is written. `force` rewrites every file.
    """
    out = split_dir(split, houses_dir)
    plan = [(out / f"{name}.json", house_for(name)) for name in split_house_names(split)]
    if not force:
        foreign = [f"{path} ({why})" for path, house in plan if (why := _not_generated(path, house)) is not None]
        if foreign:
            raise ForeignHouseError(
                f"{len(foreign)} house file(s) of split {split!r} were not made by the generator and would be "
                f"replaced: {'; '.join(foreign)}. Keep them by using another --data-dir, or pass --force to "
                f"replace them"
            )
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for path, house in plan:
        if force or not path.is_file() or _stale(path, house):
            save_house(house, path)
        paths.append(path)
    return paths


def _not_generated(path: Path, house: House) -> str | None:
    """Why the file at `path` is not the generator's own for `house`'s name; None when it is (or is absent)."""
    if not path.is_file():
        return None
    try:
        on_disk = load_house(path)
    except HouseFormatError as err:
        return f"not a readable house file: {str(err).splitlines()[0]}"
    if (on_disk.name, on_disk.split, on_disk.seed) != (house.name, house.split, house.seed):
        return f"name {on_disk.name!r}, split {on_disk.split!r}, seed {on_disk.seed}; the generator's is seed {house.seed}"
    return None


def _stale(path: Path, house: House) -> bool:
    return load_house(path) != house


def load_split(split: str, houses_dir: Path) -> list[House]:
    """Load every house of a split from `<houses_dir>/<split>/`; a missing file is an error naming it."""
    out = split_dir(split, houses_dir)
    houses = []
    for name in split_house_names(split):
        path = out / f"{name}.json"
        if not path.is_file():
            raise FileNotFoundError(f"house file {path} is missing: run `feudalnav houses --split {split}` first")
        houses.append(load_house(path))
    return houses

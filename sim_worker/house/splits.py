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


def build_split(split: str, houses_dir: Path, force: bool = False) -> list[Path]:
    """Write `<houses_dir>/<split>/<name>.json` for every house of the split; returns the paths.

    Existing files are kept when they hold exactly what the generator would write (so a stale or edited
    file is regenerated); `force` rewrites every file.
    """
    out = split_dir(split, houses_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for name in split_house_names(split):
        path = out / f"{name}.json"
        house = house_for(name)
        if force or not path.is_file() or _stale(path, house):
            save_house(house, path)
        paths.append(path)
    return paths


def _stale(path: Path, house: House) -> bool:
    try:
        return load_house(path) != house
    except HouseFormatError:
        return True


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

"""The splits the api can serve (GET /splits): every folder of DATA/episodes with episode files, its episodes per
cell, the houses they are in, and its named subsets. Counts are read from the files once per file version (path,
size and modification time), so a listing costs a directory walk after the first."""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

from services.episodes import SPLIT_NAME_PATTERN, EpisodeFormatError, episode_file_name, read_episode_file, subset_sizes
from services.metrics import CURVATURES, DIFFICULTIES

SUBSETS_DIR = "subsets"


@dataclass(frozen=True)
class SplitInfo:
    name: str
    episodes: int
    houses: int  # distinct scenes of its episodes
    house_files: int  # house files in DATA/houses/<name>/ (0: its houses live in another split's folder)
    cells: dict[str, int]  # "straight_easy" -> episodes
    subsets: list[str]  # named subsets a job may ask for: the fixed ones its cells can hold, and those on disk
    problem: str | None = None  # why its files could not be read


@functools.lru_cache(maxsize=512)
def _scenes_of(path: str, size: int, mtime_ns: int) -> tuple[int, frozenset[str]]:
    episodes = read_episode_file(Path(path))
    return len(episodes), frozenset(e.scene_id for e in episodes)


def split_info(episodes_dir: Path, houses_dir: Path, name: str) -> SplitInfo:
    folder = Path(episodes_dir) / name
    cells: dict[str, int] = {}
    scenes: set[str] = set()
    problem = None
    for c in CURVATURES:
        for d in DIFFICULTIES:
            path = folder / episode_file_name(c, d)
            if not path.is_file():
                continue
            stat = path.stat()
            try:
                count, found = _scenes_of(str(path), stat.st_size, stat.st_mtime_ns)
            except (EpisodeFormatError, OSError, ValueError) as err:
                problem = f"{path.name}: {err}"
                continue
            cells[f"{c}_{d}"] = count
            scenes |= found
    smallest = min(cells.values(), default=0)
    fixed = [s for s, size in subset_sizes(name).items() if size <= smallest or (folder / SUBSETS_DIR / s).is_dir()]
    on_disk = sorted(p.name.removesuffix(".json") for p in (folder / SUBSETS_DIR).glob("*") if p.name != ".work")
    house_folder = Path(houses_dir) / name
    house_files = len(list(house_folder.glob("*.json"))) if house_folder.is_dir() else 0
    return SplitInfo(name, sum(cells.values()), len(scenes), house_files, cells, sorted(set(fixed) | set(on_disk)), problem)


def list_splits(episodes_dir: Path, houses_dir: Path) -> list[SplitInfo]:
    root = Path(episodes_dir)
    if not root.is_dir():
        return []
    names = sorted(p.name for p in root.iterdir() if p.is_dir() and SPLIT_NAME_PATTERN.match(p.name) and any(p.glob("*.json.gz")))
    return [split_info(root, houses_dir, n) for n in names]

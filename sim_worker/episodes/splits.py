"""Episode files of whole splits, and the fixed subsets of them.

Layout under `episodes_dir`:
    <split>/{straight|curved}_{easy|medium|hard}.json.gz                   the full split
    <split>/subsets/<smoke|standard|dev>/{curvature}_{difficulty}.json.gz  its fixed subsets (dev: val only)
    <split>/.work/<house>.json.gz                                          per-house generation state (resumable)

Order inside a cell file, which also defines the subsets: houses are sorted by name and rotated by two per
cell (cell k starts at house 2k mod H), then taken round-robin, one episode of each house per round, each
house's episodes in its generation order. A subset of size n (`smoke` 2 per cell, `standard` 100 per cell,
and in val only `dev` 10 per cell: services.episodes.subset_sizes) is the first n episodes of each cell in
that order, so it is spread over the houses (smoke's 12 episodes come from 12 different houses when there are
14) and is exactly the first n of the full file. Because each house's stream does not depend on the quota
(see episode_gen), a subset built alone, quickly, holds the same episodes, byte for byte, as the same subset
cut from a full build.
"""

from __future__ import annotations

import gzip
import json
import logging
import math
import multiprocessing
import time
from collections.abc import Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path

from services.episodes import (
    CUSTOM_SPLIT,
    GENERATED_SPLITS,
    GENERATOR_VERSION,
    SUBSET_SIZES,
    Episode,
    check_generator_version,
    episode_file_name,
    read_episode_file,
    subset_size,
    subset_sizes,
    write_episode_file,
)
from services.metrics import CURVATURES, DIFFICULTIES
from sim_worker.episodes.generate import CELLS, SPLIT_CODES, HouseEpisodes, cell_name, generate_house_episodes
from sim_worker.episodes.manifest import check_ours, house_digest, manifest_version, up_to_date, write_manifest
from sim_worker.house.schema import House

log = logging.getLogger(__name__)

DEFAULT_PER_CELL = {"test": 1000, "val": 100, "train": 100}
SUBSETS = SUBSET_SIZES  # the subsets of every split; services.episodes.subset_sizes(split) adds val's `dev`
_WORK_FORMAT = 1


@dataclass(frozen=True)
class CellSummary:
    count: int
    mean_geodesic: float
    houses: int  # distinct houses in the cell


@dataclass
class BuildReport:
    """What build_episodes made: per-cell summaries of each written file set, time, work done."""

    split: str
    per_cell: int  # episodes asked for per cell (the subset size when only a subset was built)
    subset: str | None
    cells: dict[str, CellSummary] = field(default_factory=dict)
    files: list[Path] = field(default_factory=list)
    seconds: float = 0.0
    houses: int = 0  # houses of the split
    houses_used: int = 0  # distinct houses in the written cells
    houses_generated: int = 0  # houses whose streams had to be extended this time
    candidates_run: int = 0  # follower runs this time
    generation_seconds: float = 0.0  # summed over houses (CPU seconds across workers)
    shortfall: dict[str, int] = field(default_factory=dict)  # cells that could not be filled

    @property
    def episodes(self) -> int:
        return sum(c.count for c in self.cells.values())


def split_dir(episodes_dir: Path, split: str) -> Path:
    return Path(episodes_dir) / split


def subset_dir(episodes_dir: Path, split: str, subset: str) -> Path:
    return split_dir(episodes_dir, split) / "subsets" / subset


def _subset_size(split: str, subset: str) -> int:
    return subset_size(split, subset)


def interleave(states: Sequence[HouseEpisodes], cell: str, n: int) -> list[Episode]:
    """The first n episodes of a cell in the documented house-interleaved order."""
    ordered = sorted(states, key=lambda s: s.house_name)
    if not ordered:
        return []
    k = (2 * CELLS.index(cell)) % len(ordered)
    ordered = ordered[k:] + ordered[:k]
    out: list[Episode] = []
    rnd = 0
    while len(out) < n:
        took = False
        for s in ordered:
            eps = s.episodes[cell]
            if rnd < len(eps):
                out.append(eps[rnd])
                took = True
                if len(out) == n:
                    break
        if not took:
            break
        rnd += 1
    return out


def _work_path(episodes_dir: Path, split: str, house_name: str) -> Path:
    return split_dir(episodes_dir, split) / ".work" / f"{house_name}.json.gz"


def _load_work(path: Path, house: House, split: str) -> HouseEpisodes | None:
    try:
        data = json.loads(gzip.decompress(path.read_bytes()))
    except (OSError, EOFError, json.JSONDecodeError):
        return None
    if data.get("format") != _WORK_FORMAT or data.get("house_digest") != house_digest(house):
        return None  # another house or generator version: start again
    try:
        state = HouseEpisodes.from_json(data["state"])
    except (KeyError, TypeError, ValueError):
        return None
    return state if state.split == split and state.house_name == house.name else None


def _save_work(path: Path, house: House, state: HouseEpisodes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"format": _WORK_FORMAT, "house_digest": house_digest(house), "state": state.to_json()}
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(gzip.compress(json.dumps(payload).encode(), mtime=0))
    tmp.replace(path)


def _generate(args: tuple[House, str, dict[str, int], HouseEpisodes | None]) -> HouseEpisodes:
    house, split, quotas, state = args
    return generate_house_episodes(house, split, quotas, state=state)


def _fill(
    houses: Sequence[House], split: str, n: int, episodes_dir: Path, workers: int, report: BuildReport
) -> list[HouseEpisodes]:
    """Extend every house's streams until each cell's interleave can hold n episodes (or nothing grows). A split of
    the user's houses (any other name than the generated splits') draws its candidates as the "custom" split."""
    code = split if split in SPLIT_CODES else CUSTOM_SPLIT
    states: dict[str, HouseEpisodes] = {}
    for h in houses:
        states[h.name] = _load_work(_work_path(episodes_dir, split, h.name), h, code) or HouseEpisodes(h.name, code)
    by_name = {h.name: h for h in houses}
    quotas = {h.name: {c: math.ceil(n / len(houses)) for c in CELLS} for h in houses}
    generated: set[str] = set()
    while True:
        todo = [name for name in sorted(states) if not states[name].satisfied(quotas[name])]
        if todo:
            jobs = [(by_name[name], code, quotas[name], states[name]) for name in todo]
            # in-process jobs extend the state in place: take the counters before they run
            before = {name: (states[name].candidates_run, states[name].seconds) for name in todo}
            for state in _run_jobs(jobs, workers):
                runs0, secs0 = before[state.house_name]
                report.candidates_run += state.candidates_run - runs0
                report.generation_seconds += state.seconds - secs0
                states[state.house_name] = state
                generated.add(state.house_name)
                _save_work(_work_path(episodes_dir, split, state.house_name), by_name[state.house_name], state)
        grew = False
        for cell in CELLS:
            deficit = n - sum(s.count(cell) for s in states.values())
            growable = [s for s in states.values() if not s.exhausted(cell)]
            if deficit > 0 and growable:
                # houses that ran dry leave their share to the others
                extra = math.ceil(deficit / len(growable))
                for s in growable:
                    quotas[s.house_name][cell] = max(quotas[s.house_name][cell], s.count(cell)) + extra
                grew = True
        if not grew:
            break
    report.houses_generated = len(generated)
    return [states[name] for name in sorted(states)]


def _run_jobs(
    jobs: list[tuple[House, str, dict[str, int], HouseEpisodes | None]], workers: int
) -> Iterable[HouseEpisodes]:
    if workers <= 1 or len(jobs) == 1:
        for job in jobs:
            yield _generate(job)
        return
    # spawn: the parent may hold threads (logging, zenoh) that fork would copy in a broken state
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=ctx) as pool:
        futures = [pool.submit(_generate, job) for job in jobs]
        for fut in as_completed(futures):
            yield fut.result()


def _write_cells(
    directory: Path, states: Sequence[HouseEpisodes], n: int, report: BuildReport, record: bool
) -> None:
    scenes: set[str] = set()
    for cell in CELLS:
        curvature, difficulty = cell.split("_", 1)
        eps = interleave(states, cell, n)
        path = write_episode_file(directory / episode_file_name(curvature, difficulty), eps)
        report.files.append(path)
        if record:
            scenes |= {e.scene_id for e in eps}
            report.houses_used = len(scenes)
            report.cells[cell] = CellSummary(
                count=len(eps),
                mean_geodesic=float(sum(e.geodesic_distance for e in eps) / len(eps)) if eps else math.nan,
                houses=len({e.scene_id for e in eps}),
            )
            if len(eps) < n:
                report.shortfall[cell] = n - len(eps)


def generate_split_episodes(
    houses: Sequence[House],
    split: str,
    episodes_dir: Path,
    per_cell: int | None = None,
    subset: str | None = None,
    workers: int = 2,
) -> BuildReport:
    """Generate and write the episode files of a split from its houses (resuming earlier work).

    Without `subset`: the full split (per_cell episodes per cell, default by split) and all its subsets.
    With `subset`: only that subset's files, generating no more than it needs.
    """
    if not houses:
        raise ValueError(f"split {split!r} has no houses")
    names = [h.name for h in houses]
    if len(set(names)) != len(names):
        raise ValueError(f"houses: names must be unique, got {names}")
    t0 = time.perf_counter()
    episodes_dir = Path(episodes_dir)
    full_n = per_cell if per_cell is not None else DEFAULT_PER_CELL.get(split, 100)
    if full_n <= 0:
        raise ValueError(f"per_cell must be > 0, got {full_n}")
    n = _subset_size(split, subset) if subset is not None else full_n
    report = BuildReport(split=split, per_cell=n, subset=subset, houses=len(houses))
    states = _fill(houses, split, n, episodes_dir, workers, report)
    if subset is not None:
        _write_cells(subset_dir(episodes_dir, split, subset), states, n, report, record=True)
        write_manifest(subset_dir(episodes_dir, split, subset), houses, n)
    else:
        _write_cells(split_dir(episodes_dir, split), states, n, report, record=True)
        write_manifest(split_dir(episodes_dir, split), houses, n)
        for name, size in subset_sizes(split).items():
            if size <= n:
                _write_cells(subset_dir(episodes_dir, split, name), states, size, report, record=False)
                write_manifest(subset_dir(episodes_dir, split, name), houses, size)
    report.seconds = time.perf_counter() - t0
    return report


def episodes_exist(split: str, episodes_dir: Path, subset: str | None = None) -> bool:
    d = split_dir(episodes_dir, split) if subset is None else subset_dir(episodes_dir, split, subset)
    return all((d / episode_file_name(*c.split("_", 1))).is_file() for c in CELLS)


def _check_ours(split: str, episodes_dir: Path, houses: Sequence[House], subset: str | None, per_cell: int | None) -> None:
    """The folders this build writes must hold no episode files it did not make (manifest.check_ours)."""
    if subset is not None:
        targets = [subset_dir(episodes_dir, split, subset)]
    else:
        n = per_cell if per_cell is not None else DEFAULT_PER_CELL.get(split, 100)
        targets = [split_dir(episodes_dir, split)] + [subset_dir(episodes_dir, split, s) for s, size in subset_sizes(split).items() if size <= n]
    check_ours(split, targets, houses)


def build_episodes(
    split: str,
    houses_dir: Path,
    episodes_dir: Path,
    per_cell: int | None = None,
    subset: str | None = None,
    force: bool = False,
    workers: int = 2,
) -> BuildReport:
    """Episodes of a split from the split's house files (built first if missing); see generate_split_episodes.

    Files already there are kept when their manifest says they were made from these very houses by this
    generator version (and, for the full split, with `per_cell` when given); otherwise they are rebuilt,
    reusing the per-house work of unchanged houses. Episode files this command did not make from these houses
    are never replaced: ForeignEpisodesError says so before anything is written. `force` discards the work,
    replaces whatever is there and rebuilds everything.
    """
    from sim_worker.house import splits  # the house generator's module, needed only here

    episodes_dir = Path(episodes_dir)
    if subset is not None:
        _subset_size(split, subset)  # before any house is built
    houses = _load_or_build_houses(splits, split, Path(houses_dir))
    target = split_dir(episodes_dir, split) if subset is None else subset_dir(episodes_dir, split, subset)
    old = manifest_version(target)
    if old is not None and old != GENERATOR_VERSION:
        log.warning(
            "%s was made by episode generator version %s; this checkout's is %s: rebuilding it", target, old, GENERATOR_VERSION
        )
    if not force:
        if subset is None:
            if up_to_date(split_dir(episodes_dir, split), houses, 1, per_cell):
                return summarize_existing(split, episodes_dir)
        else:
            size = _subset_size(split, subset)
            if up_to_date(subset_dir(episodes_dir, split, subset), houses, size, size):
                return summarize_existing(split, episodes_dir, subset)
            own_files = episodes_exist(split, episodes_dir, subset)  # stale ones: readers prefer them, so rebuild
            if not own_files and up_to_date(split_dir(episodes_dir, split), houses, size, None):
                return summarize_existing(split, episodes_dir, subset)  # cut from the full files, same episodes
        _check_ours(split, episodes_dir, houses, subset, per_cell)
    else:
        for p in (split_dir(episodes_dir, split) / ".work").glob("*.json.gz"):
            p.unlink()
    return generate_split_episodes(houses, split, episodes_dir, per_cell=per_cell, subset=subset, workers=workers)


def _load_or_build_houses(splits_module: object, split: str, houses_dir: Path) -> list[House]:
    try:
        return list(splits_module.load_split(split, houses_dir))  # type: ignore[attr-defined]
    except FileNotFoundError:
        pass
    except ValueError as err:  # HouseFormatError: rebuild only when files are missing, never over bad ones
        if "not found" not in str(err):
            raise
    log.info("building the %s houses in %s", split, houses_dir)
    splits_module.build_split(split, houses_dir)  # type: ignore[attr-defined]
    return list(splits_module.load_split(split, houses_dir))  # type: ignore[attr-defined]


def _episode_source(split: str, episodes_dir: Path, subset: str | None) -> tuple[Path, int | None]:
    """Where a split's (or subset's) episodes are read from, and how many per cell: a subset's own files where
    they exist, else the first `limit` of each cell of the full split's files."""
    if subset is None:
        return split_dir(episodes_dir, split), None
    limit = _subset_size(split, subset)
    if episodes_exist(split, episodes_dir, subset):
        return subset_dir(episodes_dir, split, subset), limit
    return split_dir(episodes_dir, split), limit


def summarize_existing(split: str, episodes_dir: Path, subset: str | None = None) -> BuildReport:
    """A report of episode files already on disk (nothing generated); a subset may be cut from the full files."""
    t0 = time.perf_counter()
    d, limit = _episode_source(split, episodes_dir, subset)
    report = BuildReport(split=split, per_cell=0, subset=subset)
    scenes: set[str] = set()
    for cell in CELLS:
        path = d / episode_file_name(*cell.split("_", 1))
        eps = read_episode_file(path)[:limit]
        report.files.append(path)
        scenes |= {e.scene_id for e in eps}
        report.cells[cell] = CellSummary(
            count=len(eps),
            mean_geodesic=float(sum(e.geodesic_distance for e in eps) / len(eps)) if eps else math.nan,
            houses=len({e.scene_id for e in eps}),
        )
    report.per_cell = max((c.count for c in report.cells.values()), default=0)
    report.houses = report.houses_used = len(scenes)
    report.seconds = time.perf_counter() - t0
    return report


def load_episodes(
    split: str,
    subset: str | None = None,
    curvatures: Iterable[str] | None = None,
    difficulties: Iterable[str] | None = None,
    episodes_dir: Path | None = None,
) -> list[Episode]:
    """Episodes of a split (or of one of its subsets), cell by cell: straight then curved, easy to hard.

    A subset is read from its own files, or cut from the full files when only those exist (same episodes).
    """
    if episodes_dir is None:
        from services.settings import CommonSettings

        episodes_dir = CommonSettings().episodes_dir
    episodes_dir = Path(episodes_dir)
    curvatures = list(CURVATURES if curvatures is None else curvatures)
    difficulties = list(DIFFICULTIES if difficulties is None else difficulties)
    for c in curvatures:
        if c not in CURVATURES:
            raise ValueError(f"curvatures: unknown curvature {c!r}, expected one of {CURVATURES}")
    for d in difficulties:
        if d not in DIFFICULTIES:
            raise ValueError(f"difficulties: unknown difficulty {d!r}, expected one of {DIFFICULTIES}")
    directory, limit = _episode_source(split, episodes_dir, subset)
    out: list[Episode] = []
    for c in CURVATURES:
        for d in DIFFICULTIES:
            if c not in curvatures or d not in difficulties:
                continue
            path = directory / episode_file_name(c, d)
            if not path.is_file():
                if split not in GENERATED_SPLITS:
                    continue  # a split of the user's houses has the cells its houses could fill
                what = f"{split}" + (f" --subset {subset}" if subset else "")
                raise FileNotFoundError(f"episode file {path} is missing: run `feudalnav episodes --split {what}`")
            eps = read_episode_file(path)
            eps = eps if limit is None else eps[:limit]
            check_generator_version(eps, path, split, subset)
            out.extend(eps)
    if not out and not any(directory.glob("*.json.gz")):
        raise FileNotFoundError(f"no episode files in {directory}: `feudalnav episodes --split {split} --houses DIR` builds them")
    return out


__all__ = [
    "BuildReport",
    "CellSummary",
    "DEFAULT_PER_CELL",
    "SUBSETS",
    "build_episodes",
    "cell_name",
    "check_generator_version",
    "episodes_exist",
    "generate_split_episodes",
    "interleave",
    "load_episodes",
    "split_dir",
    "subset_dir",
    "summarize_existing",
]


def make_custom_split(
    data_dir: Path, split: str, *, houses: int, per_cell: int, name_prefix: str, first_seed: int,
    skip_hard: bool = True,
) -> list[Episode]:
    """A small split of freshly generated houses and episodes on disk (tests, benchmarks).

    Writes `<data_dir>/houses/<split>/` and `<data_dir>/episodes/<split>/` in the usual layout and returns
    the episodes as every reader sees them (read back from the files). `skip_hard` leaves out the hard
    cells, which small houses often cannot fill.
    """
    from sim_worker.house.generator import generate_house
    from sim_worker.house.schema import save_house

    wanted = [c for c in CELLS if not (skip_hard and c.endswith("hard"))]
    cells: dict[str, list[Episode]] = {c: [] for c in CELLS}
    for i in range(houses):
        house = generate_house(f"{name_prefix}{i}", first_seed + i, "test")
        save_house(house, Path(data_dir) / "houses" / split / f"{house.name}.json")
        state = generate_house_episodes(house, "test", {c: per_cell for c in wanted})
        for c in CELLS:
            cells[c].extend(state.episodes[c][:per_cell])
    out: list[Episode] = []
    for c, eps in cells.items():
        if eps:
            curvature, difficulty = c.split("_")
            path = write_episode_file(Path(data_dir) / "episodes" / split / episode_file_name(curvature, difficulty), eps)
            out.extend(read_episode_file(path))
    return out

"""Which episodes a job runs: split, subset, curvature/difficulty filters and a cap, read from the episode files.

All the reading of `<episodes_dir>/<split>/` happens in `select_episodes`. It follows the layout and order of
sim_worker/episodes/splits.py (which the api room may not import), so that a job runs the same episodes, in the
same order, as `feudalnav eval` with the same options; a test compares the two. What the two sides share, the
sizes of the fixed subsets of each split and the episode generator's version, lives in services.episodes.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from services.episodes import (
    SPLIT_NAME_PATTERN,
    Episode,
    EpisodeFormatError,
    StaleEpisodesError,
    check_generator_version,
    episode_file_name,
    read_episode_file,
    subset_home_splits,
    subset_sizes,
)
from services.metrics import CURVATURES, DIFFICULTIES

NAME_PATTERN = SPLIT_NAME_PATTERN  # split and subset names: no path separators
SUBSETS_DIR = "subsets"


class SelectionError(ValueError):
    """A job's episode selection that cannot be honoured; `field` names the request field at fault.

    `status_code` is the HTTP status the api answers with: 422 (the request names something that is not there).
    """

    status_code = 422

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message


class StaleEpisodes(SelectionError):
    """The selection is valid but its episode files were made by another episode generator version: 409, with
    the `feudalnav episodes ...` command that rebuilds them in the message."""

    status_code = 409


@dataclass(frozen=True)
class EpisodeSelection:
    split: str
    subset: str | None = None
    curvatures: Sequence[str] | None = None  # None: all
    difficulties: Sequence[str] | None = None  # None: all
    max_episodes: int | None = None  # None: no cap


def _subset_files(split_dir: Path, subset: str) -> Path | None:
    """The folder of a subset's own cell files (`<split>/subsets/<subset>/`), when the sim side wrote them."""
    d = split_dir / SUBSETS_DIR / subset
    return d if d.is_dir() and any(d.glob("*.json.gz")) else None


def _read_subset_keys(split_dir: Path, subset: str) -> set[str] | None:
    """A key-list subset: `<split>/subsets/<subset>.json`, a JSON list of episode keys (or {"episodes": [...]})."""
    path = split_dir / SUBSETS_DIR / f"{subset}.json"
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise SelectionError("subset", f"{path}: not a JSON subset file ({err})") from None
    keys = data.get("episodes") if isinstance(data, dict) else data
    if not isinstance(keys, list) or not all(isinstance(k, str) for k in keys):
        raise SelectionError("subset", f"{path}: must be a JSON list of episode keys 'scene/episode_id'")
    return set(keys)


def _unknown_subset(split_dir: Path, split: str, subset: str) -> str:
    """The message for a subset that `split` does not have, naming the subsets it has."""
    fixed = subset_sizes(split)
    on_disk = {p.name.removesuffix(".json") for p in (split_dir / SUBSETS_DIR).glob("*")}  # own folders, key lists
    known = sorted(set(fixed) | {n for n in on_disk if n in fixed or not subset_home_splits(n)})
    home = subset_home_splits(subset)
    where = f" (`{subset}` is a subset of {', '.join(home)} only)" if home else ""
    return f"unknown subset {subset!r} of split {split!r}: expected one of {known}{where}"


def select_episodes(episodes_dir: Path, selection: EpisodeSelection) -> list[Episode]:
    """The episodes of `selection`, in the order of the in-process evaluator; SelectionError names the field.

    Order: cell by cell in Table 1 order (straight easy/medium/hard, then curved), file order within a cell;
    `max_episodes` keeps the first n of that order (as `feudalnav eval --max-episodes` does). A subset is, in
    this order of preference: its own cell files `<split>/subsets/<subset>/` (sim_worker.episodes.splits
    writes them; a fixed subset keeps the first n of each, as the in-process reader does), the first
    n = services.episodes.subset_sizes(split)[subset] episodes of each full cell file (the same episodes, by
    that module's construction), or a key list `<split>/subsets/<subset>.json`. A fixed subset of another split
    only (`dev` outside val) is refused whatever files exist, as `feudalnav eval` refuses it. Episodes that
    record another episode generator version than services.episodes.GENERATOR_VERSION are refused with
    StaleEpisodes (409), whose message names the `feudalnav episodes` command that rebuilds them.
    """
    _check_fields(selection)
    root = Path(episodes_dir)
    split_dir = root / selection.split
    if not split_dir.is_dir():
        known = sorted(p.name for p in root.iterdir() if p.is_dir()) if root.is_dir() else []
        raise SelectionError("split", f"unknown split {selection.split!r} (no folder {split_dir}): expected one of {known}")
    source = _episode_source(split_dir, selection)
    out = _read_cells(source, _cells(source.directory, split_dir, selection), selection)
    if not out:
        raise SelectionError("subset" if selection.subset else "split", f"no episode of {source.directory} matches the filters")
    return out[: selection.max_episodes] if selection.max_episodes is not None else out


def _check_fields(selection: EpisodeSelection) -> None:
    """The names and filters themselves, before any file is looked at."""
    for field, name in (("split", selection.split), ("subset", selection.subset)):
        if name is not None and not NAME_PATTERN.match(name):
            raise SelectionError(field, f"{name!r} is not a valid name (letters, digits, '_', '.', '-')")
    for field, values, allowed in (
        ("curvatures", selection.curvatures, CURVATURES),
        ("difficulties", selection.difficulties, DIFFICULTIES),
    ):
        if values is not None:
            if not values:
                raise SelectionError(field, "must name at least one value (omit it for all)")
            bad = [v for v in values if v not in allowed]
            if bad:
                raise SelectionError(field, f"unknown value(s) {bad}: expected a subset of {list(allowed)}")
    if selection.max_episodes is not None and selection.max_episodes < 1:
        raise SelectionError("max_episodes", f"must be >= 1, got {selection.max_episodes}")


@dataclass(frozen=True)
class _Source:
    """Where a selection's episodes come from: the cell files' folder, the first n of each, or a key list."""

    directory: Path
    per_cell: int | None  # keep the first n of each cell file
    members: frozenset[str] | None  # keep these episode keys only
    rebuild_subset: str | None  # the subset the command that rebuilds stale files names (a fixed one's own files)


def _episode_source(split_dir: Path, selection: EpisodeSelection) -> _Source:
    fixed = subset_sizes(selection.split)
    directory, per_cell, members = split_dir, None, None
    if selection.subset is not None:
        subset = selection.subset
        if subset not in fixed and subset_home_splits(subset):  # a fixed subset of another split: `dev` outside val
            raise SelectionError("subset", _unknown_subset(split_dir, selection.split, subset))
        own = _subset_files(split_dir, subset)
        if own is not None:
            directory, per_cell = own, fixed.get(subset)
        elif subset in fixed:
            per_cell = fixed[subset]
        else:
            members = _read_subset_keys(split_dir, subset)
            if members is None:
                raise SelectionError("subset", _unknown_subset(split_dir, selection.split, subset))
    # the command that rebuilds stale files: a fixed subset's own (they are then preferred), else the split's
    rebuild_subset = selection.subset if selection.subset in fixed else None
    return _Source(directory, per_cell, None if members is None else frozenset(members), rebuild_subset)


def _cells(directory: Path, split_dir: Path, selection: EpisodeSelection) -> list[tuple[str, str]]:
    """The (curvature, difficulty) cells to read, in Table 1 order; a requested value without a file is refused."""
    in_dir = {(c, d) for c in CURVATURES for d in DIFFICULTIES if (directory / episode_file_name(c, d)).is_file()}
    if not in_dir:
        raise SelectionError("subset" if directory != split_dir else "split", f"no episode files (*_*.json.gz) in {directory}")
    # An explicitly requested value must have at least one file, else the request is silently narrower.
    for field, values, index in (("curvatures", selection.curvatures, 0), ("difficulties", selection.difficulties, 1)):
        for value in values or ():
            if not any(cell[index] == value for cell in in_dir):
                raise SelectionError(field, f"no episode file for {value!r} in {directory}")
    cells = [
        (c, d)
        for c in CURVATURES
        for d in DIFFICULTIES
        if (c, d) in in_dir and c in (selection.curvatures or CURVATURES) and d in (selection.difficulties or DIFFICULTIES)
    ]
    if not cells:
        raise SelectionError("difficulties", f"no episode file for the combination of filters in {directory}")
    return cells


def _read_cells(source: _Source, cells: list[tuple[str, str]], selection: EpisodeSelection) -> list[Episode]:
    out: list[Episode] = []
    seen: set[str] = set()
    for cell in cells:
        path = source.directory / episode_file_name(*cell)
        try:
            episodes = read_episode_file(path)
        except EpisodeFormatError as err:
            raise SelectionError("split", str(err)) from None
        if source.per_cell is not None:
            episodes = episodes[: source.per_cell]
        if source.members is not None:
            episodes = [e for e in episodes if e.key in source.members]
        try:
            check_generator_version(episodes, path, selection.split, source.rebuild_subset)
        except StaleEpisodesError as err:
            raise StaleEpisodes("subset" if source.rebuild_subset else "split", str(err)) from None
        for episode in episodes:
            if episode.key in seen:
                raise SelectionError("split", f"episode key {episode.key!r} appears twice in {source.directory}")
            seen.add(episode.key)
            out.append(episode)
    return out

"""Which episodes a job runs: split, subset, curvature/difficulty filters and a cap, read from the episode files.

All the reading of `<episodes_dir>/<split>/` happens in `select_episodes`, so that when the sim side settles
how it names subsets (sim_worker/episode_splits.py) only this function follows.
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from services.episodes import Episode, EpisodeFormatError, episode_file_name, read_episode_file
from services.metrics import CURVATURES, DIFFICULTIES

NAME_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,127}$")  # split and subset names: no path separators
SUBSETS_DIR = "subsets"


class SelectionError(ValueError):
    """A job's episode selection that cannot be honoured; `field` names the request field at fault."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message


@dataclass(frozen=True)
class EpisodeSelection:
    split: str
    subset: str | None = None
    curvatures: Sequence[str] | None = None  # None: all
    difficulties: Sequence[str] | None = None  # None: all
    max_episodes: int | None = None  # None: no cap


def _available(directory: Path, suffix: str) -> list[str]:
    return sorted(p.name.removesuffix(suffix) for p in directory.glob(f"*{suffix}")) if directory.is_dir() else []


def _read_subset(split_dir: Path, subset: str) -> set[str]:
    """A subset file is a JSON list of episode keys ("scene/episode_id"), or {"episodes": [...]} of them."""
    path = split_dir / SUBSETS_DIR / f"{subset}.json"
    if not path.is_file():
        known = _available(split_dir / SUBSETS_DIR, ".json")
        raise SelectionError("subset", f"unknown subset {subset!r} of split {split_dir.name!r}: expected one of {known}")
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise SelectionError("subset", f"{path}: not a JSON subset file ({err})") from None
    keys = data.get("episodes") if isinstance(data, dict) else data
    if not isinstance(keys, list) or not all(isinstance(k, str) for k in keys):
        raise SelectionError("subset", f"{path}: must be a JSON list of episode keys 'scene/episode_id'")
    return set(keys)


def select_episodes(episodes_dir: Path, selection: EpisodeSelection) -> list[Episode]:
    """The episodes of `selection`, in a stable order; raises SelectionError naming the field at fault.

    Order: cells in Table 1 order (straight easy/medium/hard, then curved), file order within a cell, then
    interleaved across cells so that a cap (`max_episodes`, a total) keeps every selected cell represented.
    """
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

    split_dir = Path(episodes_dir) / selection.split
    if not split_dir.is_dir():
        known = sorted(p.name for p in Path(episodes_dir).iterdir() if p.is_dir()) if Path(episodes_dir).is_dir() else []
        raise SelectionError("split", f"unknown split {selection.split!r} (no folder {split_dir}): expected one of {known}")
    curvatures = list(selection.curvatures or CURVATURES)
    difficulties = list(selection.difficulties or DIFFICULTIES)
    files = {(c, d): split_dir / episode_file_name(c, d) for c in curvatures for d in difficulties}
    in_split = {(c, d) for c in CURVATURES for d in DIFFICULTIES if (split_dir / episode_file_name(c, d)).is_file()}
    if not in_split:
        raise SelectionError("split", f"split {selection.split!r} has no episode files (*_*.json.gz) in {split_dir}")
    # An explicitly requested value must have at least one file, else the request is silently narrower.
    for field, values, index in (("curvatures", selection.curvatures, 0), ("difficulties", selection.difficulties, 1)):
        for value in values or ():
            if not any(cell[index] == value for cell in in_split):
                raise SelectionError(field, f"split {selection.split!r} has no episode file for {value!r} in {split_dir}")
    present = {cell: path for cell, path in files.items() if cell in in_split}
    if not present:
        raise SelectionError("split", f"split {selection.split!r} has no episode file for the combination of filters")

    members = _read_subset(split_dir, selection.subset) if selection.subset is not None else None
    cells: list[list[Episode]] = []
    for cell in files:
        if cell not in present:
            continue
        try:
            episodes = read_episode_file(present[cell])
        except EpisodeFormatError as err:
            raise SelectionError("split", str(err)) from None
        if members is not None:
            episodes = [e for e in episodes if e.key in members]
        cells.append(episodes)
    ordered: list[Episode] = []
    for i in range(max((len(c) for c in cells), default=0)):
        ordered.extend(c[i] for c in cells if i < len(c))
    seen: set[str] = set()
    unique = []
    for episode in ordered:
        if episode.key in seen:
            raise SelectionError("split", f"episode key {episode.key!r} appears twice in split {selection.split!r}")
        seen.add(episode.key)
        unique.append(episode)
    if not unique:
        where = f"subset {selection.subset!r} of " if selection.subset else ""
        raise SelectionError("subset" if selection.subset else "split", f"{where}split {selection.split!r}: no episode matches the filters")
    return unique[: selection.max_episodes] if selection.max_episodes is not None else unique

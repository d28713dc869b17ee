"""What a folder of episode files records about how it was made (manifest.json), and whether this generator made it.

The manifest names the generator's version, the episodes per cell and a digest of each house the files were made
from, so that a changed house or generator is noticed and rebuilt; files without such a manifest, or made from
other houses, are not this generator's, and `feudalnav episodes` never replaces them without --force.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from pathlib import Path

from services.episodes import GENERATOR_VERSION, episode_file_name
from sim_worker.episodes.generate import CELLS
from sim_worker.house.schema import House


def house_digest(house: House) -> str:
    text = json.dumps(house.model_dump(mode="json"), sort_keys=True)
    return hashlib.sha256(f"{GENERATOR_VERSION}:{text}".encode()).hexdigest()[:16]


def manifest_path(directory: Path) -> Path:
    return directory / "manifest.json"


def write_manifest(directory: Path, houses: Sequence[House], n: int) -> None:
    """What the files were made from, so that a changed house or generator is noticed and rebuilt."""
    data = {
        "generator_version": GENERATOR_VERSION,
        "per_cell": n,
        "houses": {h.name: house_digest(h) for h in sorted(houses, key=lambda h: h.name)},
    }
    manifest_path(directory).write_text(json.dumps(data, indent=1) + "\n")


def manifest_version(directory: Path) -> object:
    """The generator version a folder's manifest records (None without a readable manifest)."""
    try:
        return json.loads(manifest_path(directory).read_text()).get("generator_version")
    except (OSError, json.JSONDecodeError, AttributeError):
        return None


def up_to_date(directory: Path, houses: Sequence[House], min_per_cell: int, exact_per_cell: int | None) -> bool:
    if not all((directory / episode_file_name(*c.split("_", 1))).is_file() for c in CELLS):
        return False
    try:
        data = json.loads(manifest_path(directory).read_text())
    except (OSError, json.JSONDecodeError):
        return False
    per_cell = data.get("per_cell")
    return (
        data.get("generator_version") == GENERATOR_VERSION
        and data.get("houses") == {h.name: house_digest(h) for h in houses}
        and isinstance(per_cell, int)
        and per_cell >= min_per_cell
        and (exact_per_cell is None or per_cell == exact_per_cell)
    )


class ForeignEpisodesError(ValueError):
    """Episode files in a folder a split is written to that were not generated from these houses by this
    command (hand-made, another set of houses, another generator); they are not replaced without `force`."""


def why_not_ours(directory: Path, houses: Sequence[House]) -> str | None:
    """Why the episode files in `directory` are not this generator's from `houses` (None: none there, or ours).

    Ours: a manifest of the generator that names the same houses. Its version, the houses' contents and the
    episodes per cell may differ (an older generator, an edited house, another size): those are rebuilt.
    """
    present = [c for c in CELLS if (directory / episode_file_name(*c.split("_", 1))).is_file()]
    if not present:
        return None
    try:
        data = json.loads(manifest_path(directory).read_text())
    except (OSError, json.JSONDecodeError):
        return "no manifest of the episode generator beside them"
    if not isinstance(data, dict) or "generator_version" not in data or not isinstance(data.get("houses"), dict):
        return "their manifest is not the episode generator's"
    theirs, ours = sorted(data["houses"]), sorted(h.name for h in houses)
    if theirs != ours:
        return f"made from other houses ({', '.join(theirs[:4])}{', ...' if len(theirs) > 4 else ''})"
    return None


def check_ours(split: str, targets: Sequence[Path], houses: Sequence[House]) -> None:
    """Refuse, before anything is written, to replace episode files in `targets` that this generator did not make
    from `houses`: ForeignEpisodesError names them and how to proceed."""
    foreign = [f"{d} ({why})" for d in targets if (why := why_not_ours(d, houses)) is not None]
    if foreign:
        raise ForeignEpisodesError(
            f"episode files of split {split!r} that were not generated from its houses would be replaced: "
            f"{'; '.join(foreign)}. Keep them by using another --data-dir, or pass --force to replace them"
        )

"""Image-goal episodes in the NRNS / habitat layout, shared by the sim side, the api and the agent side.

Positions on disk follow habitat (y up, the agent looking along -z at identity rotation, quaternions
[x, y, z, w]); in memory an episode keeps both that record and the project's floor-plane poses (x, y, yaw
with z up), converted here and only here.
"""

from __future__ import annotations

import gzip
import hashlib
import json
import math
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from services.metrics import CURVATURES, DIFFICULTIES
from services.nav_types import Pose

EPISODE_FILE_KEYS = ("scene_id", "episode_id", "start_position", "start_rotation", "goals", "length_shortest")

# The splits of the seeded generator (72 / 14 / 14 houses, sim_worker/house/splits.py) and the split of every
# house that was not generated for one of them (hand-made, converted, or generated for another purpose).
GENERATED_SPLITS: tuple[str, ...] = ("train", "val", "test")
SPLIT_NAME_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,127}$")  # split and subset names: folder names, no path separators
CUSTOM_SPLIT = "custom"
HOUSE_SPLITS: tuple[str, ...] = (*GENERATED_SPLITS, CUSTOM_SPLIT)

# The fixed subsets of a split: the first n episodes of each curvature x difficulty cell in the house-interleaved
# order of sim_worker.episodes.splits. `smoke` and `standard` exist in every split; `dev` only in val, where
# thresholds and design choices are made, so that test is used for final numbers only.
SUBSET_SIZES: dict[str, int] = {"smoke": 2, "standard": 100}
SPLIT_SUBSET_SIZES: dict[str, dict[str, int]] = {"val": {"dev": 10}}
SUBSET_NAMES: tuple[str, ...] = (*SUBSET_SIZES, *(s for subs in SPLIT_SUBSET_SIZES.values() for s in subs if s not in SUBSET_SIZES))


def subset_sizes(split: str) -> dict[str, int]:
    """The fixed subsets of `split` and their sizes (episodes per cell)."""
    return {**SUBSET_SIZES, **SPLIT_SUBSET_SIZES.get(split, {})}


def subset_home_splits(subset: str) -> list[str]:
    """The splits that alone have the fixed subset `subset` (["val"] for `dev`; [] for the subsets of every split)."""
    return sorted(s for s, subs in SPLIT_SUBSET_SIZES.items() if subset in subs and subset not in SUBSET_SIZES)


def subset_size(split: str, subset: str) -> int:
    """Episodes per cell of a fixed subset; ValueError naming the subsets of the split otherwise."""
    sizes = subset_sizes(split)
    if subset not in sizes:
        others = subset_home_splits(subset)
        where = f" (`{subset}` is a subset of {', '.join(others)} only)" if others else ""
        raise ValueError(f"subset of split {split!r} must be one of {sorted(sizes)}, got {subset!r}{where}")
    return sizes[subset]


# The version of the episode generator (sim_worker.episodes.generate), recorded in every episode it makes as
# `info.generator_version` and in each episode folder's manifest. Bump it when the candidate stream changes:
# `feudalnav episodes` then rebuilds cached work files and episode files of another version, and both readers,
# sim_worker.episodes.splits.load_episodes and the api's episode selection, refuse them (check_generator_version).
# 2: the geodesic (length_shortest) is never below the straight start-goal line.
GENERATOR_VERSION = 2


class StaleEpisodesError(ValueError):
    """Episodes made by another version of the episode generator; the message names the command that rebuilds them."""


def episodes_command(split: str, subset: str | None = None) -> str:
    """The command that (re)builds the episode files of a split, or of one of its fixed subsets."""
    return f"feudalnav episodes --split {split}" + (f" --subset {subset}" if subset else "")


def check_generator_version(episodes: Iterable["Episode"], source: object, split: str, subset: str | None = None) -> None:
    """StaleEpisodesError when an episode was made by another generator version (its geodesics differ).

    Episodes without `info.generator_version` (hand-made or converted files) are taken as they are. `subset`
    names the fixed subset whose rebuild command the message gives (None: the full split's).
    """
    for e in episodes:
        version = e.info.get("generator_version")
        if version is not None and version != GENERATOR_VERSION:
            raise StaleEpisodesError(
                f"{source}: episode {e.key} was made by episode generator version {version}, this checkout's is "
                f"{GENERATOR_VERSION} (its geodesics differ): rebuild with `{episodes_command(split, subset)}`"
            )


class EpisodeFormatError(ValueError):
    """An episode file or record that cannot be used; the message names the file, episode and field."""


def pose_to_habitat(pose: Pose, floor_z: float = 0.0) -> tuple[list[float], list[float]]:
    """Floor-plane pose -> (habitat position [x, y_up, z], quaternion [x, y, z, w] about +y)."""
    theta = pose.yaw - math.pi / 2  # habitat's identity looks along -z, ours along +x
    return [pose.x, floor_z, -pose.y], [0.0, math.sin(theta / 2), 0.0, math.cos(theta / 2)]


def habitat_to_pose(position: Sequence[float], rotation: Sequence[float]) -> Pose:
    qx, qy, qz, qw = (float(v) for v in rotation)
    theta = 2.0 * math.atan2(qy, qw)
    yaw = math.atan2(math.sin(theta + math.pi / 2), math.cos(theta + math.pi / 2))
    return Pose(float(position[0]), -float(position[2]), yaw)


@dataclass(frozen=True)
class Episode:
    """One start/goal pair; `info` holds curvature, difficulty, geodesic and Euclidean distances, seed."""

    scene_id: str
    episode_id: str
    start: Pose
    goal: Pose
    length_shortest: float
    curvature: str
    difficulty: str
    geodesic_distance: float
    euclidean_distance: float
    seed: int
    info: dict[str, Any] = field(default_factory=dict)  # anything else the generator records

    @property
    def key(self) -> str:
        """Globally unique within a split: scene and episode id."""
        return f"{self.scene_id}/{self.episode_id}"

    def to_record(self) -> dict[str, Any]:
        start_pos, start_rot = pose_to_habitat(self.start)
        goal_pos, goal_rot = pose_to_habitat(self.goal)
        info = dict(self.info)
        info.update(
            curvature=self.curvature,
            difficulty=self.difficulty,
            geodesic_distance=self.geodesic_distance,
            euclidean_distance=self.euclidean_distance,
            seed=self.seed,
        )
        return {
            "scene_id": self.scene_id,
            "episode_id": self.episode_id,
            "start_position": start_pos,
            "start_rotation": start_rot,
            "goals": [{"position": goal_pos, "rotation": goal_rot}],
            "length_shortest": self.length_shortest,
            "info": info,
        }

    @classmethod
    def from_record(cls, rec: Any, source: str = "<record>") -> "Episode":
        where = f"{source}: episode {rec.get('episode_id', '?') if isinstance(rec, dict) else '?'}"
        if not isinstance(rec, dict):
            raise EpisodeFormatError(f"{where}: an episode must be an object")
        for key in EPISODE_FILE_KEYS:
            if key not in rec:
                raise EpisodeFormatError(f"{where}: missing field {key!r}")
        info = rec.get("info")
        if not isinstance(info, dict):
            raise EpisodeFormatError(f"{where}: field 'info' must be an object with curvature and difficulty")
        try:
            goals = rec["goals"]
            if not goals or "position" not in goals[0] or "rotation" not in goals[0]:
                raise EpisodeFormatError(f"{where}: field 'goals' needs one goal with position and rotation")
            for name, vec, n in (
                ("start_position", rec["start_position"], 3),
                ("start_rotation", rec["start_rotation"], 4),
                ("goals[0].position", goals[0]["position"], 3),
                ("goals[0].rotation", goals[0]["rotation"], 4),
            ):
                if not isinstance(vec, list) or len(vec) != n or not all(isinstance(v, (int, float)) for v in vec):
                    raise EpisodeFormatError(f"{where}: field {name!r} must be a list of {n} numbers")
            curvature, difficulty = info.get("curvature"), info.get("difficulty")
            if curvature not in CURVATURES:
                raise EpisodeFormatError(f"{where}: field 'info.curvature' must be one of {CURVATURES}, got {curvature!r}")
            if difficulty not in DIFFICULTIES:
                raise EpisodeFormatError(f"{where}: field 'info.difficulty' must be one of {DIFFICULTIES}, got {difficulty!r}")
            length = float(rec["length_shortest"])
            if not math.isfinite(length) or length <= 0:
                raise EpisodeFormatError(f"{where}: field 'length_shortest' must be a positive number, got {length}")
            extra = {k: v for k, v in info.items() if k not in ("curvature", "difficulty", "geodesic_distance", "euclidean_distance", "seed")}
            return cls(
                scene_id=str(rec["scene_id"]),
                episode_id=str(rec["episode_id"]),
                start=habitat_to_pose(rec["start_position"], rec["start_rotation"]),
                goal=habitat_to_pose(goals[0]["position"], goals[0]["rotation"]),
                length_shortest=length,
                curvature=curvature,
                difficulty=difficulty,
                geodesic_distance=float(info.get("geodesic_distance", length)),
                euclidean_distance=float(info.get("euclidean_distance", math.nan)),
                seed=int(info.get("seed", 0)),
                info=extra,
            )
        except (TypeError, ValueError, KeyError) as err:
            if isinstance(err, EpisodeFormatError):
                raise
            raise EpisodeFormatError(f"{where}: {err}") from None


def episode_file_name(curvature: str, difficulty: str) -> str:
    return f"{curvature}_{difficulty}.json.gz"


def write_episode_file(path: Path, episodes: Iterable[Episode]) -> Path:
    """Gzipped JSON {"episodes": [...]}, written atomically and byte-reproducibly (mtime 0)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = json.dumps({"episodes": [e.to_record() for e in episodes]}, separators=(",", ":")).encode()
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as fh, gzip.GzipFile(fileobj=fh, mode="wb", mtime=0, filename="") as gz:
        gz.write(payload)
    tmp.replace(path)
    return path


def read_episode_file(path: Path) -> list[Episode]:
    path = Path(path)
    try:
        data = json.loads(gzip.decompress(path.read_bytes()))
    except FileNotFoundError:
        raise EpisodeFormatError(f"episode file not found: {path}") from None
    except (OSError, EOFError, json.JSONDecodeError, UnicodeDecodeError) as err:
        raise EpisodeFormatError(f"{path}: not a gzipped JSON episode file ({err})") from None
    if not isinstance(data, dict) or not isinstance(data.get("episodes"), list):
        raise EpisodeFormatError(f"{path}: top level must be an object with an 'episodes' list")
    return [Episode.from_record(rec, str(path)) for rec in data["episodes"]]


def parse_per_cell(spec: str) -> tuple[int, int]:
    """"A:B" -> (A, B) with 0 <= A < B; ValueError naming the spec otherwise."""
    try:
        a, b = (int(v) for v in spec.split(":"))
    except ValueError:
        raise ValueError(f"per-cell range must be A:B (two integers), got {spec!r}") from None
    if not 0 <= a < b:
        raise ValueError(f"per-cell range A:B needs 0 <= A < B, got {spec!r}")
    return a, b


def per_cell_range(episodes: Iterable[Episode], a: int, b: int) -> list[Episode]:
    """Episodes a..b-1 of each (curvature, difficulty) cell, in the given order."""
    seen: dict[tuple[str, str], int] = {}
    out = []
    for e in episodes:
        k = (e.curvature, e.difficulty)
        if a <= seen.get(k, 0) < b:
            out.append(e)
        seen[k] = seen.get(k, 0) + 1
    return out


def episode_seed(base_seed: int, episode_key: str) -> int:
    """Per-episode seed from a job seed and the episode key: stable across processes (never `hash()`)."""
    digest = hashlib.sha256(f"{int(base_seed)}:{episode_key}".encode()).digest()
    return int.from_bytes(digest[:4], "little")

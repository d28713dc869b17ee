"""Image-goal episodes of one house by the NRNS protocol (REFERENCE.md section 1).

For candidate `a` of difficulty `d` in a house:
- start: a uniform navigable point, yaw uniform in [0, 2pi), from a Generator seeded by (split, house, a);
  the same start serves the three difficulties (one FMM field per start);
- target: a uniform navigable point among those whose geodesic distance from the start lies in d's bin;
  this is NRNS's "sample a navigable point, reject it if outside the bin", without the rejected draws;
- goal: the final pose of the shortest-path follower run from the start pose to the target, so the goal
  image looks along the path's last heading; rejected if the follower does not reach the target;
- geodesic = length_shortest = FMM distance from the start field interpolated at the goal's exact final
  position, bounded below by the start-goal straight line (geodesic.geodesic_at); rejected when
  unreachable, when outside d's bin (the follower stops up to goal_radius short of the target), when the
  start is within 1.0 m (Euclidean) of the goal, or when the floors differ by more than 0.35 m;
- straight iff geodesic / (euclidean + 1e-5) < 1.2 and the rotation between the start and goal headings is
  <= 35 deg, else curved.

Every candidate is a pure function of (split, house, a, d), so each curvature x difficulty cell of a house is
a stream whose content does not depend on how many episodes are asked for: asking for more only extends it.
Generation is therefore resumable (HouseEpisodes holds the position of each stream) and a small build is
always a prefix of a large one.
"""

from __future__ import annotations

import math
import time
import zlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from services.episodes import GENERATOR_VERSION, Episode
from services.metrics import CURVATURES, DIFFICULTIES
from services.nav_types import FORWARD_STEP_M, MAX_EPISODE_STEPS, Pose
from sim_worker.world.follower import follow
from sim_worker.world.geodesic import distance_field, geodesic_at, sample_field
from sim_worker.house.schema import House
from sim_worker.world.navgrid import NavGrid

# GENERATOR_VERSION (services.episodes, so that the api checks the files it serves against it too): bump it when
# the candidate stream below changes; cached work files and episode files of another version are then rebuilt by
# `feudalnav episodes`, and readers refuse them.

DIFFICULTY_BINS_M: dict[str, tuple[float, float]] = {"easy": (1.5, 3.0), "medium": (3.0, 5.0), "hard": (5.0, 10.0)}
STRAIGHT_MAX_RATIO = 1.2
STRAIGHT_MAX_ROTATION_DEG = 35.0
MIN_START_GOAL_EUCLIDEAN_M = 1.0  # closer and the agent would succeed by stopping at once
MAX_FLOOR_HEIGHT_DIFF_M = 0.35
FOLLOWER_GOAL_RADIUS_M = FORWARD_STEP_M
# A stream is abandoned after this many candidates, or earlier when a cell has nothing after the second
# number (a house without 5 m of straight line never yields straight-hard). Both are fixed numbers, not a
# function of the quota, so that a small build stays a prefix of a large one.
MAX_CANDIDATES_PER_DIFFICULTY = 6000
HOPELESS_AFTER_CANDIDATES = 1500

_FOLLOWER_FIELD_MARGIN_M = 2.0
_START_FIELD_REACH_M = max(hi for _, hi in DIFFICULTY_BINS_M.values()) + 1.0

SPLIT_CODES = {"train": 1, "val": 2, "test": 3, "custom": 4}


def cell_name(curvature: str, difficulty: str) -> str:
    return f"{curvature}_{difficulty}"


CELLS: tuple[str, ...] = tuple(cell_name(c, d) for c in CURVATURES for d in DIFFICULTIES)


def rotation_deg(yaw_a: float, yaw_b: float) -> float:
    """Absolute heading change between two yaws, degrees in [0, 180]."""
    d = (yaw_b - yaw_a + math.pi) % (2 * math.pi) - math.pi
    return abs(math.degrees(d))


def classify_difficulty(geodesic: float) -> str | None:
    """easy 1.5-3 m, medium 3-5 m, hard 5-10 m (lower bound inclusive); None outside every bin."""
    for name, (lo, hi) in DIFFICULTY_BINS_M.items():
        if lo <= geodesic < hi:
            return name
    return None


def classify_curvature(geodesic: float, euclidean: float, start_yaw: float, goal_yaw: float) -> str:
    """NRNS: straight iff geodesic/(euclidean + 1e-5) < 1.2 and the heading rotation is <= 35 deg."""
    straight = (
        geodesic / (euclidean + 1e-5) < STRAIGHT_MAX_RATIO
        and rotation_deg(start_yaw, goal_yaw) <= STRAIGHT_MAX_ROTATION_DEG
    )
    return "straight" if straight else "curved"


def house_key(house: House) -> int:
    """A stable 32-bit key of the house (never Python's hash(), which changes per process)."""
    return zlib.crc32(house.name.encode())


def start_rng(split: str, house: House, candidate: int) -> np.random.Generator:
    return np.random.default_rng(
        np.random.SeedSequence([SPLIT_CODES[split], house_key(house), house.seed or 0, candidate])
    )


def target_rng(split: str, house: House, candidate: int, difficulty: str) -> np.random.Generator:
    code = DIFFICULTIES.index(difficulty) + 1
    return np.random.default_rng(
        np.random.SeedSequence([SPLIT_CODES[split], house_key(house), house.seed or 0, candidate, code])
    )


@dataclass(frozen=True)
class Start:
    """One candidate start with its geodesic field (shared by the three difficulties)."""

    pose: Pose
    field: np.ndarray


def make_start(grid: NavGrid, split: str, house: House, candidate: int) -> Start:
    rng = start_rng(split, house, candidate)
    x, y = grid.sample_free(rng)
    yaw = float(rng.uniform(0.0, 2.0 * math.pi))
    pose = Pose(x, y, math.atan2(math.sin(yaw), math.cos(yaw)))
    # no bin reaches beyond 10 m: stopping the front a little past it changes no value that is used
    return Start(pose=pose, field=distance_field(grid, (x, y), max_distance=_START_FIELD_REACH_M))


@dataclass(frozen=True)
class CandidateResult:
    """What became of one candidate: an episode, or the reason it was rejected."""

    episode: Episode | None
    reason: str  # "ok" or why it was rejected


def make_candidate(
    grid: NavGrid, house: House, split: str, start: Start, candidate: int, difficulty: str
) -> CandidateResult:
    """Target, follower run, checks and classification of candidate (candidate, difficulty)."""
    rng = target_rng(split, house, candidate, difficulty)
    seed = int(rng.integers(0, 2**31 - 1))  # drawn first so it never depends on what follows
    lo, hi = DIFFICULTY_BINS_M[difficulty]
    flat = np.flatnonzero((start.field >= lo) & (start.field < hi))
    if len(flat) == 0:
        return CandidateResult(None, "no target in bin")
    i, j = divmod(int(flat[int(rng.integers(len(flat)))]), grid.shape[1])
    u, v = rng.random(2)
    target = (float(grid.origin[0] + (j + u) * grid.cell), float(grid.origin[1] + (i + v) * grid.cell))
    # the follower never needs the field much beyond the start's own distance: stop the front there
    reach = sample_field(grid, start.field, target) + _FOLLOWER_FIELD_MARGIN_M
    to_target = distance_field(grid, target, max_distance=reach)
    run = follow(
        grid, start.pose, target, max_steps=MAX_EPISODE_STEPS, goal_radius=FOLLOWER_GOAL_RADIUS_M, field_to_goal=to_target
    )
    if not run.reached:
        return CandidateResult(None, "follower did not reach the target")
    goal = run.final_pose
    geodesic = geodesic_at(grid, start.field, (start.pose.x, start.pose.y), (goal.x, goal.y))
    if not math.isfinite(geodesic):
        return CandidateResult(None, "goal unreachable")
    euclidean = start.pose.distance_to(goal)
    if euclidean <= MIN_START_GOAL_EUCLIDEAN_M:
        return CandidateResult(None, "start within 1 m of the goal")
    start_floor_z = goal_floor_z = 0.0  # houses have one floor at z = 0; kept for the protocol's check
    if abs(goal_floor_z - start_floor_z) > MAX_FLOOR_HEIGHT_DIFF_M:
        return CandidateResult(None, "goal on another floor")
    if classify_difficulty(geodesic) != difficulty:
        return CandidateResult(None, "goal outside the difficulty bin")
    curvature = classify_curvature(geodesic, euclidean, start.pose.yaw, goal.yaw)
    episode = Episode(
        scene_id=house.name,
        episode_id=f"{house.name}-{difficulty}-{candidate:05d}",
        start=start.pose,
        goal=goal,
        length_shortest=geodesic,
        curvature=curvature,
        difficulty=difficulty,
        geodesic_distance=geodesic,
        euclidean_distance=euclidean,
        seed=seed,
        info={
            "split": split,
            "house_seed": house.seed,
            "candidate": candidate,
            "target": [target[0], target[1]],
            "rotation_deg": rotation_deg(start.pose.yaw, goal.yaw),
            "follower_steps": run.num_steps,
            "follower_collisions": run.collisions,
            "generator_version": GENERATOR_VERSION,
        },
    )
    return CandidateResult(episode, "ok")


@dataclass
class HouseEpisodes:
    """Generation state of one house: per difficulty, the next candidate; per cell, the episodes so far."""

    house_name: str
    split: str
    next_candidate: dict[str, int] = field(default_factory=lambda: {d: 0 for d in DIFFICULTIES})
    episodes: dict[str, list[Episode]] = field(default_factory=lambda: {c: [] for c in CELLS})
    rejected: dict[str, int] = field(default_factory=dict)
    seconds: float = 0.0  # generation time spent so far
    candidates_run: int = 0
    starts_made: int = 0

    def count(self, cell: str) -> int:
        return len(self.episodes[cell])

    def exhausted(self, cell: str) -> bool:
        """This house's stream for the cell is over (its difficulty's candidates ran out, or it is hopeless)."""
        difficulty = cell.split("_", 1)[1]
        n = self.next_candidate[difficulty]
        return n >= MAX_CANDIDATES_PER_DIFFICULTY or (n >= HOPELESS_AFTER_CANDIDATES and not self.episodes[cell])

    def satisfied(self, quotas: dict[str, int]) -> bool:
        return all(self.count(c) >= quotas.get(c, 0) or self.exhausted(c) for c in CELLS)

    # --- exact serialisation (JSON floats round-trip bit-exactly; the habitat record would not) --------
    def to_json(self) -> dict[str, Any]:
        return {
            "house_name": self.house_name,
            "split": self.split,
            "next_candidate": self.next_candidate,
            "rejected": self.rejected,
            "seconds": self.seconds,
            "candidates_run": self.candidates_run,
            "starts_made": self.starts_made,
            "episodes": {c: [_episode_to_json(e) for e in eps] for c, eps in self.episodes.items()},
        }

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> "HouseEpisodes":
        state = cls(house_name=data["house_name"], split=data["split"])
        state.next_candidate = {d: int(data["next_candidate"][d]) for d in DIFFICULTIES}
        state.rejected = {str(k): int(v) for k, v in data.get("rejected", {}).items()}
        state.seconds = float(data.get("seconds", 0.0))
        state.candidates_run = int(data.get("candidates_run", 0))
        state.starts_made = int(data.get("starts_made", 0))
        state.episodes = {c: [_episode_from_json(e) for e in data["episodes"][c]] for c in CELLS}
        return state


def _episode_to_json(e: Episode) -> dict[str, Any]:
    return {
        "scene_id": e.scene_id,
        "episode_id": e.episode_id,
        "start": [e.start.x, e.start.y, e.start.yaw],
        "goal": [e.goal.x, e.goal.y, e.goal.yaw],
        "length_shortest": e.length_shortest,
        "curvature": e.curvature,
        "difficulty": e.difficulty,
        "geodesic_distance": e.geodesic_distance,
        "euclidean_distance": e.euclidean_distance,
        "seed": e.seed,
        "info": e.info,
    }


def _episode_from_json(d: dict[str, Any]) -> Episode:
    return Episode(
        scene_id=d["scene_id"],
        episode_id=d["episode_id"],
        start=Pose(*d["start"]),
        goal=Pose(*d["goal"]),
        length_shortest=d["length_shortest"],
        curvature=d["curvature"],
        difficulty=d["difficulty"],
        geodesic_distance=d["geodesic_distance"],
        euclidean_distance=d["euclidean_distance"],
        seed=d["seed"],
        info=d["info"],
    )


def generate_house_episodes(
    house: House,
    split: str,
    quotas: dict[str, int],
    state: HouseEpisodes | None = None,
    grid: NavGrid | None = None,
) -> HouseEpisodes:
    """Extend the house's streams until every cell holds its quota (or its stream is exhausted).

    `quotas` maps cell names ("straight_easy", ...) to episode counts; `state` resumes an earlier call.
    """
    unknown = set(quotas) - set(CELLS)
    if unknown:
        raise ValueError(f"quotas: unknown cells {sorted(unknown)}; expected names from {CELLS}")
    if split not in SPLIT_CODES:
        raise ValueError(f"split must be one of {sorted(SPLIT_CODES)}, got {split!r}")
    t0 = time.perf_counter()
    grid = grid if grid is not None else NavGrid.from_house(house)
    state = state if state is not None else HouseEpisodes(house_name=house.name, split=split)
    if state.house_name != house.name or state.split != split:
        raise ValueError(f"state is for {state.split}/{state.house_name}, not {split}/{house.name}")

    def wanted(d: str) -> bool:
        cells = [cell_name(c, d) for c in CURVATURES]
        return any(state.count(c) < quotas.get(c, 0) and not state.exhausted(c) for c in cells)

    while True:
        active = [d for d in DIFFICULTIES if wanted(d)]
        if not active:
            break
        # the lowest pending candidate index among the active difficulties shares one start (one FMM)
        candidate = min(state.next_candidate[d] for d in active)
        start = make_start(grid, split, house, candidate)
        state.starts_made += 1
        for d in active:
            if state.next_candidate[d] != candidate:
                continue
            result = make_candidate(grid, house, split, start, candidate, d)
            state.candidates_run += 1
            state.next_candidate[d] = candidate + 1
            if result.episode is None:
                state.rejected[result.reason] = state.rejected.get(result.reason, 0) + 1
                continue
            cell = cell_name(result.episode.curvature, d)
            if not state.episodes[cell] and candidate >= HOPELESS_AFTER_CANDIDATES:
                continue  # the cell was declared hopeless: keep that verdict whatever the quota
            state.episodes[cell].append(result.episode)
    state.seconds += time.perf_counter() - t0
    return state

"""Episode metrics (NRNS / habitat definitions) and their aggregation into the paper's Table 1 layout.

The sim side computes the inputs with privileged ground truth; this module only does arithmetic, so the
in-process evaluator and the distributed service produce identical numbers from identical trajectories.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass

from services.nav_types import MAX_EPISODE_STEPS, SUCCESS_DISTANCE_M

CURVATURES = ("straight", "curved")
DIFFICULTIES = ("easy", "medium", "hard")
METRIC_NAMES = ("success", "spl", "soft_spl", "distance_to_goal", "num_steps", "collisions")


@dataclass(frozen=True)
class EpisodeMetrics:
    """Per-episode figures; names follow habitat so results can be compared with other tools."""

    success: float
    spl: float
    soft_spl: float
    distance_to_goal: float  # geodesic, final position to goal (m)
    euclidean_to_goal: float  # final position to goal (m); what NRNS success uses
    num_steps: int  # actions taken, stop included
    collisions: int
    path_length: float  # sum of the per-step Euclidean moves actually made (m)
    length_shortest: float  # geodesic start-to-goal length of the episode (m)
    stopped: bool  # the agent called stop (as opposed to running out of steps)

    def as_dict(self) -> dict[str, float | int | bool]:
        return asdict(self)


def episode_metrics(
    *,
    length_shortest: float,
    path_length: float,
    euclidean_to_goal: float,
    geodesic_to_goal: float,
    geodesic_start_to_goal: float,
    num_steps: int,
    collisions: int,
    stopped: bool,
    max_steps: int = MAX_EPISODE_STEPS,
    success_distance: float = SUCCESS_DISTANCE_M,
) -> EpisodeMetrics:
    """NRNS success (within 1 m Euclidean, fewer than max_steps actions) and SPL; habitat soft-SPL.

    A stop is not required for NRNS success beyond the step cap: an episode that ends at the cap fails.
    """
    for name, value in (
        ("length_shortest", length_shortest),
        ("path_length", path_length),
        ("euclidean_to_goal", euclidean_to_goal),
        ("geodesic_start_to_goal", geodesic_start_to_goal),
    ):
        if not math.isfinite(value) or value < 0:
            raise ValueError(f"{name} must be a finite, non-negative distance, got {value!r}")
    if num_steps < 0 or collisions < 0:
        raise ValueError(f"num_steps and collisions must be >= 0, got {num_steps}, {collisions}")
    success = float(euclidean_to_goal <= success_distance and num_steps < max_steps)
    spl = success * length_shortest / max(length_shortest, path_length, 1e-9)
    d0 = geodesic_start_to_goal
    d_t = geodesic_to_goal if math.isfinite(geodesic_to_goal) else d0
    soft_spl = max(0.0, 1.0 - d_t / max(d0, 1e-9)) * d0 / max(d0, path_length, 1e-9)
    return EpisodeMetrics(
        success=success,
        spl=spl,
        soft_spl=soft_spl,
        distance_to_goal=float(geodesic_to_goal),
        euclidean_to_goal=float(euclidean_to_goal),
        num_steps=int(num_steps),
        collisions=int(collisions),
        path_length=float(path_length),
        length_shortest=float(length_shortest),
        stopped=bool(stopped),
    )


@dataclass(frozen=True)
class CellSummary:
    curvature: str
    difficulty: str  # one of DIFFICULTIES, or "average" (mean of the three difficulty cells)
    episodes: int
    success: float  # percent
    spl: float  # percent
    soft_spl: float  # percent
    distance_to_goal: float  # mean metres
    num_steps: float
    collisions: float


def _mean(values: Sequence[float]) -> float:
    return sum(values) / len(values) if values else float("nan")


def summarize(
    rows: Iterable[Mapping[str, object]],
) -> list[CellSummary]:
    """Aggregate per-episode rows (each with curvature, difficulty and the metric names) into Table 1.

    Returns one summary per (curvature, difficulty) cell that has episodes, plus an "average" row per
    curvature: the mean of its difficulty cells' figures (as the paper averages easy/medium/hard), not
    the episode-weighted mean.
    """
    cells: dict[tuple[str, str], list[Mapping[str, object]]] = {}
    for row in rows:
        curvature, difficulty = str(row["curvature"]), str(row["difficulty"])
        if curvature not in CURVATURES:
            raise ValueError(f"curvature must be one of {CURVATURES}, got {curvature!r}")
        if difficulty not in DIFFICULTIES:
            raise ValueError(f"difficulty must be one of {DIFFICULTIES}, got {difficulty!r}")
        cells.setdefault((curvature, difficulty), []).append(row)
    out: list[CellSummary] = []
    for curvature in CURVATURES:
        per_difficulty: list[CellSummary] = []
        for difficulty in DIFFICULTIES:
            members = cells.get((curvature, difficulty))
            if not members:
                continue

            def col(name: str, members: list[Mapping[str, object]] = members) -> list[float]:
                return [float(m[name]) for m in members]  # type: ignore[arg-type]

            per_difficulty.append(
                CellSummary(
                    curvature=curvature,
                    difficulty=difficulty,
                    episodes=len(members),
                    success=100.0 * _mean(col("success")),
                    spl=100.0 * _mean(col("spl")),
                    soft_spl=100.0 * _mean(col("soft_spl")),
                    distance_to_goal=_mean([v for v in col("distance_to_goal") if math.isfinite(v)]),
                    num_steps=_mean(col("num_steps")),
                    collisions=_mean(col("collisions")),
                )
            )
        if not per_difficulty:
            continue
        out.extend(per_difficulty)
        out.append(
            CellSummary(
                curvature=curvature,
                difficulty="average",
                episodes=sum(c.episodes for c in per_difficulty),
                success=_mean([c.success for c in per_difficulty]),
                spl=_mean([c.spl for c in per_difficulty]),
                soft_spl=_mean([c.soft_spl for c in per_difficulty]),
                distance_to_goal=_mean([c.distance_to_goal for c in per_difficulty]),
                num_steps=_mean([c.num_steps for c in per_difficulty]),
                collisions=_mean([c.collisions for c in per_difficulty]),
            )
        )
    return out


def format_table(summary: Sequence[CellSummary], title: str = "") -> str:
    """The paper's Table 1 layout as text: one row per curvature, Succ/SPL per difficulty and average."""
    by_key = {(c.curvature, c.difficulty): c for c in summary}
    cols = (*DIFFICULTIES, "average")
    head1 = f"{'':10}" + "".join(f"| {c.capitalize():^17}" for c in cols)
    head2 = f"{'':10}" + "".join(f"| {'Succ':>7} {'SPL':>7}  " for _ in cols)
    lines = [title] if title else []
    lines += [head1, head2, "-" * len(head2)]
    for curvature in CURVATURES:
        if not any(k[0] == curvature for k in by_key):
            continue
        cells = []
        for c in cols:
            s = by_key.get((curvature, c))
            cells.append(f"| {s.success:7.1f} {s.spl:7.1f}  " if s else f"| {'-':>7} {'-':>7}  ")
        lines.append(f"{curvature.capitalize():10}" + "".join(cells))
    counts = ", ".join(f"{c.curvature}/{c.difficulty}={c.episodes}" for c in summary if c.difficulty != "average")
    lines.append(f"episodes: {counts}")
    return "\n".join(lines)

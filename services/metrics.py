"""Episode metrics (NRNS / habitat definitions) and their aggregation into the paper's Table 1 layout.

The sim side computes the inputs with privileged ground truth; this module only does arithmetic, so the
in-process evaluator and the distributed service produce identical numbers from identical trajectories.

Beside success and SPL, navigation diagnostics that tell which half of the task fails:
- reach: the path came within SUCCESS_DISTANCE_M (Euclidean) of the goal at some pose (start included);
  min_euclidean_to_goal is the closest approach.
- stop precision (per cell): episodes that stopped within SUCCESS_DISTANCE_M / episodes that stopped (NaN when
  none stopped); false-stop rate: episodes that stopped farther away / all episodes.
- goal AUC: the ROC AUC (Mann-Whitney, ties counted half) of the agent's per-step goal-match confidence against
  "the pose at which the step's observation was taken is within SUCCESS_DISTANCE_M of the goal", pooled over
  every step of a cell (of a curvature for its average row, of a job for `pooled_goal_auc`). Each episode keeps
  the per-step pairs as its goal trace, ``{"confidence": [c or None, ...], "within": [0/1, ...]}``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np

from services.nav_types import MAX_EPISODE_STEPS, SUCCESS_DISTANCE_M

CURVATURES = ("straight", "curved")
DIFFICULTIES = ("easy", "medium", "hard")
METRIC_NAMES = ("success", "spl", "soft_spl", "distance_to_goal", "num_steps", "collisions")
DIAGNOSTIC_NAMES = ("reach", "stop_precision", "false_stop_rate", "goal_auc")
# Per-episode CSV columns of the diagnostics (episode_diagnostics): reach and closest approach, then per-episode
# values whose aggregation gives the cell's figure (stop_precision 1/0/blank, false_stop_rate 1/0), the
# episode's own goal AUC (the cell's is pooled over steps, not a mean of these) and its steps with a confidence.
EPISODE_DIAGNOSTIC_COLUMNS = ("reach", "min_euclidean_to_goal", "stop_precision", "false_stop_rate", "goal_auc", "goal_steps")
CONFIDENCE_DECIMALS = 3  # goal traces keep confidences rounded to this (compact; the AUC is computed on them)
MAX_TRACE_STEPS = 100_000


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
    reach: float  # 1.0 when some pose of the path (start included) came within success_distance of the goal
    min_euclidean_to_goal: float  # closest approach of the path to the goal (m)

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
    min_euclidean_to_goal: float | None = None,
    max_steps: int = MAX_EPISODE_STEPS,
    success_distance: float = SUCCESS_DISTANCE_M,
) -> EpisodeMetrics:
    """NRNS success (within 1 m Euclidean, fewer than max_steps actions) and SPL; habitat soft-SPL; reach.

    A stop is not required for NRNS success beyond the step cap: an episode that ends at the cap fails.
    ``min_euclidean_to_goal``: the path's closest approach (default: the final distance, as for a path of one
    pose); reach counts it whatever the step cap.
    """
    closest = euclidean_to_goal if min_euclidean_to_goal is None else min_euclidean_to_goal
    for name, value in (
        ("length_shortest", length_shortest),
        ("path_length", path_length),
        ("euclidean_to_goal", euclidean_to_goal),
        ("geodesic_start_to_goal", geodesic_start_to_goal),
        ("min_euclidean_to_goal", closest),
    ):
        if not math.isfinite(value) or value < 0:
            raise ValueError(f"{name} must be a finite, non-negative distance, got {value!r}")
    if num_steps < 0 or collisions < 0:
        raise ValueError(f"num_steps and collisions must be >= 0, got {num_steps}, {collisions}")
    if closest > euclidean_to_goal + 1e-9:
        raise ValueError(f"min_euclidean_to_goal {closest!r} exceeds the final euclidean_to_goal {euclidean_to_goal!r}")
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
        reach=float(closest <= success_distance),
        min_euclidean_to_goal=float(closest),
    )


# ---------------------------------------------------------------------------------------------- goal confidence
def roc_auc(scores: Sequence[float] | np.ndarray, labels: Sequence[bool] | np.ndarray) -> float:
    """ROC AUC of `scores` for the positive `labels`: the Mann-Whitney U statistic over n_pos * n_neg.

    Rank based with average ranks, so a tie between a positive and a negative counts one half (as
    sklearn.metrics.roc_auc_score). NaN when either class is empty.
    """
    s = np.asarray(scores, dtype=np.float64).ravel()
    y = np.asarray(labels, dtype=bool).ravel()
    if s.shape != y.shape:
        raise ValueError(f"{s.size} scores but {y.size} labels")
    if not np.all(np.isfinite(s)):
        raise ValueError("scores must be finite")
    n_pos = int(y.sum())
    n_neg = int(y.size) - n_pos
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    # the average 1-based rank of each positive: its group of equal scores spans ranks left+1 .. right
    ordered = np.sort(s)
    positives = s[y]
    left = np.searchsorted(ordered, positives, side="left")
    right = np.searchsorted(ordered, positives, side="right")
    rank_sum = float((left + 1 + right).sum()) / 2.0
    return (rank_sum - n_pos * (n_pos + 1) / 2.0) / (n_pos * n_neg)


def goal_trace(
    confidences: Sequence[float | None], distances: Sequence[float], success_distance: float = SUCCESS_DISTANCE_M
) -> dict[str, list[Any]] | None:
    """An episode's per-step goal trace: the confidence after each step (rounded to CONFIDENCE_DECIMALS; None
    where the agent gave none) and whether the pose at which that step's observation was taken was within
    `success_distance` of the goal (1/0). None when the agent gave no confidence at any step (oracle, random)."""
    if len(confidences) != len(distances):
        raise ValueError(f"{len(confidences)} confidences but {len(distances)} distances")
    conf = [None if c is None or isinstance(c, bool) or not math.isfinite(float(c)) else round(float(c), CONFIDENCE_DECIMALS)
            for c in confidences]  # what the agent worker sends for the same values (agent_worker.serve.worker)
    if all(c is None for c in conf):
        return None
    return {"confidence": conf, "within": [int(d <= success_distance) for d in distances]}


def validate_goal_trace(trace: Any) -> dict[str, list[Any]] | None:
    """A reported goal trace as stored (None stays None); ValueError names the part at fault."""
    if trace is None:
        return None
    if not isinstance(trace, Mapping) or set(trace) != {"confidence", "within"}:
        raise ValueError("goal_trace: must be null or an object with exactly 'confidence' and 'within'")
    conf, within = trace["confidence"], trace["within"]
    if not isinstance(conf, (list, tuple)) or not isinstance(within, (list, tuple)):
        raise ValueError("goal_trace.confidence and goal_trace.within: must be lists")
    if len(conf) != len(within):
        raise ValueError(f"goal_trace: {len(conf)} confidences but {len(within)} within flags")
    if len(conf) > MAX_TRACE_STEPS:
        raise ValueError(f"goal_trace: {len(conf)} steps, more than {MAX_TRACE_STEPS}")
    out_conf: list[float | None] = []
    for k, c in enumerate(conf):
        if c is not None and (isinstance(c, bool) or not isinstance(c, (int, float)) or not math.isfinite(c)):
            raise ValueError(f"goal_trace.confidence[{k}]: must be a finite number or null, got {c!r}")
        out_conf.append(None if c is None else float(c))
    out_within: list[int] = []
    for k, w in enumerate(within):
        if w not in (0, 1) or isinstance(w, float):
            raise ValueError(f"goal_trace.within[{k}]: must be 0 or 1, got {w!r}")
        out_within.append(int(w))
    return {"confidence": out_conf, "within": out_within}


_Points = tuple[np.ndarray, np.ndarray]


def _row_points(row: Mapping[str, object]) -> _Points | None:
    """(confidences, within labels) of the steps of one row's goal trace that have a confidence; None: no trace."""
    trace = row.get("goal_trace")
    if not isinstance(trace, Mapping):
        return None
    conf, within = trace["confidence"], trace["within"]
    n = min(len(conf), len(within))
    c = np.array(conf[:n], dtype=np.float64)  # None (no confidence at that step) reads as NaN
    keep = ~np.isnan(c)
    return c[keep], np.asarray(within[:n], dtype=bool)[keep]


def _pool(points: Iterable[_Points | None]) -> _Points:
    present = [p for p in points if p is not None]
    if not present:
        return np.zeros(0, dtype=np.float64), np.zeros(0, dtype=bool)
    return np.concatenate([p[0] for p in present]), np.concatenate([p[1] for p in present])


def trace_points(rows: Iterable[Mapping[str, object]]) -> tuple[np.ndarray, np.ndarray]:
    """(confidences, within labels) of every step with a confidence, pooled over the rows' goal traces."""
    return _pool(_row_points(row) for row in rows)


def _pooled_auc(points: Iterable[_Points | None]) -> tuple[float, int]:
    scores, labels = _pool(points)
    return roc_auc(scores, labels), int(scores.size)


def pooled_goal_auc(rows: Iterable[Mapping[str, object]]) -> tuple[float, int]:
    """The goal AUC pooled over every step of the rows (a whole job), and the number of steps it pools."""
    scores, labels = trace_points(rows)
    return roc_auc(scores, labels), int(scores.size)


def _opt(value: object) -> float | None:
    """A stored figure as a float, None when unknown (an old row without it, NULL, NaN)."""
    if value is None or isinstance(value, str):
        return None
    v = float(value)  # type: ignore[arg-type]
    return None if math.isnan(v) else v


def episode_diagnostics(row: Mapping[str, object], success_distance: float = SUCCESS_DISTANCE_M) -> dict[str, float | int | None]:
    """The EPISODE_DIAGNOSTIC_COLUMNS of one result row (None where undefined: a CSV blank)."""
    auc, steps = pooled_goal_auc([row])
    return {**_stop_figures(row, success_distance), "goal_auc": None if math.isnan(auc) else auc, "goal_steps": steps}


def _stop_figures(row: Mapping[str, object], success_distance: float) -> dict[str, float | None]:
    """An episode's reach, closest approach, stop precision and false stop (None where undefined)."""
    stopped, final = row.get("stopped"), _opt(row.get("euclidean_to_goal"))
    known = isinstance(stopped, (bool, np.bool_)) and final is not None
    return {
        "reach": _opt(row.get("reach")),
        "min_euclidean_to_goal": _opt(row.get("min_euclidean_to_goal")),
        "stop_precision": float(final <= success_distance) if known and stopped else None,  # type: ignore[operator]
        "false_stop_rate": float(bool(stopped) and final > success_distance) if known else None,  # type: ignore[operator]
    }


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
    # navigation diagnostics (NaN where undefined or unknown; defaults keep summaries built from old results valid)
    reach: float = math.nan  # percent of episodes whose path came within 1 m of the goal
    min_euclidean_to_goal: float = math.nan  # mean closest approach (m)
    stop_precision: float = math.nan  # percent of the stopped episodes that stopped within 1 m; NaN: none stopped
    false_stop_rate: float = math.nan  # percent of episodes that stopped farther than 1 m
    goal_auc: float = math.nan  # goal-confidence ROC AUC pooled over the steps; NaN: no confidence or one class
    stops: int = 0  # episodes that stopped
    goal_steps: int = 0  # steps with a goal confidence (what goal_auc pools)


def _mean(values: Sequence[float]) -> float:
    return sum(values) / len(values) if values else float("nan")


Z_95 = 1.959963984540054  # the standard normal's 97.5 % quantile: two-sided 95 % intervals


def wilson_interval(successes: float, n: int, z: float = Z_95) -> tuple[float, float]:
    """The Wilson score interval of a success rate (successes of n trials), in [0, 1]; (nan, nan) for n = 0. Unlike
    the normal approximation it stays inside [0, 1] and is not empty at 0 % or 100 %."""
    if n <= 0:
        return math.nan, math.nan
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    # at 0 % and 100 % the bound is the rate itself, exactly (the formula's rounding would put it a hair inside)
    return (0.0 if successes <= 0 else max(0.0, centre - half)), (1.0 if successes >= n else min(1.0, centre + half))


def mean_interval(values: Sequence[float], z: float = Z_95, low: float = 0.0, high: float = 1.0) -> tuple[float, float, float]:
    """The mean of `values` and its normal-approximation interval (sample standard deviation), clipped to
    [low, high]; (nan, nan, nan) for no values, the mean alone (an empty width) for one."""
    n = len(values)
    if n == 0:
        return math.nan, math.nan, math.nan
    mean = sum(values) / n
    sd = math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1)) if n > 1 else 0.0
    half = z * sd / math.sqrt(n)
    return mean, max(low, mean - half), min(high, mean + half)


def _known_mean(values: Iterable[float | None]) -> float:
    """Mean of the known (non-None, non-NaN) values; NaN when there are none."""
    return _mean([v for v in values if v is not None and not math.isnan(v)])


def _diagnostics(members: Sequence[Mapping[str, object]], success_distance: float,
                 points: Sequence[_Points | None]) -> dict[str, float | int]:
    """A cell's diagnostics from its episode rows (and their goal-trace points); rows without a figure (old
    results) are left out of it."""
    per = [_stop_figures(m, success_distance) for m in members]  # the pooled AUC below, not each episode's
    stops = [p["stop_precision"] for p in per if p["stop_precision"] is not None]
    auc, steps = _pooled_auc(points)
    return {
        "reach": 100.0 * _known_mean([p["reach"] for p in per]),
        "min_euclidean_to_goal": _known_mean([p["min_euclidean_to_goal"] for p in per]),
        "stop_precision": 100.0 * _known_mean(stops),
        "false_stop_rate": 100.0 * _known_mean([p["false_stop_rate"] for p in per]),
        "goal_auc": auc,
        "stops": len(stops),
        "goal_steps": steps,
    }


def summarize(
    rows: Iterable[Mapping[str, object]],
    success_distance: float = SUCCESS_DISTANCE_M,
) -> list[CellSummary]:
    """Aggregate per-episode rows (each with curvature, difficulty and the metric names) into Table 1.

    Returns one summary per (curvature, difficulty) cell that has episodes, plus an "average" row per
    curvature: the mean of its difficulty cells' figures (as the paper averages easy/medium/hard), not
    the episode-weighted mean; for the diagnostics, the mean of the cells where the figure is defined, except
    goal_auc, which pools every step of the curvature. Rows may carry the diagnostics' inputs (reach,
    min_euclidean_to_goal, stopped, euclidean_to_goal, goal_trace); rows without them count for no diagnostic.
    """
    cells: dict[tuple[str, str], list[Mapping[str, object]]] = {}
    points: dict[tuple[str, str], list[_Points | None]] = {}  # each trace read once, pooled per cell and curvature
    for row in rows:
        curvature, difficulty = str(row["curvature"]), str(row["difficulty"])
        if curvature not in CURVATURES:
            raise ValueError(f"curvature must be one of {CURVATURES}, got {curvature!r}")
        if difficulty not in DIFFICULTIES:
            raise ValueError(f"difficulty must be one of {DIFFICULTIES}, got {difficulty!r}")
        cells.setdefault((curvature, difficulty), []).append(row)
        points.setdefault((curvature, difficulty), []).append(_row_points(row))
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
                    **_diagnostics(members, success_distance, points[(curvature, difficulty)]),  # type: ignore[arg-type]
                )
            )
        if not per_difficulty:
            continue
        auc, steps = _pooled_auc(p for d in DIFFICULTIES for p in points.get((curvature, d), []))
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
                reach=_known_mean([c.reach for c in per_difficulty]),
                min_euclidean_to_goal=_known_mean([c.min_euclidean_to_goal for c in per_difficulty]),
                stop_precision=_known_mean([c.stop_precision for c in per_difficulty]),
                false_stop_rate=_known_mean([c.false_stop_rate for c in per_difficulty]),
                goal_auc=auc,
                stops=sum(c.stops for c in per_difficulty),
                goal_steps=steps,
            )
        )
    return out


def cells_from_json(table: Iterable[Mapping[str, Any]]) -> list[CellSummary]:
    """CellSummary objects from the api's Table 1 JSON (null figures read as NaN, absent ones as the defaults)."""
    names = {f.name for f in fields(CellSummary)}
    out = []
    for c in table:
        values: dict[str, Any] = {}
        for name, value in c.items():
            if name not in names:
                continue
            if name in ("curvature", "difficulty"):
                values[name] = str(value)
            elif name in ("episodes", "stops", "goal_steps"):
                values[name] = int(value or 0)
            else:
                values[name] = math.nan if value is None else float(value)
        out.append(CellSummary(**values))
    return out


def _fig(value: float, spec: str) -> str:
    return f"{'-':>7}" if math.isnan(value) else format(value, spec)


def format_table(summary: Sequence[CellSummary], title: str = "", goal_auc: float | None = None) -> str:
    """The paper's Table 1 layout as text: one row per curvature, Succ/SPL per difficulty and average.

    Below it, on the same grid, the diagnostics: per curvature a line of Reach / StopPr and a line of FStop / AUC
    ('-': undefined), and a legend. ``goal_auc``: the job's pooled AUC (pooled_goal_auc), printed when given.
    """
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
    diag = [f"{'':10}" + "".join(f"| {'Reach':>7} {'StopPr':>7}  " for _ in cols),
            f"{'':10}" + "".join(f"| {'FStop':>7} {'AUC':>7}  " for _ in cols)]
    lines += ["-" * len(head2), *diag, "-" * len(head2)]
    for curvature in CURVATURES:
        if not any(k[0] == curvature for k in by_key):
            continue
        first, second = [], []
        for c in cols:
            s = by_key.get((curvature, c))
            if s is None:
                first.append(f"| {'-':>7} {'-':>7}  ")
                second.append(f"| {'-':>7} {'-':>7}  ")
            else:
                first.append(f"| {_fig(s.reach, '7.1f')} {_fig(s.stop_precision, '7.1f')}  ")
                second.append(f"| {_fig(s.false_stop_rate, '7.1f')} {_fig(s.goal_auc, '7.3f')}  ")
        lines.append(f"{curvature.capitalize():10}" + "".join(first))
        lines.append(f"{'':10}" + "".join(second))
    lines.append("Reach: path within 1 m of the goal (% of episodes); StopPr: stops within 1 m (% of stops);")
    lines.append("FStop: stops beyond 1 m (% of episodes); AUC: goal-confidence ROC AUC over the steps; -: undefined")
    if goal_auc is not None:
        steps = sum(c.goal_steps for c in summary if c.difficulty != "average")
        why = " (the agent gives no goal confidence)" if steps == 0 else " (one class only)" if math.isnan(goal_auc) else ""
        lines.append(f"goal-confidence AUC over all {steps} steps: {'-' if math.isnan(goal_auc) else f'{goal_auc:.3f}'}{why}")
    return "\n".join(lines)

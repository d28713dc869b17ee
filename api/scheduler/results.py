"""Reported results as the scheduler checks and stores them, and stored results as the flat rows readers get.

RESULT_FIELDS (services.results_csv.METRIC_COLUMNS, EpisodeMetrics' fields) are the results table's metric columns,
the metrics a sim worker reports and the metric columns of the results CSV: one list for all three.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from services.db.models import INTERVENTION_KINDS, EpisodeTask, Result
from services.results_csv import METRIC_COLUMNS

RESULT_FIELDS = METRIC_COLUMNS
_INT_FIELDS = {"num_steps", "collisions"}
_NULLABLE_FIELDS = {"distance_to_goal", "euclidean_to_goal"}  # may be infinite (goal unreachable): NULL
# diagnostics that sim workers older than them do not report: absent reads as NULL (unknown), never as a rejection
_OPTIONAL_FIELDS = {"reach", "min_euclidean_to_goal"}
_UNIT_FIELDS = ("success", "spl", "soft_spl", "reach")  # in [0, 1]


def finite_or_none(value: float) -> float | None:
    """JSON and the database have no inf or NaN: an unreachable goal's distance reads null."""
    return value if math.isfinite(value) else None


def parse_simulated_interventions(items: Sequence[Mapping[str, Any]]) -> list[tuple[int, str]]:
    """(node_id, kind) of each reported simulated-human intervention; ValueError names the one at fault."""
    out = []
    for k, item in enumerate(items):
        if not isinstance(item, Mapping):
            raise ValueError(f"interventions[{k}]: must be an object with node_id and kind, got {item!r}")
        node, kind = item.get("node_id"), item.get("kind")
        if isinstance(node, bool) or not isinstance(node, int) or node < 0:
            raise ValueError(f"interventions[{k}].node_id: must be a non-negative integer, got {node!r}")
        if kind not in INTERVENTION_KINDS:
            raise ValueError(f"interventions[{k}].kind: must be one of {list(INTERVENTION_KINDS)}, got {kind!r}")
        out.append((node, str(kind)))
    return out


def parse_metrics(metrics: Mapping[str, Any]) -> dict[str, Any]:
    """Validate a reported metrics dict into column values; ValueError names the metric at fault."""
    if not isinstance(metrics, Mapping):
        raise ValueError(f"metrics must be an object with {list(RESULT_FIELDS)}")
    out: dict[str, Any] = {}
    for name in RESULT_FIELDS:
        if name not in metrics or (name in _OPTIONAL_FIELDS and metrics[name] is None):
            if name in _OPTIONAL_FIELDS:
                out[name] = None
                continue
            raise ValueError(f"metrics.{name}: missing")
        value = metrics[name]
        if name == "stopped":
            if not isinstance(value, bool):
                raise ValueError(f"metrics.stopped: must be a boolean, got {value!r}")
            out[name] = value
            continue
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"metrics.{name}: must be a number, got {value!r}")
        if name in _INT_FIELDS:
            if value != int(value) or value < 0:
                raise ValueError(f"metrics.{name}: must be a non-negative integer, got {value!r}")
            out[name] = int(value)
        elif name in _NULLABLE_FIELDS:
            if math.isnan(value) or value < 0:
                raise ValueError(f"metrics.{name}: must be a non-negative distance or infinity, got {value!r}")
            out[name] = finite_or_none(float(value))
        else:
            if not math.isfinite(value) or value < 0:
                raise ValueError(f"metrics.{name}: must be a finite non-negative number, got {value!r}")
            out[name] = float(value)
    for name in _UNIT_FIELDS:
        if out[name] is not None and out[name] > 1.0:
            raise ValueError(f"metrics.{name}: must be in [0, 1], got {out[name]!r}")
    return out


# what result_row reads: every column but the trajectory and the landmark nodes, which no row carries
ROW_COLUMNS = tuple(c for c in Result.__table__.c if c.name not in ("trajectory", "landmarks"))


def result_rows_of(s: Session, job_id: int, where: Sequence[Any] = ()) -> list[dict[str, Any]]:
    """The rows (result_row) of a job's stored results matching `where`, in episode order. Selected as plain rows,
    no ORM object per result: every poll of a job page that is not answered from memory reads them all."""
    query = (select(*ROW_COLUMNS).join(EpisodeTask, EpisodeTask.id == Result.task_id)
             .where(Result.job_id == job_id, *where).order_by(EpisodeTask.position))
    return [result_row(r) for r in s.execute(query)]


def result_row(result: Any) -> dict[str, Any]:
    """A stored result (a Result, or a row of ROW_COLUMNS) as one flat row (Table 1 inputs and CSV columns); NULL
    distances read back as inf."""
    row: dict[str, Any] = {
        "job_id": result.job_id,
        "episode_key": result.episode_key,
        "scene_id": result.scene_id,
        "curvature": result.curvature,
        "difficulty": result.difficulty,
    }
    for name in RESULT_FIELDS:
        value = getattr(result, name)
        row[name] = math.inf if value is None and name in _NULLABLE_FIELDS else value
    row["goal_trace"] = result.goal_trace
    row["sim_worker"] = result.sim_worker
    row["agent_worker"] = result.agent_worker
    return row

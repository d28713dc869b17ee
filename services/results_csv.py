"""The one schema of per-episode results CSVs: `feudalnav eval`'s results.csv and the api's /jobs/{id}/results.csv.

A row names its episode both ways (`episode_key` = "scene_id/episode_id", what the api keys results by, and the
episode file's `episode_id`), then every EpisodeMetrics field, the per-episode diagnostics
(services.metrics.episode_diagnostics) and the workers that ran it (blank in process). Infinite distances (goal
unreachable) read "inf", booleans "True"/"False", undefined diagnostics blank.
"""

from __future__ import annotations

import csv
from collections.abc import Iterable, Mapping
from dataclasses import fields
from typing import Any, TextIO

from services.metrics import EPISODE_DIAGNOSTIC_COLUMNS, EpisodeMetrics, episode_diagnostics

# the metric columns of a result: what a sim worker reports, what the results table stores, in this order
METRIC_COLUMNS: tuple[str, ...] = tuple(f.name for f in fields(EpisodeMetrics))
RESULTS_CSV_COLUMNS: tuple[str, ...] = (
    "episode_key", "scene_id", "episode_id", "curvature", "difficulty", *METRIC_COLUMNS,
    *(c for c in EPISODE_DIAGNOSTIC_COLUMNS if c not in METRIC_COLUMNS), "sim_worker", "agent_worker",
)


def csv_row(row: Mapping[str, Any]) -> dict[str, Any]:
    """One result row (scene_id and episode_key or episode_id, the metrics, the goal trace) as its CSV record."""
    scene = str(row["scene_id"])
    key = row.get("episode_key") or f"{scene}/{row['episode_id']}"
    episode_id = row.get("episode_id") or str(key)[len(scene) + 1:]  # the key is "scene_id/episode_id"
    return {**row, "episode_key": key, "episode_id": episode_id, **episode_diagnostics(row)}


def write_results_csv(fh: TextIO, rows: Iterable[Mapping[str, Any]]) -> None:
    """The header and one line per row; columns a row lacks are blank, its other keys are left out."""
    writer = csv.DictWriter(fh, fieldnames=RESULTS_CSV_COLUMNS, extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    writer.writerows(csv_row(row) for row in rows)

"""The leaderboard: per split and subset, one row per agent, variant and checkpoint (its path, and the digest of the
default weights its agent workers announced), from its latest finished job.

A row is a job that finished with every episode done (state done). Jobs are grouped by the set of episodes they
ran (a digest of their episode keys), and each group is a table of its own: a job cut by filters, `max_episodes`
or `failures_of` runs another set than the whole subset, and its figures are never ranked beside those of the whole.
Within a table the latest job of each (agent, variant, checkpoint) stands; rows are sorted by success, then SPL.

Each row has the Table 1 averages (the mean of the three difficulty cells, per curvature, in %), success and SPL
over all its episodes (episode means, in %) with 95 % intervals over the episodes (Wilson for success, the normal
approximation for SPL), the episodes run, when it finished, and its job. The checkpoint is the job's own field (a
path on the agent workers; null: the agent's default weights, told apart by their digest, Job.checkpoint_digest).
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime
from typing import Any

from sqlalchemy import select

from api.scheduler import Scheduler, result_rows_of
from services.db.models import EpisodeTask, Job
from services.metrics import CURVATURES, mean_interval, summarize, wilson_interval
from services.states import JobState


@dataclass(frozen=True)
class LeaderboardRow:
    agent: str
    variant: dict[str, Any]
    checkpoint: str | None
    checkpoint_digest: str | None
    job_id: int
    owner: str | None  # who submitted the job
    finished_at: datetime | None
    episodes: int
    success: float  # % over the episodes
    success_ci: tuple[float, float]
    spl: float
    spl_ci: tuple[float, float]
    averages: dict[str, dict[str, float]]  # curvature -> {"success", "spl"}: Table 1's Average column, in %


@dataclass(frozen=True)
class LeaderboardTable:
    episode_set: str  # digest of the sorted episode keys
    episodes: int
    rows: list[LeaderboardRow]


def episode_set_digest(keys: Sequence[str]) -> str:
    return hashlib.sha256("\n".join(sorted(keys)).encode()).hexdigest()[:16]


def _row(job: Job, rows: list[dict[str, Any]]) -> LeaderboardRow:
    success = [float(r["success"]) for r in rows]
    spl = [float(r["spl"]) for r in rows]
    s_lo, s_hi = wilson_interval(sum(success), len(success))
    spl_mean, p_lo, p_hi = mean_interval(spl)
    averages = {c.curvature: {"success": c.success, "spl": c.spl} for c in summarize(rows) if c.difficulty == "average"}
    return LeaderboardRow(
        agent=job.agent, variant=dict(job.variant or {}), checkpoint=job.checkpoint, checkpoint_digest=job.checkpoint_digest,
        job_id=job.id, owner=job.owner, finished_at=job.finished_at,
        episodes=len(rows), success=100.0 * sum(success) / len(success), success_ci=(100.0 * s_lo, 100.0 * s_hi),
        spl=100.0 * spl_mean, spl_ci=(100.0 * p_lo, 100.0 * p_hi),
        averages={c: averages[c] for c in CURVATURES if c in averages},
    )


def leaderboard(scheduler: Scheduler, split: str, subset: str | None) -> list[LeaderboardTable]:
    """The tables of `split` / `subset` (None: jobs of the whole split), the largest episode set first."""
    with scheduler.sessions() as s:
        jobs = list(s.scalars(
            select(Job).where(Job.split == split, Job.state == JobState.DONE,
                              Job.subset.is_(None) if subset is None else Job.subset == subset)
            .order_by(Job.finished_at.desc(), Job.id.desc())
        ))
        groups: dict[str, dict[tuple[str, str, str | None, str | None], tuple[Job, int]]] = {}
        for job in jobs:
            keys = list(s.scalars(select(EpisodeTask.episode_key).where(EpisodeTask.job_id == job.id)))
            entry = (job.agent, json.dumps(job.variant or {}, sort_keys=True), job.checkpoint, job.checkpoint_digest)
            groups.setdefault(episode_set_digest(keys), {}).setdefault(entry, (job, len(keys)))  # newest first: the latest stays
        tables = []
        for digest, entries in groups.items():
            rows = [_row(job, result_rows_of(s, job.id)) for job, _ in entries.values()]
            rows.sort(key=lambda r: (-r.success, -(r.spl if not math.isnan(r.spl) else -1.0), r.agent, r.job_id))
            tables.append(LeaderboardTable(digest, next(iter(entries.values()))[1], rows))
    return sorted(tables, key=lambda t: (-t.episodes, t.episode_set))

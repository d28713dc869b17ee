"""The dashboard's reads: a few set-based queries per page, whatever the number of jobs or episodes.

The REST api's scheduler methods answer one job at a time (a job's status is two queries; its result rows carry
the trajectories), which is right for REST but makes a page of many jobs N+1 queries and a job page of 600
episodes megabytes of JSON it does not show. These functions read the scheduler's database through its session
factory, read-only, outside its lock (each is one short read transaction):

- `job_overviews`: the jobs page, 3 queries: the jobs, their task counts per state, their result means;
- `metric_rows`: a job's result rows as `result_rows` gives them (`result_rows_of`, 2 queries);
- `episode_page`: a job's episodes with failed ones first, then the unsuccessful, then the rest (2 queries).
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime
from typing import Any

from sqlalchemy import case, func, select
from sqlalchemy.orm import defer

from api.scheduler import EpisodePage, Scheduler, UnknownJob, eta_seconds, result_rows_of
from services.db.models import JOB_TERMINAL, TASK_STATES, TASK_TERMINAL, EpisodeTask, Job, Result
from services.states import JOB_ACTIVE, JobState, TaskState


@dataclass(frozen=True)
class JobOverview:
    id: int
    state: str
    agent: str
    variant: dict[str, Any]
    checkpoint: str | None
    split: str
    subset: str | None
    filters: dict[str, Any]
    hf_mode: str
    seed: int
    created_at: datetime
    total: int
    counts: dict[str, int]
    finished: int  # episodes in a terminal state
    progress: float
    eta_s: float | None
    results: int  # stored results
    success: float | None  # percent over the stored results (episode mean), None without results
    spl: float | None
    waiting_for: str | None = None  # why its queued episodes get no lease (no live worker serves its agent)
    owner: str | None = None  # the user who submitted it

    @property
    def running(self) -> bool:
        return self.state not in JOB_TERMINAL


def job_overviews(scheduler: Scheduler, limit: int = 200, offset: int = 0) -> list[JobOverview]:
    """The newest jobs with progress and overall success/SPL, in three queries."""
    with scheduler.sessions() as s:
        jobs = list(s.scalars(select(Job).order_by(Job.id.desc()).limit(limit).offset(offset)))
        if not jobs:
            return []
        ids = [j.id for j in jobs]
        counts: dict[int, dict[str, int]] = {i: dict.fromkeys(TASK_STATES, 0) for i in ids}
        for job_id, state, n in s.execute(select(EpisodeTask.job_id, EpisodeTask.state, func.count())
                                          .where(EpisodeTask.job_id.in_(ids)).group_by(EpisodeTask.job_id, EpisodeTask.state)):
            counts[job_id][state] = int(n)
        means = {job_id: (int(n), succ, spl) for job_id, n, succ, spl in s.execute(
            select(Result.job_id, func.count(), func.avg(Result.success), func.avg(Result.spl))
            .where(Result.job_id.in_(ids)).group_by(Result.job_id))}
    now = scheduler.now()
    waiting = {(j.agent, j.checkpoint_digest): scheduler.waiting_for(j.agent, j.checkpoint_digest) for j in jobs if j.state in JOB_ACTIVE}
    out = []
    for j in jobs:
        c = counts[j.id]
        finished = sum(c[state] for state in TASK_TERMINAL)
        n, succ, spl = means.get(j.id, (0, None, None))
        out.append(JobOverview(
            id=j.id, state=j.state, agent=j.agent, variant=dict(j.variant or {}), checkpoint=j.checkpoint, split=j.split,
            subset=j.subset, filters=dict(j.filters or {}), hf_mode=j.hf_mode, seed=j.seed, created_at=j.created_at,
            total=j.total_episodes, counts=c, finished=finished,
            progress=finished / j.total_episodes if j.total_episodes else 1.0,
            eta_s=eta_seconds(j.state, j.started_at, now, finished, c[TaskState.QUEUED] + c[TaskState.LEASED]),
            results=n, success=None if succ is None else 100.0 * float(succ), spl=None if spl is None else 100.0 * float(spl),
            waiting_for=waiting.get((j.agent, j.checkpoint_digest)) if c[TaskState.QUEUED] else None, owner=j.owner))
    return out


@dataclass(frozen=True)
class BoardChoice:
    split: str
    subset: str | None


def leaderboard_choices(scheduler: Scheduler) -> list[BoardChoice]:
    """The (split, subset) pairs some job finished on: the leaderboards there are."""
    with scheduler.sessions() as s:
        pairs = s.execute(select(Job.split, Job.subset).where(Job.state == JobState.DONE).distinct()).all()
    return [BoardChoice(split, subset) for split, subset in sorted(pairs, key=lambda p: (p[0], p[1] or ""))]


def metric_rows(scheduler: Scheduler, job_id: int) -> list[dict[str, Any]]:
    """`Scheduler.result_rows(job_id)` (episode order, the same row keys), outside the scheduler's lock; like it,
    without the trajectories and the landmark nodes, which no aggregate reads."""
    with scheduler.sessions() as s:
        if s.get(Job, job_id) is None:
            raise UnknownJob(job_id)
        return result_rows_of(s, job_id)


def episode_page(scheduler: Scheduler, job_id: int, limit: int = 100, offset: int = 0) -> EpisodePage:
    """A job's episodes, failed first (with their last error), then those without success, then the rest."""
    order = case((EpisodeTask.state == TaskState.FAILED, 0), (Result.success < 1.0, 1), else_=2)
    with scheduler.sessions() as s:
        total = int(s.scalar(select(func.count()).select_from(EpisodeTask).where(EpisodeTask.job_id == job_id)) or 0)
        rows = s.execute(
            select(EpisodeTask, Result.success, Result.spl)
            .options(defer(EpisodeTask.record))  # the episode's full record: episode_info reads none of it
            .outerjoin(Result, Result.task_id == EpisodeTask.id)
            .where(EpisodeTask.job_id == job_id)
            .order_by(order, EpisodeTask.position)
            .limit(limit)
            .offset(offset)
        ).all()
        items = [Scheduler.episode_info(t, succ, spl) for t, succ, spl in rows]
    return EpisodePage(items, total, limit, offset)

"""Read queries: a job's episodes (paged), one episode in full, an episode's current lease, result rows."""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import defer

from api.scheduler.base import SchedulerBase
from api.scheduler.records import CurrentLease, EpisodeDetail, EpisodePage, FrameInfo, UnknownEpisode
from api.scheduler.results import RESULT_FIELDS, result_row, result_rows_of
from services.db.models import TASK_STATES, EpisodeFrame, EpisodeTask, Intervention, Job, Result
from services.states import HfMode, TaskState


class ReadsMixin(SchedulerBase):
    def list_episodes(self, job_id: int, state: str | None = None, limit: int = 50, offset: int = 0) -> EpisodePage:
        if state is not None and state not in TASK_STATES:
            raise ValueError(f"state: must be one of {list(TASK_STATES)}, got {state!r}")
        with self._lock, self._sessions() as s:
            self._job(s, job_id)
            where = [EpisodeTask.job_id == job_id] + ([EpisodeTask.state == state] if state else [])
            total = int(s.scalar(select(func.count()).select_from(EpisodeTask).where(*where)) or 0)
            rows = s.execute(
                select(EpisodeTask, Result.success, Result.spl)
                .options(defer(EpisodeTask.record))  # the episode's full record: _info reads none of it
                .outerjoin(Result, Result.task_id == EpisodeTask.id)
                .where(*where)
                .order_by(EpisodeTask.position)
                .limit(limit)
                .offset(offset)
            ).all()
            return EpisodePage([self.episode_info(t, succ, spl) for t, succ, spl in rows], total, limit, offset)

    def episode_detail(self, episode_id: int) -> EpisodeDetail:
        with self._lock, self._sessions() as s:
            task = s.get(EpisodeTask, episode_id)
            if task is None:
                raise UnknownEpisode(f"no episode {episode_id}")
            result = s.scalars(select(Result).where(Result.task_id == task.id)).first()
            metrics = None
            if result is not None:
                row = result_row(result)
                metrics = {name: row[name] for name in RESULT_FIELDS}
            return EpisodeDetail(
                info=self.episode_info(task, result.success if result else None, result.spl if result else None),
                record=dict(task.record),
                metrics=metrics,
                trajectory=list(result.trajectory) if result else None,
                result_lease_id=result.lease_id if result else None,
                goal_trace=result.goal_trace if result else None,
                landmarks=result.landmarks if result else None,
                frames=[FrameInfo(f.step, f.width, f.height, f.waypoint, f.jpeg) for f in s.scalars(
                    select(EpisodeFrame).where(EpisodeFrame.task_id == task.id).order_by(EpisodeFrame.position)
                ).all()] if result else [],
                keep_frames=int(s.scalar(select(Job.keep_frames).where(Job.id == task.job_id)) or 0),
                interventions=[self._note(r) for r in s.scalars(
                    select(Intervention)
                    .where(Intervention.job_id == task.job_id, Intervention.episode_key == task.episode_key)
                    .order_by(Intervention.id)
                ).all()],
            )

    def current_lease(self, episode_id: int | None = None, *, job_id: int | None = None, episode_key: str | None = None
                      ) -> CurrentLease:
        """An episode (by id, or by job and key): its current lease id (None unless it is running), its job's
        human-feedback mode, its job and key."""
        with self._lock, self._sessions() as s:
            if episode_id is not None:
                task = s.get(EpisodeTask, episode_id)
            else:
                task = s.scalars(select(EpisodeTask).where(EpisodeTask.job_id == job_id, EpisodeTask.episode_key == episode_key)).first()
            if task is None:
                raise UnknownEpisode(f"no episode {episode_id}" if episode_id is not None else f"job {job_id} has no episode {episode_key!r}")
            job = s.get(Job, task.job_id)
            return CurrentLease(task.lease_id if task.state == TaskState.LEASED else None, job.hf_mode if job is not None else HfMode.NONE,
                                task.job_id, task.episode_key)

    def result_rows(
        self,
        job_id: int,
        *,
        curvatures: Iterable[str] | None = None,
        difficulties: Iterable[str] | None = None,
        scenes: Iterable[str] | None = None,
    ) -> list[dict[str, Any]]:
        """Per-episode result rows of a job (in episode order), for summarize() and CSV."""
        with self._lock, self._sessions() as s:
            self._job(s, job_id)
            where = [column.in_(list(values)) for column, values in
                     ((Result.curvature, curvatures), (Result.difficulty, difficulties), (Result.scene_id, scenes)) if values]
            return result_rows_of(s, job_id, where)

"""The scheduler's core: its database sessions, its one lock and the in-memory lease set, and the internals that
every part of its life cycle shares (called with the lock held, inside a transaction)."""

from __future__ import annotations

import contextlib
import logging
import threading
from collections.abc import Callable, Iterator
from datetime import datetime
from typing import Any

from sqlalchemy import Engine, func, select
from sqlalchemy.orm import Session, sessionmaker

from api.scheduler.records import (
    EpisodeInfo,
    InterventionListener,
    InterventionNote,
    SchedulerSettings,
    UnknownJob,
)
from services.db.models import TASK_STATES, EpisodeTask, Intervention, Job, Worker, utcnow
from services.states import JobState, TaskState

log = logging.getLogger("api.scheduler")


class SchedulerBase:
    """State and shared internals; the public methods come from the mixins that api.scheduler.Scheduler joins."""

    def __init__(
        self,
        sessions: sessionmaker[Session],
        settings: SchedulerSettings,
        *,
        clock: Callable[[], datetime] = utcnow,
    ) -> None:
        self._sessions = sessions
        self._settings = settings
        self._clock = clock
        self._lock = threading.RLock()
        self._listeners: list[InterventionListener] = []
        self._active: dict[str, int] = {}  # current lease id -> task id, so that is_cancelled needs no query
        self._offers: dict[str, dict[str, Any]] = {}  # agent worker id -> the agents it announced (api.scheduler.catalog)
        self._load_memory()

    def _load_memory(self) -> None:
        with self._sessions() as s:
            self._active = dict(
                s.execute(select(EpisodeTask.lease_id, EpisodeTask.id).where(EpisodeTask.state == TaskState.LEASED)).all()  # type: ignore[arg-type]
            )
            self._serve_seq = int(s.scalar(select(func.max(Job.last_served_seq))) or 0)

    @contextlib.contextmanager
    def _tx(self) -> Iterator[Session]:
        """One locked transaction; if it does not commit, the in-memory lease set is reloaded from the database."""
        with self._lock:
            try:
                with self._sessions.begin() as s:
                    yield s
            except BaseException:
                with contextlib.suppress(Exception):  # the original error is the one to report
                    self._load_memory()
                raise

    @property
    def sessions(self) -> sessionmaker[Session]:
        """Its session factory (the api places the writes made through it in jobs: api/read_cache.py)."""
        return self._sessions

    @property
    def engine(self) -> Engine:
        """The engine its sessions are bound to (the api watches it for writes: api/read_cache.py)."""
        return self._sessions.kw["bind"]  # type: ignore[no-any-return]

    def now(self) -> datetime:
        """Its clock (the dashboard's ETAs agree with GET /jobs/{id} through it)."""
        return self._clock()

    def ping(self) -> None:
        """Raise if the database cannot be reached."""
        with self._sessions() as s:
            s.execute(select(1))

    # ---- internals (called with the lock held, inside a transaction) ------------------------------------

    @staticmethod
    def _job(s: Session, job_id: int) -> Job:
        job = s.get(Job, job_id)
        if job is None:
            raise UnknownJob(job_id)
        return job

    def _current_task(self, s: Session, lease_id: str) -> EpisodeTask | None:
        task_id = self._active.get(lease_id)
        if task_id is None:
            return None
        task = s.get(EpisodeTask, task_id)
        if task is None or task.state != TaskState.LEASED or task.lease_id != lease_id:
            self._active.pop(lease_id, None)
            return None
        return task

    def _clear_lease(self, task: EpisodeTask) -> None:
        if task.lease_id is not None:
            self._active.pop(task.lease_id, None)
        task.lease_id = None
        task.lease_expires_at = None

    def _release(self, task: EpisodeTask, reason: str) -> None:
        """End the task's lease: back to the queue, or failed once max_attempts leases were granted."""
        self._clear_lease(task)
        task.last_error = reason
        if task.attempts >= self._settings.max_attempts:
            task.state = TaskState.FAILED
            task.finished_at = self._clock()
            log.warning("job %d %s failed after %d attempts: %s", task.job_id, task.episode_key, task.attempts, reason)
        else:
            task.state = TaskState.QUEUED
            log.info("job %d %s re-queued (attempt %d): %s", task.job_id, task.episode_key, task.attempts, reason)

    def _counts(self, s: Session, job_id: int) -> dict[str, int]:
        s.flush()
        counts = {state: 0 for state in TASK_STATES}
        counts.update(
            s.execute(
                select(EpisodeTask.state, func.count()).where(EpisodeTask.job_id == job_id).group_by(EpisodeTask.state)
            ).all()
        )
        return counts

    def _refresh_job(self, s: Session, job_id: int) -> None:
        job = self._job(s, job_id)
        if job.state == JobState.CANCELLED:
            return
        counts = self._counts(s, job_id)
        if counts[TaskState.QUEUED] or counts[TaskState.LEASED]:
            return
        state = JobState.FAILED if counts[TaskState.FAILED] else JobState.DONE
        if job.state != state:
            job.state = state
            job.finished_at = self._clock()
            log.info("job %d %s: %s", job_id, state, counts)

    @staticmethod
    def episode_info(task: EpisodeTask, success: float | None, spl: float | None) -> EpisodeInfo:
        """An episode task and its result's success / SPL as the record REST and the dashboard show."""
        return EpisodeInfo(
            id=task.id,
            job_id=task.job_id,
            episode_key=task.episode_key,
            scene_id=task.scene_id,
            curvature=task.curvature,
            difficulty=task.difficulty,
            state=task.state,
            attempts=task.attempts,
            last_error=task.last_error,
            sim_worker=task.sim_worker,
            agent_worker=task.agent_worker,
            lease_expires_at=task.lease_expires_at,
            finished_at=task.finished_at,
            success=success,
            spl=spl,
        )

    @staticmethod
    def _note(row: Intervention) -> InterventionNote:
        return InterventionNote(row.id, row.job_id, row.episode_key, row.node_id, row.kind, row.source, row.created_at, row.delivered)

    @staticmethod
    def _touch_worker(s: Session, worker_id: str, kind: str, host: str | None, now: datetime) -> None:
        worker = s.get(Worker, worker_id)
        if worker is None:
            s.add(Worker(id=worker_id, kind=kind, host=host, first_seen=now, last_seen=now, alive=True))
        else:
            worker.kind = kind
            worker.host = host or worker.host
            worker.last_seen = now
            worker.alive = True

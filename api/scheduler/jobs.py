"""Job life cycle: a submitted job becomes one queued task per selected episode; cancel, status, listing."""

from __future__ import annotations

import logging

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from api.episode_selection import EpisodeSelection, SelectionError, select_episodes
from api.scheduler.base import SchedulerBase
from api.audit import record
from api.scheduler.records import JobSpec, JobStatus, QueueLimit, eta_seconds
from services.messages import MAX_KEEP_FRAMES
from services.partner_options import check_partner, partner_mode_problem
from services.db.models import HF_MODES, JOB_TERMINAL, TASK_TERMINAL, EpisodeTask, Job, Result
from services.states import JOB_ACTIVE, TASK_OPEN, AuditAction, HfMode, JobState, TaskState

log = logging.getLogger("api.scheduler")


class JobsMixin(SchedulerBase):
    def _failed_keys(self, job_id: int, split: str) -> set[str]:
        """Episode keys that job ``job_id`` ran to a result without success, or gave up on (state failed)."""
        with self._lock, self._sessions() as s:
            job = s.get(Job, job_id)
            if job is None:
                raise SelectionError("failures_of", f"no job {job_id}")
            if job.split != split:
                raise SelectionError("failures_of", f"job {job_id} ran split {job.split!r}, not {split!r}")
            unsuccessful = s.scalars(select(Result.episode_key).where(Result.job_id == job_id, Result.success < 1.0))
            gave_up = s.scalars(select(EpisodeTask.episode_key).where(EpisodeTask.job_id == job_id,
                                                                       EpisodeTask.state == TaskState.FAILED))
            return set(unsuccessful) | set(gave_up)

    def create_job(self, spec: JobSpec) -> int:
        """Store a job and one queued task per selected episode; SelectionError names the field at fault."""
        agent = self.agent_spec(spec.agent)  # type: ignore[attr-defined]
        if spec.hf_mode not in HF_MODES:
            raise SelectionError("hf_mode", f"must be one of {list(HF_MODES)}, got {spec.hf_mode!r}")
        if agent.privileged and spec.hf_mode != HfMode.NONE:
            raise SelectionError("hf_mode", f"agent {spec.agent!r} is privileged and takes no human feedback")
        if isinstance(spec.keep_frames, bool) or not isinstance(spec.keep_frames, int) or not 0 <= spec.keep_frames <= MAX_KEEP_FRAMES:
            raise SelectionError("keep_frames", f"must be an integer in 0..{MAX_KEEP_FRAMES}, got {spec.keep_frames!r}")
        if (why := partner_mode_problem(spec.partner, spec.hf_mode)) is not None:
            raise SelectionError("partner", why)
        check_partner(spec.partner or {})  # OptionError: 422 naming each parameter at fault
        cap = None if spec.failures_of is not None else spec.max_episodes  # the cap counts the failures kept
        selection = EpisodeSelection(spec.split, spec.subset, spec.curvatures, spec.difficulties, cap)
        episodes = select_episodes(self._settings.episodes_dir, selection)
        if spec.failures_of is not None:
            failed = self._failed_keys(spec.failures_of, spec.split)
            episodes = [e for e in episodes if e.key in failed][: spec.max_episodes]
            if not episodes:
                raise SelectionError("failures_of", f"job {spec.failures_of} failed none of the selected episodes")
        filters = {
            "curvatures": list(spec.curvatures) if spec.curvatures else None,
            "difficulties": list(spec.difficulties) if spec.difficulties else None,
            **({"failures_of": spec.failures_of} if spec.failures_of is not None else {}),
        }
        with self._tx() as s:
            self._check_queue_limit(s, spec.owner, len(episodes))
            job = Job(
                owner=spec.owner,
                created_at=self._clock(),
                state=JobState.QUEUED,
                agent=spec.agent,
                variant=dict(spec.variant),
                checkpoint=spec.checkpoint,
                split=spec.split,
                subset=spec.subset,
                filters=filters,
                max_episodes=spec.max_episodes,
                hf_mode=spec.hf_mode,
                seed=spec.seed,
                priority=spec.priority,
                keep_frames=spec.keep_frames,
                partner=dict(spec.partner),
                total_episodes=len(episodes),
                last_served_seq=0,
            )
            s.add(job)
            s.flush()
            s.add_all(
                EpisodeTask(
                    job_id=job.id,
                    position=i,
                    episode_key=e.key,
                    scene_id=e.scene_id,
                    curvature=e.curvature,
                    difficulty=e.difficulty,
                    record=e.to_record(),
                    state=TaskState.QUEUED,
                    attempts=0,
                )
                for i, e in enumerate(episodes)
            )
            job_id = job.id
            if spec.owner is not None:
                record(s, spec.owner, AuditAction.JOB_SUBMITTED, f"job {job_id}", at=job.created_at, agent=spec.agent,
                       split=spec.split, subset=spec.subset, episodes=len(episodes), priority=spec.priority)
        log.info("job %d: %s on %d episodes of %s", job_id, spec.agent, len(episodes), spec.split)
        return job_id

    def _check_queue_limit(self, s: Session, owner: str | None, requested: int) -> None:
        limit = getattr(self._settings, "max_queued_episodes_per_user", None)
        if limit is None or owner is None:
            return
        queued = int(s.scalar(
            select(func.count()).select_from(EpisodeTask).join(Job, Job.id == EpisodeTask.job_id)
            .where(Job.owner == owner, EpisodeTask.state == TaskState.QUEUED)
        ) or 0)
        if queued + requested > limit:
            raise QueueLimit(owner, limit, queued, requested)

    def cancel_job(self, job_id: int, actor: str | None = None) -> JobStatus:
        """Cancel queued and leased episodes (their leases become is_cancelled); stored results stay.
        ``actor``: who cancels it, for the audit trail."""
        with self._tx() as s:
            job = self._job(s, job_id)
            if job.state not in JOB_TERMINAL:
                now = self._clock()
                for task in s.scalars(
                    select(EpisodeTask).where(EpisodeTask.job_id == job_id, EpisodeTask.state.in_(TASK_OPEN))
                ):
                    self._clear_lease(task)
                    task.state = TaskState.CANCELLED
                    task.finished_at = now
                job.state = JobState.CANCELLED
                job.finished_at = now
                if actor is not None:
                    record(s, actor, AuditAction.JOB_CANCELLED, f"job {job_id}", at=now, owner=job.owner)
                log.info("job %d cancelled", job_id)
            return self._status(s, job)

    def job_status(self, job_id: int) -> JobStatus:
        with self._lock, self._sessions() as s:
            return self._status(s, self._job(s, job_id))

    def list_jobs(self, state: str | None = None, limit: int = 100, offset: int = 0) -> list[JobStatus]:
        with self._lock, self._sessions() as s:
            query = select(Job).order_by(Job.id.desc()).limit(limit).offset(offset)
            if state is not None:
                query = query.where(Job.state == state)
            return [self._status(s, job) for job in s.scalars(query)]

    def _status(self, s: Session, job: Job) -> JobStatus:
        counts = self._counts(s, job.id)
        total = job.total_episodes
        finished = sum(counts[state] for state in TASK_TERMINAL)
        remaining = counts[TaskState.QUEUED] + counts[TaskState.LEASED]
        eta = eta_seconds(job.state, job.started_at, self._clock(), finished, remaining)
        return JobStatus(
            id=job.id,
            state=job.state,
            agent=job.agent,
            variant=dict(job.variant),
            checkpoint=job.checkpoint,
            split=job.split,
            subset=job.subset,
            filters=dict(job.filters),
            max_episodes=job.max_episodes,
            hf_mode=job.hf_mode,
            seed=job.seed,
            priority=job.priority,
            created_at=job.created_at,
            started_at=job.started_at,
            finished_at=job.finished_at,
            total=total,
            counts=counts,
            progress=finished / total if total else 1.0,
            eta_s=eta,
            keep_frames=job.keep_frames,
            partner=dict(job.partner or {}),
            checkpoint_digest=job.checkpoint_digest,
            owner=job.owner,
            waiting_for=self._waiting_for(s, job.agent, job.checkpoint_digest) if job.state in JOB_ACTIVE and counts[TaskState.QUEUED] else None,  # type: ignore[attr-defined]
        )

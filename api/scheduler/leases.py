"""The lease state machine: grant the next episode fairly, renew, store a result once, retry a failure or a lease
that timed out, and re-queue what was outstanding when the api stopped (see the decisions in api.scheduler)."""

from __future__ import annotations

import logging
import uuid
from collections.abc import Mapping, Sequence
from datetime import datetime, timedelta
from typing import Any

from sqlalchemy import func, select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from api.scheduler.base import SchedulerBase
from api.scheduler.fair_share import Candidate, lease_order
from api.scheduler.frames import DEFAULT_MAX_BYTES, parse_frames, parse_landmarks, store_frames
from api.scheduler.records import FailureAck, LeaseGrant, ResultOutcome
from api.scheduler.results import parse_metrics, parse_simulated_interventions
from services.agent_registry import agents as installed_agents
from services.db.models import EpisodeTask, Intervention, Job, LeaseRecord, Result, Worker
from services.metrics import validate_goal_trace
from services.states import JOB_ACTIVE, InterventionSource, JobState, TaskState, WorkerKind

log = logging.getLogger("api.scheduler")


class LeasesMixin(SchedulerBase):
    def request_lease(self, sim_worker_id: str, alive_agent_workers: Sequence[str] | None = None) -> LeaseGrant | None:
        """The next episode for `sim_worker_id`, or None when nothing is runnable.

        `alive_agent_workers`: the agent workers the caller sees alive; None means those registered alive
        through worker_alive. A job of a non-privileged agent waits while none of them serves it (api.scheduler.catalog).
        """
        with self._tx() as s:
            now = self._clock()
            self._touch_worker(s, sim_worker_id, WorkerKind.SIM, None, now)
            agents = list(alive_agent_workers) if alive_agent_workers is not None else list(
                s.scalars(select(Worker.id).where(Worker.kind == WorkerKind.AGENT, Worker.alive.is_(True)))
            )
            active = {job.id: job for job in s.scalars(select(Job).where(Job.state.in_(JOB_ACTIVE)))}
            in_flight = dict(s.execute(
                select(Job.owner, func.count()).join(EpisodeTask, EpisodeTask.job_id == Job.id)
                .where(EpisodeTask.state == TaskState.LEASED).group_by(Job.owner)
            ).all())
            owner_served = dict(s.execute(select(Job.owner, func.max(Job.last_served_seq)).group_by(Job.owner)).all())
            order = lease_order([Candidate(j.id, j.owner, j.priority, j.last_served_seq) for j in active.values()],
                                in_flight, owner_served, fair_share=getattr(self._settings, "fair_share", True))
            for job in (active[c.job_id] for c in order):
                spec = installed_agents().get(job.agent)
                privileged = spec is not None and spec.privileged
                serving = [] if privileged else [a for a in agents if self.serves(a, job.agent)  # type: ignore[attr-defined]
                                                 and self._same_weights(job, a)]
                if not privileged and not serving:
                    continue
                task = s.scalars(
                    select(EpisodeTask)
                    .where(EpisodeTask.job_id == job.id, EpisodeTask.state == TaskState.QUEUED)
                    .order_by(EpisodeTask.position)
                    .limit(1)
                ).first()
                if task is None:
                    continue
                agent_worker = None if privileged else self._least_loaded(s, serving)
                if agent_worker is not None and job.checkpoint is None and job.checkpoint_digest is None:
                    job.checkpoint_digest = self.offered_digest(agent_worker, job.agent)  # type: ignore[attr-defined]
                lease_id = uuid.uuid4().hex
                deadline = now + timedelta(seconds=self._settings.lease_timeout_s)
                task.state = TaskState.LEASED
                task.attempts += 1
                task.lease_id = lease_id
                task.sim_worker = sim_worker_id
                task.agent_worker = agent_worker
                task.leased_at = now
                task.lease_expires_at = deadline
                self._serve_seq += 1
                job.last_served_seq = self._serve_seq
                if job.state == JobState.QUEUED:
                    job.state = JobState.RUNNING
                    job.started_at = now
                s.add(LeaseRecord(lease_id=lease_id, task_id=task.id, sim_worker=sim_worker_id, granted_at=now))
                self._active[lease_id] = task.id
                return LeaseGrant(
                    lease_id=lease_id,
                    job_id=job.id,
                    episode_key=task.episode_key,
                    episode=dict(task.record),
                    agent=job.agent,
                    agent_options=dict(job.variant),
                    privileged=privileged,
                    checkpoint=job.checkpoint,
                    agent_worker_id=agent_worker,
                    hf_mode=job.hf_mode,
                    seed=job.seed,
                    attempt=task.attempts,
                    deadline=deadline,
                    sim_worker_id=sim_worker_id,
                    keep_frames=job.keep_frames,
                    partner=dict(job.partner or {}),
                )
            return None

    def renew_lease(self, lease_id: str) -> datetime | None:
        """Push a current lease's deadline lease_timeout_s from now; None when the lease is not current."""
        with self._tx() as s:
            task = self._current_task(s, lease_id)
            if task is None:
                return None
            task.lease_expires_at = self._clock() + timedelta(seconds=self._settings.lease_timeout_s)
            return task.lease_expires_at

    def is_cancelled(self, lease_id: str) -> bool:
        """True when the lease is not current (job cancelled, lease revoked or timed out, episode finished)."""
        with self._lock:
            return lease_id not in self._active

    def report_result(
        self, lease_id: str, job_id: int, episode_key: str, metrics: Mapping[str, Any], trajectory: Sequence[Any],
        interventions: Sequence[Mapping[str, Any]] = (), goal_trace: Mapping[str, Any] | None = None,
        sim_worker_id: str | None = None, landmarks: Sequence[Any] | None = None, frames: Sequence[Any] | None = None,
    ) -> ResultOutcome:
        """Store the result of (job, episode) once; every call is acknowledged (see the module notes).

        ``interventions``: what the sim worker's simulated human did during the run (node_id, kind), stored with
        the result in one transaction, as delivered interventions of source "simulated". ``goal_trace``: the
        run's per-step goal confidences and within-1 m flags (services.metrics.goal_trace), None without any.
        ``landmarks`` and ``frames``: the episode page's landmark nodes and kept frames (api.scheduler.frames).

        Accepted only for a lease this scheduler granted for this very episode (current or not: a late result of
        an expired lease is still stored if the episode has none) and, given ``sim_worker_id`` (the bus bridge
        always gives it), only from the sim worker the lease went to; anything else is refused, logged, and
        changes nothing (no result, no release of the current lease).
        """

        def ack(stored: bool = False, duplicate: bool = False, reason: str | None = None) -> ResultOutcome:
            return ResultOutcome(lease_id, job_id, episode_key, stored, duplicate, rejected=reason is not None, reason=reason)

        with self._lock:
            try:
                with self._tx() as s:
                    task = s.scalars(
                        select(EpisodeTask).where(EpisodeTask.job_id == job_id, EpisodeTask.episode_key == episode_key)
                    ).first()
                    if task is None:
                        return ack(reason=f"job {job_id} has no episode {episode_key!r}")
                    refusal = _grant_refusal(s, task, lease_id, sim_worker_id)
                    if refusal is not None:
                        return ack(reason=refusal)
                    if s.scalar(select(Result.id).where(Result.task_id == task.id)) is not None:
                        return ack(duplicate=True)
                    try:
                        values = parse_metrics(metrics)
                        if not isinstance(trajectory, (list, tuple)):
                            raise ValueError(f"trajectory: must be a list, got {type(trajectory).__name__}")
                        simulated = parse_simulated_interventions(interventions)
                        trace = validate_goal_trace(goal_trace)
                        nodes, kept = parse_landmarks(landmarks, values["num_steps"]), parse_frames(frames, values["num_steps"])
                    except ValueError as err:
                        if task.state == TaskState.LEASED and task.lease_id == lease_id:
                            self._release(task, f"invalid result: {err}")
                            self._refresh_job(s, task.job_id)
                        return ack(reason=f"invalid result: {err}")
                    current = task.state == TaskState.LEASED and task.lease_id == lease_id
                    s.add(
                        Result(
                            job_id=job_id,
                            task_id=task.id,
                            episode_key=episode_key,
                            scene_id=task.scene_id,
                            curvature=task.curvature,
                            difficulty=task.difficulty,
                            trajectory=list(trajectory),
                            goal_trace=trace, landmarks=nodes,
                            lease_id=lease_id,
                            sim_worker=task.sim_worker if current else None,
                            agent_worker=task.agent_worker if current else None,
                            created_at=self._clock(),
                            **values,
                        )
                    )
                    store_frames(s, job_id, task.id, kept, getattr(self._settings, "frames_max_bytes_per_job", DEFAULT_MAX_BYTES))
                    if task.state == TaskState.LEASED and not current:
                        log.info("job %d %s: result from lease %s supersedes lease %s", job_id, episode_key, lease_id, task.lease_id)
                    for node_id, kind in simulated:
                        s.add(Intervention(job_id=job_id, episode_key=episode_key, node_id=node_id, kind=kind,
                                           source=InterventionSource.SIMULATED, created_at=self._clock(), delivered=True,
                                           delivered_at=self._clock()))
                    self._clear_lease(task)
                    task.state = TaskState.DONE
                    task.finished_at = self._clock()
                    s.flush()
                    self._refresh_job(s, job_id)
                    return ack(stored=True)
            except IntegrityError:
                # Only reachable with a second writer on the same database: the other one stored it.
                return ack(duplicate=True)

    def report_failure(self, lease_id: str, reason: str, handed_back: bool = False,
                       sim_worker_id: str | None = None) -> FailureAck:
        """The sim worker could not finish the lease: retry the episode, or fail it when out of attempts.

        ``handed_back``: the worker is stopping and gives the lease back; the episode goes back to the queue
        without using an attempt (as the leases an api restart finds outstanding, ``resume``).
        Given ``sim_worker_id`` (the bus bridge always gives it), accepted only from the sim worker holding the
        lease; from any other it is refused, logged, and the lease runs on.
        """
        with self._tx() as s:
            task = self._current_task(s, lease_id)
            if task is None:
                return FailureAck(lease_id, current=False, task_state=None)
            if sim_worker_id is not None and sim_worker_id != task.sim_worker:
                log.warning("job %d %s: failure refused: lease %s is held by %s, not %s (%s)",
                            task.job_id, task.episode_key, lease_id, task.sim_worker, sim_worker_id, reason[:200])
                return FailureAck(lease_id, current=True, task_state=task.state, attempts=task.attempts, rejected=True,
                                  reason=f"lease {lease_id} is not held by sim worker {sim_worker_id}")
            if handed_back:
                self._clear_lease(task)
                task.state = TaskState.QUEUED
                task.attempts = max(0, task.attempts - 1)
                task.last_error = reason
                log.info("job %d %s handed back (%s): queued again", task.job_id, task.episode_key, reason)
            else:
                self._release(task, reason or "unspecified failure")
            self._refresh_job(s, task.job_id)
            return FailureAck(lease_id, current=True, task_state=task.state, attempts=task.attempts)

    def expire_leases(self, now: datetime | None = None) -> int:
        """Leases past their deadline go back to the queue (an attempt used); returns how many."""
        with self._tx() as s:
            now = now or self._clock()
            tasks = s.scalars(
                select(EpisodeTask).where(EpisodeTask.state == TaskState.LEASED, EpisodeTask.lease_expires_at < now)
            ).all()
            for task in tasks:
                self._release(task, f"lease timed out ({self._settings.lease_timeout_s:g} s, sim worker {task.sim_worker})")
            for job_id in {t.job_id for t in tasks}:
                self._refresh_job(s, job_id)
            return len(tasks)

    def resume(self) -> int:
        """On api start: leases outstanding when it stopped go back to the queue without using an attempt.

        Workers are marked not alive until they announce themselves again; jobs left unfinalised are
        finalised. Returns how many leases were re-queued.
        """
        with self._tx() as s:
            tasks = s.scalars(select(EpisodeTask).where(EpisodeTask.state == TaskState.LEASED)).all()
            for task in tasks:
                self._clear_lease(task)
                task.state = TaskState.QUEUED
                task.attempts = max(0, task.attempts - 1)
            self._active.clear()
            s.execute(update(Worker).values(alive=False))
            for job_id in s.scalars(select(Job.id).where(Job.state.in_(JOB_ACTIVE))).all():
                self._refresh_job(s, job_id)
            if tasks:
                log.info("resumed: %d outstanding leases back in the queue", len(tasks))
            return len(tasks)

    def _same_weights(self, job: Job, worker_id: str) -> bool:
        """A job that ran on some weights runs on them only: a worker announcing other default weights does not serve it
        (one whose announcement has no digest, an older build's, is not told apart)."""
        offered = self.offered_digest(worker_id, job.agent)  # type: ignore[attr-defined]
        return job.checkpoint_digest is None or offered is None or offered == job.checkpoint_digest

    @staticmethod
    def _least_loaded(s: Session, agents: Sequence[str]) -> str:
        load = dict(
            s.execute(
                select(EpisodeTask.agent_worker, func.count())
                .where(EpisodeTask.state == TaskState.LEASED, EpisodeTask.agent_worker.in_(list(agents)))
                .group_by(EpisodeTask.agent_worker)
            ).all()
        )
        return min(agents, key=lambda a: (load.get(a, 0), a))


def _grant_refusal(s: Session, task: EpisodeTask, lease_id: str, sim_worker_id: str | None) -> str | None:
    """Why a result for ``task`` under ``lease_id`` from ``sim_worker_id`` is refused (logged), or None."""
    grant = s.get(LeaseRecord, lease_id)
    if grant is None or grant.task_id != task.id:
        log.warning("job %d %s: result refused: lease %s was never granted for this episode (from %s)",
                    task.job_id, task.episode_key, lease_id, sim_worker_id)
        return f"lease {lease_id} was not granted for job {task.job_id} {task.episode_key!r}"
    if sim_worker_id is not None and sim_worker_id != grant.sim_worker:
        log.warning("job %d %s: result refused: lease %s went to %s, not %s",
                    task.job_id, task.episode_key, lease_id, grant.sim_worker, sim_worker_id)
        return f"lease {lease_id} was not granted to sim worker {sim_worker_id}"
    return None

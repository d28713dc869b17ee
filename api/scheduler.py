"""The scheduler: jobs become episode tasks, leased to sim workers that ask for work, results stored once.

Plain Python over SQLAlchemy, no bus: the Zenoh bridge (api/bus_bridge.py) calls it from its worker threads
and the REST handlers from theirs, so every public method takes one lock and runs one short transaction.
One Scheduler owns a database at a time (the api process); the database is the truth, and the only state
kept in memory, the set of current lease ids, is rebuilt from it at construction.

Decisions the workers can rely on:
- Attempts are counted when a lease is granted. A lease that fails, times out, or whose sim or agent worker
  disappears goes back to the queue until `max_attempts` leases were granted; then the episode is failed with
  the last reason. Leases outstanding when the api died are re-queued by `resume()` without using an attempt.
- `report_result` is idempotent: (job, episode) has at most one result. Any report is acknowledged (the
  worker stops resending): stored, duplicate (nothing changes) or rejected (unknown episode, bad metrics).
- A valid result is stored whatever lease it comes from: a late one from a timed-out or revoked lease, for a
  failed episode, or for a cancelled job (the episode was computed; nothing computed is thrown away). It
  marks the episode done and revokes any other lease on it. A cancelled job stays cancelled.
- `is_cancelled(lease_id)` is true for every lease that is not current (cancelled, revoked, timed out, finished,
  unknown): the sim worker running it should stop.
- Fairness: the next lease goes to the runnable job served longest ago (higher `priority` first), which is
  round robin between concurrent jobs; the agent worker named is the alive one holding fewest leases.
- A job is done when every episode has a result, failed when every episode is finished and some failed,
  cancelled when cancelled.
"""

from __future__ import annotations

import contextlib
import logging
import math
import threading
import uuid
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field, fields
from datetime import datetime, timedelta
from typing import Any, Protocol

from sqlalchemy import func, select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, sessionmaker

from api.episode_selection import EpisodeSelection, SelectionError, select_episodes
from services.agents import AGENTS
from services.db.models import (
    HF_MODES,
    INTERVENTION_KINDS,
    INTERVENTION_SOURCES,
    JOB_TERMINAL,
    TASK_STATES,
    TASK_TERMINAL,
    WORKER_KINDS,
    EpisodeTask,
    Intervention,
    Job,
    Result,
    Worker,
    utcnow,
)
from services.metrics import EpisodeMetrics, validate_goal_trace

log = logging.getLogger(__name__)

RESULT_FIELDS = tuple(f.name for f in fields(EpisodeMetrics))
_INT_FIELDS = {"num_steps", "collisions"}
_NULLABLE_FIELDS = {"distance_to_goal", "euclidean_to_goal"}  # may be infinite (goal unreachable): NULL
# diagnostics that sim workers older than them do not report: absent reads as NULL (unknown), never as a rejection
_OPTIONAL_FIELDS = {"reach", "min_euclidean_to_goal"}
_UNIT_FIELDS = ("success", "spl", "soft_spl", "reach")  # in [0, 1]


class SchedulerSettings(Protocol):
    """What the scheduler reads from ApiSettings (any object with these attributes will do)."""

    @property
    def episodes_dir(self) -> Any: ...
    @property
    def lease_timeout_s(self) -> float: ...
    @property
    def max_attempts(self) -> int: ...


class UnknownJob(LookupError):
    def __init__(self, job_id: int) -> None:
        super().__init__(f"no job {job_id}")
        self.job_id = job_id


class UnknownEpisode(LookupError):
    pass


@dataclass(frozen=True)
class JobSpec:
    """A job as submitted: an agent x a set of episodes x options."""

    agent: str
    split: str
    variant: Mapping[str, Any] = field(default_factory=dict)  # agent variant flags, passed as agent options
    checkpoint: str | None = None
    subset: str | None = None
    curvatures: Sequence[str] | None = None
    difficulties: Sequence[str] | None = None
    max_episodes: int | None = None
    hf_mode: str = "none"
    seed: int = 0
    priority: int = 0
    failures_of: int | None = None  # only the episodes that job failed (the paper's human-feedback protocol)


@dataclass(frozen=True)
class LeaseGrant:
    """One episode leased to a sim worker; everything it needs to run it."""

    lease_id: str
    job_id: int
    episode_key: str
    episode: dict[str, Any]  # the habitat-layout record (services.episodes.Episode.from_record reads it)
    agent: str
    agent_options: dict[str, Any]  # the job's variant flags
    privileged: bool  # the agent runs inside the sim worker (oracle); agent_worker_id is then None
    checkpoint: str | None
    agent_worker_id: str | None
    hf_mode: str
    seed: int  # the job's seed; the episode's own seed is in episode["info"]["seed"]
    attempt: int  # 1 for the first lease of this episode
    deadline: datetime  # UTC; renew_lease extends it
    sim_worker_id: str


@dataclass(frozen=True)
class ResultAck:
    """The answer to a reported result. Every report is acknowledged: the worker stops resending."""

    lease_id: str
    job_id: int
    episode_key: str
    stored: bool  # this report was stored now
    duplicate: bool  # a result was already stored: nothing changed
    rejected: bool  # not storable (unknown episode, malformed metrics); `reason` says why
    reason: str | None = None


@dataclass(frozen=True)
class FailureAck:
    lease_id: str
    current: bool  # the lease was current; False: stale report, nothing changed
    task_state: str | None  # "queued" (will be retried) or "failed" (out of attempts); None when not current
    attempts: int | None = None


@dataclass(frozen=True)
class JobStatus:
    id: int
    state: str
    agent: str
    variant: dict[str, Any]
    checkpoint: str | None
    split: str
    subset: str | None
    filters: dict[str, Any]
    max_episodes: int | None
    hf_mode: str
    seed: int
    priority: int
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
    total: int
    counts: dict[str, int]  # episodes per task state
    progress: float  # finished episodes / total, in [0, 1]
    eta_s: float | None  # from the rate of finished episodes since the job started; None until one finished


@dataclass(frozen=True)
class EpisodeInfo:
    id: int
    job_id: int
    episode_key: str
    scene_id: str
    curvature: str
    difficulty: str
    state: str
    attempts: int
    last_error: str | None
    sim_worker: str | None
    agent_worker: str | None
    lease_expires_at: datetime | None
    finished_at: datetime | None
    success: float | None  # from the stored result, if any
    spl: float | None


@dataclass(frozen=True)
class EpisodePage:
    items: list[EpisodeInfo]
    total: int
    limit: int
    offset: int

    @property
    def next_offset(self) -> int | None:
        return self.offset + len(self.items) if self.offset + len(self.items) < self.total else None


@dataclass(frozen=True)
class CurrentLease:
    lease_id: str | None  # None unless the episode is running
    hf_mode: str
    job_id: int
    episode_key: str


@dataclass(frozen=True)
class EpisodeDetail:
    info: EpisodeInfo
    record: dict[str, Any]
    metrics: dict[str, Any] | None
    trajectory: list[Any] | None
    result_lease_id: str | None
    interventions: list[InterventionNote] = field(default_factory=list)
    goal_trace: dict[str, Any] | None = None


@dataclass(frozen=True)
class WorkerInfo:
    id: str
    kind: str
    host: str | None
    first_seen: datetime
    last_seen: datetime
    alive: bool
    leases: int


@dataclass(frozen=True)
class InterventionNote:
    id: int
    job_id: int
    episode_key: str
    node_id: int
    kind: str
    source: str
    created_at: datetime
    delivered: bool


InterventionListener = Callable[[InterventionNote, str | None], None]


def _finite_or_none(value: float) -> float | None:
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
            out[name] = _finite_or_none(float(value))
        else:
            if not math.isfinite(value) or value < 0:
                raise ValueError(f"metrics.{name}: must be a finite non-negative number, got {value!r}")
            out[name] = float(value)
    for name in _UNIT_FIELDS:
        if out[name] is not None and out[name] > 1.0:
            raise ValueError(f"metrics.{name}: must be in [0, 1], got {out[name]!r}")
    return out


def result_row(result: Result) -> dict[str, Any]:
    """A stored result as one flat row (Table 1 inputs and CSV columns); NULL distances read back as inf."""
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


class Scheduler:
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
        self._load_memory()

    def _load_memory(self) -> None:
        with self._sessions() as s:
            self._active = dict(
                s.execute(select(EpisodeTask.lease_id, EpisodeTask.id).where(EpisodeTask.state == "leased")).all()  # type: ignore[arg-type]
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

    def ping(self) -> None:
        """Raise if the database cannot be reached."""
        with self._sessions() as s:
            s.execute(select(1))

    # ---- jobs -------------------------------------------------------------------------------------------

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
                                                                       EpisodeTask.state == "failed"))
            return set(unsuccessful) | set(gave_up)

    def create_job(self, spec: JobSpec) -> int:
        """Store a job and one queued task per selected episode; SelectionError names the field at fault."""
        if spec.agent not in AGENTS:
            raise SelectionError("agent", f"unknown agent {spec.agent!r}: expected one of {sorted(AGENTS)}")
        if spec.hf_mode not in HF_MODES:
            raise SelectionError("hf_mode", f"must be one of {list(HF_MODES)}, got {spec.hf_mode!r}")
        if AGENTS[spec.agent].privileged and spec.hf_mode != "none":
            raise SelectionError("hf_mode", f"agent {spec.agent!r} is privileged and takes no human feedback")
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
            job = Job(
                created_at=self._clock(),
                state="queued",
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
                    state="queued",
                    attempts=0,
                )
                for i, e in enumerate(episodes)
            )
            job_id = job.id
        log.info("job %d: %s on %d episodes of %s", job_id, spec.agent, len(episodes), spec.split)
        return job_id

    def cancel_job(self, job_id: int) -> JobStatus:
        """Cancel queued and leased episodes (their leases become is_cancelled); stored results stay."""
        with self._tx() as s:
            job = self._job(s, job_id)
            if job.state not in JOB_TERMINAL:
                now = self._clock()
                for task in s.scalars(
                    select(EpisodeTask).where(EpisodeTask.job_id == job_id, EpisodeTask.state.in_(("queued", "leased")))
                ):
                    self._clear_lease(task)
                    task.state = "cancelled"
                    task.finished_at = now
                job.state = "cancelled"
                job.finished_at = now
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

    # ---- leases -----------------------------------------------------------------------------------------

    def request_lease(self, sim_worker_id: str, alive_agent_workers: Sequence[str] | None = None) -> LeaseGrant | None:
        """The next episode for `sim_worker_id`, or None when nothing is runnable.

        `alive_agent_workers`: the agent workers the caller sees alive; None means those registered alive
        through worker_alive. Jobs of non-privileged agents wait while there is none.
        """
        with self._tx() as s:
            now = self._clock()
            self._touch_worker(s, sim_worker_id, "sim", None, now)
            agents = list(alive_agent_workers) if alive_agent_workers is not None else list(
                s.scalars(select(Worker.id).where(Worker.kind == "agent", Worker.alive.is_(True)))
            )
            jobs = s.scalars(
                select(Job)
                .where(Job.state.in_(("queued", "running")))
                .order_by(Job.priority.desc(), Job.last_served_seq, Job.id)
            ).all()
            for job in jobs:
                spec = AGENTS.get(job.agent)
                if spec is None or (not spec.privileged and not agents):
                    continue
                task = s.scalars(
                    select(EpisodeTask)
                    .where(EpisodeTask.job_id == job.id, EpisodeTask.state == "queued")
                    .order_by(EpisodeTask.position)
                    .limit(1)
                ).first()
                if task is None:
                    continue
                agent_worker = None if spec.privileged else self._least_loaded(s, agents)
                lease_id = uuid.uuid4().hex
                deadline = now + timedelta(seconds=self._settings.lease_timeout_s)
                task.state = "leased"
                task.attempts += 1
                task.lease_id = lease_id
                task.sim_worker = sim_worker_id
                task.agent_worker = agent_worker
                task.leased_at = now
                task.lease_expires_at = deadline
                self._serve_seq += 1
                job.last_served_seq = self._serve_seq
                if job.state == "queued":
                    job.state = "running"
                    job.started_at = now
                self._active[lease_id] = task.id
                return LeaseGrant(
                    lease_id=lease_id,
                    job_id=job.id,
                    episode_key=task.episode_key,
                    episode=dict(task.record),
                    agent=job.agent,
                    agent_options=dict(job.variant),
                    privileged=spec.privileged,
                    checkpoint=job.checkpoint,
                    agent_worker_id=agent_worker,
                    hf_mode=job.hf_mode,
                    seed=job.seed,
                    attempt=task.attempts,
                    deadline=deadline,
                    sim_worker_id=sim_worker_id,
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
    ) -> ResultAck:
        """Store the result of (job, episode) once; every call is acknowledged (see the module notes).

        ``interventions``: what the sim worker's simulated human did during the run (node_id, kind), stored with
        the result in one transaction, as delivered interventions of source "simulated". ``goal_trace``: the
        run's per-step goal confidences and within-1 m flags (services.metrics.goal_trace), None without any.
        """

        def ack(stored: bool = False, duplicate: bool = False, reason: str | None = None) -> ResultAck:
            return ResultAck(lease_id, job_id, episode_key, stored, duplicate, rejected=reason is not None, reason=reason)

        with self._lock:
            try:
                with self._tx() as s:
                    task = s.scalars(
                        select(EpisodeTask).where(EpisodeTask.job_id == job_id, EpisodeTask.episode_key == episode_key)
                    ).first()
                    if task is None:
                        return ack(reason=f"job {job_id} has no episode {episode_key!r}")
                    if s.scalar(select(Result.id).where(Result.task_id == task.id)) is not None:
                        return ack(duplicate=True)
                    try:
                        values = parse_metrics(metrics)
                        if not isinstance(trajectory, (list, tuple)):
                            raise ValueError(f"trajectory: must be a list, got {type(trajectory).__name__}")
                        simulated = parse_simulated_interventions(interventions)
                        trace = validate_goal_trace(goal_trace)
                    except ValueError as err:
                        if task.state == "leased" and task.lease_id == lease_id:
                            self._release(task, f"invalid result: {err}")
                            self._refresh_job(s, task.job_id)
                        return ack(reason=f"invalid result: {err}")
                    current = task.state == "leased" and task.lease_id == lease_id
                    s.add(
                        Result(
                            job_id=job_id,
                            task_id=task.id,
                            episode_key=episode_key,
                            scene_id=task.scene_id,
                            curvature=task.curvature,
                            difficulty=task.difficulty,
                            trajectory=list(trajectory),
                            goal_trace=trace,
                            lease_id=lease_id,
                            sim_worker=task.sim_worker if current else None,
                            agent_worker=task.agent_worker if current else None,
                            created_at=self._clock(),
                            **values,
                        )
                    )
                    if task.state == "leased" and not current:
                        log.info("job %d %s: result from lease %s supersedes lease %s", job_id, episode_key, lease_id, task.lease_id)
                    for node_id, kind in simulated:
                        s.add(Intervention(job_id=job_id, episode_key=episode_key, node_id=node_id, kind=kind,
                                           source="simulated", created_at=self._clock(), delivered=True,
                                           delivered_at=self._clock()))
                    self._clear_lease(task)
                    task.state = "done"
                    task.finished_at = self._clock()
                    s.flush()
                    self._refresh_job(s, job_id)
                    return ack(stored=True)
            except IntegrityError:
                # Only reachable with a second writer on the same database: the other one stored it.
                return ack(duplicate=True)

    def report_failure(self, lease_id: str, reason: str) -> FailureAck:
        """The sim worker could not finish the lease: retry the episode, or fail it when out of attempts."""
        with self._tx() as s:
            task = self._current_task(s, lease_id)
            if task is None:
                return FailureAck(lease_id, current=False, task_state=None)
            self._release(task, reason or "unspecified failure")
            self._refresh_job(s, task.job_id)
            return FailureAck(lease_id, current=True, task_state=task.state, attempts=task.attempts)

    def expire_leases(self, now: datetime | None = None) -> int:
        """Leases past their deadline go back to the queue (an attempt used); returns how many."""
        with self._tx() as s:
            now = now or self._clock()
            tasks = s.scalars(
                select(EpisodeTask).where(EpisodeTask.state == "leased", EpisodeTask.lease_expires_at < now)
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
            tasks = s.scalars(select(EpisodeTask).where(EpisodeTask.state == "leased")).all()
            for task in tasks:
                self._clear_lease(task)
                task.state = "queued"
                task.attempts = max(0, task.attempts - 1)
            self._active.clear()
            s.execute(update(Worker).values(alive=False))
            for job_id in s.scalars(select(Job.id).where(Job.state.in_(("queued", "running")))).all():
                self._refresh_job(s, job_id)
            if tasks:
                log.info("resumed: %d outstanding leases back in the queue", len(tasks))
            return len(tasks)

    # ---- workers ----------------------------------------------------------------------------------------

    def worker_alive(self, worker_id: str, kind: str, host: str | None = None) -> None:
        if kind not in WORKER_KINDS:
            raise ValueError(f"kind: must be one of {list(WORKER_KINDS)}, got {kind!r}")
        with self._tx() as s:
            self._touch_worker(s, worker_id, kind, host, self._clock())

    def worker_gone(self, worker_id: str) -> int:
        """The worker's liveliness token vanished: its leases (as sim or agent worker) go back to the queue."""
        with self._tx() as s:
            worker = s.get(Worker, worker_id)
            if worker is not None:
                worker.alive = False
                worker.last_seen = self._clock()
            tasks = s.scalars(
                select(EpisodeTask).where(
                    EpisodeTask.state == "leased",
                    (EpisodeTask.sim_worker == worker_id) | (EpisodeTask.agent_worker == worker_id),
                )
            ).all()
            for task in tasks:
                role = "sim" if task.sim_worker == worker_id else "agent"
                self._release(task, f"{role} worker {worker_id} disappeared")
            for job_id in {t.job_id for t in tasks}:
                self._refresh_job(s, job_id)
            return len(tasks)

    def list_workers(self) -> list[WorkerInfo]:
        with self._lock, self._sessions() as s:
            sims = dict(
                s.execute(
                    select(EpisodeTask.sim_worker, func.count()).where(EpisodeTask.state == "leased").group_by(EpisodeTask.sim_worker)
                ).all()
            )
            agents = dict(
                s.execute(
                    select(EpisodeTask.agent_worker, func.count()).where(EpisodeTask.state == "leased").group_by(EpisodeTask.agent_worker)
                ).all()
            )
            return [
                WorkerInfo(w.id, w.kind, w.host, w.first_seen, w.last_seen, w.alive, (sims if w.kind == "sim" else agents).get(w.id, 0))
                for w in s.scalars(select(Worker).order_by(Worker.kind, Worker.id))
            ]

    # ---- episodes and results ---------------------------------------------------------------------------

    def list_episodes(self, job_id: int, state: str | None = None, limit: int = 50, offset: int = 0) -> EpisodePage:
        if state is not None and state not in TASK_STATES:
            raise ValueError(f"state: must be one of {list(TASK_STATES)}, got {state!r}")
        with self._lock, self._sessions() as s:
            self._job(s, job_id)
            where = [EpisodeTask.job_id == job_id] + ([EpisodeTask.state == state] if state else [])
            total = int(s.scalar(select(func.count()).select_from(EpisodeTask).where(*where)) or 0)
            rows = s.execute(
                select(EpisodeTask, Result.success, Result.spl)
                .outerjoin(Result, Result.task_id == EpisodeTask.id)
                .where(*where)
                .order_by(EpisodeTask.position)
                .limit(limit)
                .offset(offset)
            ).all()
            return EpisodePage([self._info(t, succ, spl) for t, succ, spl in rows], total, limit, offset)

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
                info=self._info(task, result.success if result else None, result.spl if result else None),
                record=dict(task.record),
                metrics=metrics,
                trajectory=list(result.trajectory) if result else None,
                result_lease_id=result.lease_id if result else None,
                goal_trace=result.goal_trace if result else None,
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
            return CurrentLease(task.lease_id if task.state == "leased" else None, job.hf_mode if job is not None else "none",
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
            query = (
                select(Result)
                .join(EpisodeTask, EpisodeTask.id == Result.task_id)
                .where(Result.job_id == job_id)
                .order_by(EpisodeTask.position)
            )
            for column, values in ((Result.curvature, curvatures), (Result.difficulty, difficulties), (Result.scene_id, scenes)):
                if values:
                    query = query.where(column.in_(list(values)))
            return [result_row(r) for r in s.scalars(query)]

    # ---- interventions ----------------------------------------------------------------------------------

    def add_intervention_listener(self, listener: InterventionListener) -> None:
        """Called (outside the lock) with each new intervention and the episode's current lease id, if any,
        so that the bridge can publish it on the episode's key at once."""
        self._listeners.append(listener)

    def add_intervention(
        self, job_id: int, episode_key: str, node_id: int, kind: str, source: str = "human"
    ) -> InterventionNote:
        if kind not in INTERVENTION_KINDS:
            raise ValueError(f"kind: must be one of {list(INTERVENTION_KINDS)}, got {kind!r}")
        if source not in INTERVENTION_SOURCES:
            raise ValueError(f"source: must be one of {list(INTERVENTION_SOURCES)}, got {source!r}")
        with self._tx() as s:
            self._job(s, job_id)
            task = s.scalars(
                select(EpisodeTask).where(EpisodeTask.job_id == job_id, EpisodeTask.episode_key == episode_key)
            ).first()
            if task is None:
                raise UnknownEpisode(f"job {job_id} has no episode {episode_key!r}")
            row = Intervention(
                job_id=job_id,
                episode_key=episode_key,
                node_id=int(node_id),
                kind=kind,
                source=source,
                created_at=self._clock(),
                delivered=False,
            )
            s.add(row)
            s.flush()
            note = self._note(row)
            lease_id = task.lease_id if task.state == "leased" else None
        for listener in list(self._listeners):
            try:
                listener(note, lease_id)
            except Exception:  # a listener's bug must not undo a stored intervention
                log.exception("intervention listener failed")
        return note

    def pending_interventions(self, lease_id: str, mark_delivered: bool = True) -> list[InterventionNote]:
        """Undelivered interventions for the episode of a current lease (oldest first)."""
        with self._tx() as s:
            task = self._current_task(s, lease_id)
            if task is None:
                return []
            rows = s.scalars(
                select(Intervention)
                .where(
                    Intervention.job_id == task.job_id,
                    Intervention.episode_key == task.episode_key,
                    Intervention.delivered.is_(False),
                )
                .order_by(Intervention.id)
            ).all()
            if mark_delivered:
                now = self._clock()
                for row in rows:
                    row.delivered = True
                    row.delivered_at = now
            return [self._note(r) for r in rows]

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
        if task is None or task.state != "leased" or task.lease_id != lease_id:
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
            task.state = "failed"
            task.finished_at = self._clock()
            log.warning("job %d %s failed after %d attempts: %s", task.job_id, task.episode_key, task.attempts, reason)
        else:
            task.state = "queued"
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
        if job.state == "cancelled":
            return
        counts = self._counts(s, job_id)
        if counts["queued"] or counts["leased"]:
            return
        state = "failed" if counts["failed"] else "done"
        if job.state != state:
            job.state = state
            job.finished_at = self._clock()
            log.info("job %d %s: %s", job_id, state, counts)

    def _status(self, s: Session, job: Job) -> JobStatus:
        counts = self._counts(s, job.id)
        total = job.total_episodes
        finished = sum(counts[state] for state in TASK_TERMINAL)
        remaining = counts["queued"] + counts["leased"]
        eta: float | None = None
        if job.state in JOB_TERMINAL:
            eta = 0.0
        elif job.started_at is not None and finished:
            elapsed = max((self._clock() - job.started_at).total_seconds(), 1e-6)
            eta = remaining * elapsed / finished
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
        )

    @staticmethod
    def _info(task: EpisodeTask, success: float | None, spl: float | None) -> EpisodeInfo:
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

    @staticmethod
    def _least_loaded(s: Session, agents: Sequence[str]) -> str:
        load = dict(
            s.execute(
                select(EpisodeTask.agent_worker, func.count())
                .where(EpisodeTask.state == "leased", EpisodeTask.agent_worker.in_(list(agents)))
                .group_by(EpisodeTask.agent_worker)
            ).all()
        )
        return min(agents, key=lambda a: (load.get(a, 0), a))


__all__ = [
    "FailureAck",
    "InterventionNote",
    "JobSpec",
    "JobStatus",
    "LeaseGrant",
    "ResultAck",
    "Scheduler",
    "SelectionError",
    "UnknownEpisode",
    "UnknownJob",
]

"""The scheduler's vocabulary: the settings it reads, its errors and the frozen records it takes and returns."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import datetime
from typing import Any, Protocol

from services.agent_options import OptionSpec
from services.agents import AgentSpec
from services.states import JOB_TERMINAL, HfMode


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
    hf_mode: str = HfMode.NONE
    seed: int = 0
    priority: int = 0
    failures_of: int | None = None  # only the episodes that job failed (the paper's human-feedback protocol)
    keep_frames: int = 0  # first-person frames kept per episode for the episode page (0: none)
    partner: Mapping[str, Any] = field(default_factory=dict)  # the simulated partner's parameters (hf_mode simulated)
    owner: str | None = None  # the user who submits it (api/auth.py); recorded, and its fair share of the workers


class QueueLimit(Exception):
    """A user's queued episodes would pass ApiSettings.max_queued_episodes_per_user (the api answers 429)."""

    def __init__(self, owner: str, limit: int, queued: int, requested: int) -> None:
        super().__init__(f"user {owner} has {queued} episodes queued; {requested} more would pass the limit of {limit} "
                         f"queued episodes per user (max_queued_episodes_per_user): wait for some to run, or cancel a job")
        self.owner, self.limit, self.queued, self.requested = owner, limit, queued, requested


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
    keep_frames: int = 0  # the job's option: first-person frames to keep (0: none)
    partner: Mapping[str, Any] = field(default_factory=dict)  # the job's simulated partner parameters


@dataclass(frozen=True)
class ResultOutcome:
    """What storing a reported result did. Every report has one, and the bridge acknowledges every report
    (services.messages.ResultAck, the one acknowledgement on the wire): the worker stops resending."""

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
    rejected: bool = False  # from a sim worker other than the lease's holder: nothing changed
    reason: str | None = None  # why it was rejected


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
    keep_frames: int = 0  # first-person frames kept per episode (0: none)
    partner: Mapping[str, Any] = field(default_factory=dict)  # the simulated partner's parameters it set
    waiting_for: str | None = None  # why its queued episodes get no lease: no live worker serves its agent
    checkpoint_digest: str | None = None  # the default weights it runs on, as its agent workers announced them
    owner: str | None = None  # the user who submitted it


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
    landmarks: list[Any] | None = None  # [node_id, step, x_m, y_m] (world frame) of the agent's landmark graph
    frames: list[FrameInfo] = field(default_factory=list)  # first-person frames kept, in step order
    keep_frames: int = 0  # the job's option


@dataclass(frozen=True)
class FrameInfo:
    """A kept first-person frame; ``jpeg`` None: dropped, the job's frame cap was reached."""

    step: int
    width: int
    height: int
    waypoint: list[float] | None
    jpeg: bytes | None


@dataclass(frozen=True)
class AgentOffer:
    """An agent a live agent worker announces it serves (its AgentCatalog)."""

    name: str
    version: str | None
    description: str
    options: tuple[OptionSpec, ...]
    checkpoint_digest: str | None = None  # of the weights it loads for a job without a checkpoint


@dataclass(frozen=True)
class AgentListing:
    spec: AgentSpec
    installed: bool  # installed beside the api (else known only from the workers that offer it)
    served_by: tuple[str, ...]  # the live agent workers that serve it (a privileged agent: the sim workers run it)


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


def eta_seconds(state: str, started_at: datetime | None, now: datetime, finished: int, remaining: int) -> float | None:
    """A job's ETA: its remaining episodes at the rate of the finished ones since it started (0 once it ended,
    None until an episode finished)."""
    if state in JOB_TERMINAL:
        return 0.0
    if started_at is None or not finished:
        return None
    return remaining * max((now - started_at).total_seconds(), 1e-6) / finished

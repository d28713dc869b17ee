"""SQLAlchemy 2 models of the evaluation service: jobs, their episode tasks (leases), results, workers, interventions.

States are plain strings (portable across SQLite and PostgreSQL, readable in the database); their allowed
values are the StrEnums of services.states. Times are timezone-aware UTC in Python and stored as UTC.
"""

from __future__ import annotations

from datetime import datetime, timezone
from typing import Any

from sqlalchemy import (
    JSON,
    Boolean,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    LargeBinary,
    MetaData,
    String,
    Text,
    UniqueConstraint,
)
from sqlalchemy.engine import Dialect
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column
from sqlalchemy.types import TypeDecorator

# the names the state columns hold are defined once, in services.states (re-exported here for the readers)
from services.states import (  # noqa: F401
    HF_MODES,
    INTERVENTION_KINDS,
    INTERVENTION_SOURCES,
    JOB_STATES,
    JOB_TERMINAL,
    TASK_STATES,
    TASK_TERMINAL,
    WORKER_KINDS,
    ROLES,
    HfMode,
    JobState,
    TaskState,
)

# Named constraints so that Alembic migrations (and batch mode on SQLite) can refer to them.
NAMING_CONVENTION = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_N_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}


def utcnow() -> datetime:
    return datetime.now(timezone.utc)


class UtcDateTime(TypeDecorator[datetime]):
    """Aware UTC datetimes in Python whatever the backend (SQLite drops the zone, so it is put back on read)."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError(f"naive datetime {value!r}: pass timezone-aware UTC times")
        value = value.astimezone(timezone.utc)
        # SQLite stores text: keep it zone-free and uniform so that comparisons in SQL order correctly.
        return value.replace(tzinfo=None) if dialect.name == "sqlite" else value

    def process_result_value(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        return value.replace(tzinfo=timezone.utc) if value.tzinfo is None else value.astimezone(timezone.utc)


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING_CONVENTION)
    type_annotation_map = {datetime: UtcDateTime(), float: Float(), dict[str, Any]: JSON(), list[Any]: JSON()}


class Job(Base):
    """An agent x a set of episodes x options; expanded into one EpisodeTask per episode at creation."""

    __tablename__ = "jobs"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    started_at: Mapped[datetime | None]
    finished_at: Mapped[datetime | None]
    state: Mapped[str] = mapped_column(String(16), default=JobState.QUEUED.value, index=True)
    agent: Mapped[str] = mapped_column(String(64))
    variant: Mapped[dict[str, Any]] = mapped_column(default=dict)  # agent variant flags / options
    checkpoint: Mapped[str | None] = mapped_column(String(1024))
    split: Mapped[str] = mapped_column(String(128))
    subset: Mapped[str | None] = mapped_column(String(128))
    filters: Mapped[dict[str, Any]] = mapped_column(default=dict)  # {"curvatures": [...], "difficulties": [...]}
    max_episodes: Mapped[int | None]
    hf_mode: Mapped[str] = mapped_column(String(16), default=HfMode.NONE.value)
    seed: Mapped[int] = mapped_column(default=0)
    priority: Mapped[int] = mapped_column(default=0)
    keep_frames: Mapped[int] = mapped_column(default=0)  # first-person frames kept per episode (revision 0004; 0 = none)
    partner: Mapped[dict[str, Any]] = mapped_column(default=dict)  # the simulated partner's parameters (revision 0007)
    # the digest of the default weights its first lease's agent worker announced (revision 0005; None: a checkpoint
    # of its own, or an agent without weights); later leases go only to workers with the same weights
    checkpoint_digest: Mapped[str | None] = mapped_column(String(128), default=None)
    total_episodes: Mapped[int] = mapped_column(default=0)
    # the user who submitted it (revision 0006; jobs stored before belong to "admin", the one token of then)
    owner: Mapped[str | None] = mapped_column(String(64), default=None, index=True)
    # Fairness: the job served longest ago gets the next lease (a global, monotonically increasing counter).
    last_served_seq: Mapped[int] = mapped_column(default=0)


class EpisodeTask(Base):
    """One episode of one job, and its current lease when a sim worker holds it."""

    __tablename__ = "episode_tasks"
    __table_args__ = (
        UniqueConstraint("job_id", "episode_key"),
        Index("ix_episode_tasks_job_state", "job_id", "state", "position"),  # the next queued task of a job
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    job_id: Mapped[int] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"))
    position: Mapped[int]  # order within the job: leases go out in this order
    episode_key: Mapped[str] = mapped_column(String(256))
    scene_id: Mapped[str] = mapped_column(String(128))
    curvature: Mapped[str] = mapped_column(String(16))
    difficulty: Mapped[str] = mapped_column(String(16))
    record: Mapped[dict[str, Any]]  # the habitat-layout episode record, as read from the episode file
    state: Mapped[str] = mapped_column(String(16), default=TaskState.QUEUED.value)
    attempts: Mapped[int] = mapped_column(default=0)
    last_error: Mapped[str | None] = mapped_column(Text)
    lease_id: Mapped[str | None] = mapped_column(String(64), unique=True)
    sim_worker: Mapped[str | None] = mapped_column(String(256))
    agent_worker: Mapped[str | None] = mapped_column(String(256))
    leased_at: Mapped[datetime | None]
    lease_expires_at: Mapped[datetime | None]
    finished_at: Mapped[datetime | None]


class LeaseRecord(Base):
    """Every lease the scheduler granted (revision 0003): which episode and which sim worker it went to, kept after
    the lease ends, so that a late result is checked against the grant and a forged lease id or worker refused."""

    __tablename__ = "lease_grants"

    lease_id: Mapped[str] = mapped_column(String(64), primary_key=True)
    task_id: Mapped[int] = mapped_column(ForeignKey("episode_tasks.id", ondelete="CASCADE"), index=True)
    sim_worker: Mapped[str] = mapped_column(String(256))
    granted_at: Mapped[datetime] = mapped_column(default=utcnow)


class Result(Base):
    """The stored outcome of one (job, episode); unique, so a re-sent result changes nothing."""

    __tablename__ = "results"
    __table_args__ = (UniqueConstraint("job_id", "episode_key"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    job_id: Mapped[int] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"), index=True)
    task_id: Mapped[int] = mapped_column(ForeignKey("episode_tasks.id", ondelete="CASCADE"), unique=True)
    episode_key: Mapped[str] = mapped_column(String(256))
    scene_id: Mapped[str] = mapped_column(String(128))
    curvature: Mapped[str] = mapped_column(String(16))
    difficulty: Mapped[str] = mapped_column(String(16))
    success: Mapped[float]
    spl: Mapped[float]
    soft_spl: Mapped[float]
    distance_to_goal: Mapped[float | None]  # NULL when not finite (goal unreachable)
    euclidean_to_goal: Mapped[float | None]
    num_steps: Mapped[int]
    collisions: Mapped[int]
    path_length: Mapped[float]
    length_shortest: Mapped[float]
    stopped: Mapped[bool] = mapped_column(Boolean)
    # navigation diagnostics (revision 0002; NULL in results stored before it, or reported by older sim workers)
    reach: Mapped[float | None]
    min_euclidean_to_goal: Mapped[float | None]
    goal_trace: Mapped[dict[str, Any] | None]  # {"confidence": [...], "within": [0/1, ...]}; NULL: no confidence
    trajectory: Mapped[list[Any]] = mapped_column(default=list)
    # the agent's landmark-graph nodes, [node_id, step, x_m, y_m] at the world pose of the step that made each
    # (revision 0004); NULL: the agent has none, or the result came before it
    landmarks: Mapped[list[Any] | None]
    lease_id: Mapped[str | None] = mapped_column(String(64))
    sim_worker: Mapped[str | None] = mapped_column(String(256))
    agent_worker: Mapped[str | None] = mapped_column(String(256))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class EpisodeFrame(Base):
    """A first-person frame kept with a result (the job option keep_frames, revision 0004): JPEG, the step it was
    seen at and the agent's waypoint on it. ``jpeg`` is NULL when the job's frame cap (ApiSettings
    frames_max_bytes_per_job) was reached: the frame was dropped, and the episode page says so."""

    __tablename__ = "episode_frames"
    __table_args__ = (UniqueConstraint("task_id", "position"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    job_id: Mapped[int] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"), index=True)
    task_id: Mapped[int] = mapped_column(ForeignKey("episode_tasks.id", ondelete="CASCADE"))
    position: Mapped[int]  # order within the episode
    step: Mapped[int]
    width: Mapped[int]
    height: Mapped[int]
    waypoint: Mapped[list[Any] | None]  # [x, y] in 0..1 of the image; NULL: the agent reported none
    jpeg: Mapped[bytes | None] = mapped_column(LargeBinary)
    n_bytes: Mapped[int] = mapped_column(default=0)  # len(jpeg), summed against the job's cap; 0 when dropped


class Worker(Base):
    """A sim or agent worker seen on the bus (liveliness); `alive` flips off when its token disappears."""

    __tablename__ = "workers"

    id: Mapped[str] = mapped_column(String(256), primary_key=True)
    kind: Mapped[str] = mapped_column(String(16))
    host: Mapped[str | None] = mapped_column(String(256))
    first_seen: Mapped[datetime] = mapped_column(default=utcnow)
    last_seen: Mapped[datetime] = mapped_column(default=utcnow)
    alive: Mapped[bool] = mapped_column(Boolean, default=True)


class Intervention(Base):
    """A human (or simulated-human) nudge toward or away from a landmark node, delivered to the episode's run."""

    __tablename__ = "interventions"
    __table_args__ = (Index("ix_interventions_job_episode", "job_id", "episode_key"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    job_id: Mapped[int] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"))
    episode_key: Mapped[str] = mapped_column(String(256))
    node_id: Mapped[int]
    kind: Mapped[str] = mapped_column(String(16))
    source: Mapped[str] = mapped_column(String(16))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    delivered: Mapped[bool] = mapped_column(Boolean, default=False)
    delivered_at: Mapped[datetime | None]


class User(Base):
    """A holder of an api token (revision 0006). Only a salted KDF hash of the token's secret is stored
    (api/auth.py); ``token_id``, the public part of the token, finds the row. ``legacy``: the user of the api token
    of before users (<data_dir>/api_token or FEUDALNAV_API_TOKEN), whose hash the api keeps equal to that token."""

    __tablename__ = "users"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    name: Mapped[str] = mapped_column(String(64), unique=True)
    role: Mapped[str] = mapped_column(String(16))  # one of ROLES
    token_id: Mapped[str] = mapped_column(String(32), unique=True)
    token_hash: Mapped[str] = mapped_column(String(256))  # "scrypt$n$r$p$salt_hex$hash_hex"
    legacy: Mapped[bool] = mapped_column(Boolean, default=False)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    rotated_at: Mapped[datetime | None]
    revoked_at: Mapped[datetime | None]


class AuditEntry(Base):
    """One mutation of the service (revision 0006): who did what to which object, when; never changed."""

    __tablename__ = "audit"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    at: Mapped[datetime] = mapped_column(default=utcnow, index=True)
    actor: Mapped[str] = mapped_column(String(128))
    action: Mapped[str] = mapped_column(String(32), index=True)  # one of AUDIT_ACTIONS
    target: Mapped[str] = mapped_column(String(256))  # "job 3", "user alice"
    detail: Mapped[dict[str, Any]] = mapped_column(default=dict)

"""The one definition of every state and kind name the service stores and sends.

Each is a StrEnum, so a member is the plain string the database column and the JSON hold ("queued" ==
TaskState.QUEUED): the models store them, the REST schemas validate against them, the scheduler compares with
them, and a misspelt name is an AttributeError instead of a silent mismatch. The tuples are the same names as
plain strings, for messages that list the allowed values.
"""

from __future__ import annotations

from enum import StrEnum


class JobState(StrEnum):
    QUEUED = "queued"
    RUNNING = "running"
    DONE = "done"
    CANCELLED = "cancelled"
    FAILED = "failed"


class TaskState(StrEnum):
    """The state of one episode of a job (an EpisodeTask; "leased" while a sim worker runs it)."""

    QUEUED = "queued"
    LEASED = "leased"
    DONE = "done"
    FAILED = "failed"
    CANCELLED = "cancelled"


class HfMode(StrEnum):
    """A job's human-feedback mode."""

    NONE = "none"
    SIMULATED = "simulated"
    HUMAN = "human"


class WorkerKind(StrEnum):
    SIM = "sim"
    AGENT = "agent"


class InterventionKind(StrEnum):
    TOWARD = "toward"  # explore there again (MPM points removed)
    AWAY = "away"  # fill it in


class InterventionSource(StrEnum):
    HUMAN = "human"
    SIMULATED = "simulated"


class Role(StrEnum):
    """What a user's token may do (api/auth.py): an admin everything, a submitter submit and steer its own jobs,
    a viewer only read."""

    ADMIN = "admin"
    SUBMITTER = "submitter"
    VIEWER = "viewer"


class AuditAction(StrEnum):
    """The mutations the audit trail records (services.db.models.AuditEntry)."""

    JOB_SUBMITTED = "job.submitted"
    JOB_CANCELLED = "job.cancelled"
    INTERVENTION_SENT = "intervention.sent"
    USER_ADDED = "user.added"
    USER_REVOKED = "user.revoked"
    USER_ROTATED = "user.rotated"


JOB_STATES: tuple[str, ...] = tuple(s.value for s in JobState)
JOB_TERMINAL: tuple[str, ...] = (JobState.DONE.value, JobState.CANCELLED.value, JobState.FAILED.value)
JOB_ACTIVE: tuple[str, ...] = (JobState.QUEUED.value, JobState.RUNNING.value)  # jobs that may still lease
TASK_STATES: tuple[str, ...] = tuple(s.value for s in TaskState)
TASK_TERMINAL: tuple[str, ...] = (TaskState.DONE.value, TaskState.FAILED.value, TaskState.CANCELLED.value)
TASK_OPEN: tuple[str, ...] = (TaskState.QUEUED.value, TaskState.LEASED.value)  # not finished yet
HF_MODES: tuple[str, ...] = tuple(s.value for s in HfMode)
WORKER_KINDS: tuple[str, ...] = tuple(s.value for s in WorkerKind)
INTERVENTION_KINDS: tuple[str, ...] = tuple(s.value for s in InterventionKind)
INTERVENTION_SOURCES: tuple[str, ...] = tuple(s.value for s in InterventionSource)
ROLES: tuple[str, ...] = tuple(r.value for r in Role)
AUDIT_ACTIONS: tuple[str, ...] = tuple(a.value for a in AuditAction)

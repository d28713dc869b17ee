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
- Fairness (api.scheduler.fair_share): the next lease goes to the user with the fewest leases in flight, and within
  their jobs to the runnable job served longest ago (higher `priority` first), which is
  round robin between concurrent jobs; the agent worker named is the alive one holding fewest leases.
- A job is done when every episode has a result, failed when every episode is finished and some failed,
  cancelled when cancelled.

The package, one idea a module: records.py (settings, errors, the frozen records), results.py (reported metrics
checked, stored results as rows), base.py (sessions, lock, lease set, shared internals), and the parts of the
life cycle, each a mixin of Scheduler: jobs.py, leases.py, workers.py, catalog.py (which agents, served where),
interventions.py, reads.py.
"""

from __future__ import annotations

from api.episode_selection import SelectionError
from api.scheduler.catalog import CatalogMixin
from api.scheduler.interventions import InterventionsMixin
from api.scheduler.jobs import JobsMixin
from api.scheduler.leases import LeasesMixin
from api.scheduler.reads import ReadsMixin
from api.scheduler.records import (
    AgentListing,
    AgentOffer,
    CurrentLease,
    EpisodeDetail,
    EpisodeInfo,
    EpisodePage,
    FailureAck,
    InterventionListener,
    InterventionNote,
    JobSpec,
    JobStatus,
    LeaseGrant,
    QueueLimit,
    ResultOutcome,
    SchedulerSettings,
    UnknownEpisode,
    UnknownJob,
    WorkerInfo,
    eta_seconds,
)
from api.scheduler.results import RESULT_FIELDS, finite_or_none, parse_metrics, parse_simulated_interventions, result_row, result_rows_of
from api.scheduler.workers import WorkersMixin


class Scheduler(JobsMixin, LeasesMixin, WorkersMixin, CatalogMixin, InterventionsMixin, ReadsMixin):
    """Jobs, leases, workers, interventions and reads over one database; construct with
    `Scheduler(sessions, settings, clock=...)` (api.scheduler.base.SchedulerBase)."""


__all__ = [
    "RESULT_FIELDS",
    "AgentListing",
    "AgentOffer",
    "CurrentLease",
    "EpisodeDetail",
    "EpisodeInfo",
    "EpisodePage",
    "FailureAck",
    "InterventionListener",
    "InterventionNote",
    "JobSpec",
    "JobStatus",
    "LeaseGrant",
    "QueueLimit",
    "ResultOutcome",
    "Scheduler",
    "SchedulerSettings",
    "SelectionError",
    "UnknownEpisode",
    "UnknownJob",
    "WorkerInfo",
    "eta_seconds",
    "finite_or_none",
    "parse_metrics",
    "parse_simulated_interventions",
    "result_row",
    "result_rows_of",
]

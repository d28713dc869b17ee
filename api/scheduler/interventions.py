"""Human (or simulated-human) interventions: stored, handed to listeners (the bus bridge publishes them at once),
and read back as pending until the episode's sim worker got them."""

from __future__ import annotations

import logging

from sqlalchemy import select

from api.audit import record
from api.scheduler.base import SchedulerBase
from api.scheduler.records import InterventionListener, InterventionNote, UnknownEpisode
from services.db.models import INTERVENTION_KINDS, INTERVENTION_SOURCES, EpisodeTask, Intervention
from services.states import AuditAction, InterventionSource, TaskState

log = logging.getLogger("api.scheduler")


class InterventionsMixin(SchedulerBase):
    def add_intervention_listener(self, listener: InterventionListener) -> None:
        """Called (outside the lock) with each new intervention and the episode's current lease id, if any,
        so that the bridge can publish it on the episode's key at once."""
        self._listeners.append(listener)

    def add_intervention(
        self, job_id: int, episode_key: str, node_id: int, kind: str, source: str = InterventionSource.HUMAN,
        actor: str | None = None,
    ) -> InterventionNote:
        """``actor``: the user who sends it, for the audit trail."""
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
            if actor is not None:
                record(s, actor, AuditAction.INTERVENTION_SENT, f"job {job_id}", at=row.created_at,
                       episode_key=episode_key, node_id=int(node_id), kind=kind, intervention=row.id)
            lease_id = task.lease_id if task.state == TaskState.LEASED else None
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

"""The worker registry: sim and agent workers as their liveliness tokens come and go; a vanished worker's leases
go back to the queue."""

from __future__ import annotations

import logging

from sqlalchemy import func, select

from api.scheduler.base import SchedulerBase
from api.scheduler.records import WorkerInfo
from services.db.models import WORKER_KINDS, EpisodeTask, Worker
from services.states import TaskState, WorkerKind

log = logging.getLogger("api.scheduler")


class WorkersMixin(SchedulerBase):
    def worker_alive(self, worker_id: str, kind: str, host: str | None = None) -> None:
        if kind not in WORKER_KINDS:
            raise ValueError(f"kind: must be one of {list(WORKER_KINDS)}, got {kind!r}")
        with self._tx() as s:
            self._touch_worker(s, worker_id, kind, host, self._clock())

    def worker_gone(self, worker_id: str) -> int:
        """The worker's liveliness token vanished: its leases (as sim or agent worker) go back to the queue."""
        with self._tx() as s:
            self._offers.pop(worker_id, None)
            worker = s.get(Worker, worker_id)
            if worker is not None:
                worker.alive = False
                worker.last_seen = self._clock()
            tasks = s.scalars(
                select(EpisodeTask).where(
                    EpisodeTask.state == TaskState.LEASED,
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
                    select(EpisodeTask.sim_worker, func.count()).where(EpisodeTask.state == TaskState.LEASED).group_by(EpisodeTask.sim_worker)
                ).all()
            )
            agents = dict(
                s.execute(
                    select(EpisodeTask.agent_worker, func.count()).where(EpisodeTask.state == TaskState.LEASED).group_by(EpisodeTask.agent_worker)
                ).all()
            )
            return [
                WorkerInfo(w.id, w.kind, w.host, w.first_seen, w.last_seen, w.alive, (sims if w.kind == WorkerKind.SIM else agents).get(w.id, 0))
                for w in s.scalars(select(Worker).order_by(Worker.kind, Worker.id))
            ]

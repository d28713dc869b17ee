"""Workers: the sim and agent workers the api has seen on the bus, alive or gone, and the leases they hold."""

from __future__ import annotations

from fastapi import APIRouter

from api.routes.deps import SchedulerDep
from api.schemas import WorkerOut

router = APIRouter(tags=["workers"])


@router.get("/workers", response_model=list[WorkerOut], summary="Sim and agent workers seen on the bus")
def get_workers(scheduler: SchedulerDep) -> list[WorkerOut]:
    return [WorkerOut.model_validate(w) for w in scheduler.list_workers()]

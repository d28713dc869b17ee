"""Health: what monitoring reads; it reports a failing database as degraded instead of failing itself."""

from __future__ import annotations

from fastapi import APIRouter, Request

from api.routes.deps import SchedulerDep
from api.schemas import HealthOut

router = APIRouter(tags=["health"])


@router.get("/health", response_model=HealthOut, summary="Liveness of the api, its database and bus bridge")
def get_health(request: Request, scheduler: SchedulerDep) -> HealthOut:
    try:
        scheduler.ping()
        database = "ok"
    except Exception as err:  # report, do not raise: this is what monitoring reads
        database = f"error: {type(err).__name__}"
    bridge = request.app.state.bridge
    bridge_state = "none" if not request.app.state.bus_configured else ("running" if bridge is not None else "stopped")
    return HealthOut(status="ok" if database == "ok" else "degraded", database=database, bridge=bridge_state)

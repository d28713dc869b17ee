"""Agents: every agent a job may name, installed beside the api or offered by a live agent worker, with its options."""

from __future__ import annotations

from fastapi import APIRouter

from api.routes.deps import SchedulerDep
from api.schemas import AgentOut
from services.agent_options import option_json

router = APIRouter(tags=["agents"])


@router.get("/agents", response_model=list[AgentOut], summary="Agents a job may name, their options and who serves them",
            description="The agents installed beside the api (entry points of the group `feudalnav.agents`) and those the "
            "live agent workers announce. A job of an agent no live worker serves waits (`waiting_for`).")
def get_agents(scheduler: SchedulerDep) -> list[AgentOut]:
    return [AgentOut(name=a.spec.name, description=a.spec.description, privileged=a.spec.privileged, version=a.spec.version,
                     distribution=a.spec.distribution, installed=a.installed, served_by=list(a.served_by),
                     options=[option_json(o) for o in a.spec.options])  # type: ignore[misc]
            for a in scheduler.agent_listing()]

"""Agents: every agent a job may name, installed beside the api or offered by a live agent worker, with its options;
and the parameters of the simulated partner a job with hf_mode "simulated" may set."""

from __future__ import annotations

from fastapi import APIRouter

from api.routes.deps import SchedulerDep
from api.schemas import AgentOut, OptionOut
from services.agent_options import option_json
from services.partner_options import PARTNER_OPTIONS

router = APIRouter(tags=["agents"])


@router.get("/agents", response_model=list[AgentOut], summary="Agents a job may name, their options and who serves them",
            description="The agents installed beside the api (entry points of the group `feudalnav.agents`) and those the "
            "live agent workers announce. A job of an agent no live worker serves waits (`waiting_for`).")
def get_agents(scheduler: SchedulerDep) -> list[AgentOut]:
    return [AgentOut(name=a.spec.name, description=a.spec.description, privileged=a.spec.privileged, version=a.spec.version,
                     distribution=a.spec.distribution, installed=a.installed, served_by=list(a.served_by),
                     options=[option_json(o) for o in a.spec.options])  # type: ignore[misc]
            for a in scheduler.agent_listing()]


@router.get("/partner", response_model=list[OptionOut], summary="The simulated partner's parameters",
            description="What a job with hf_mode `simulated` may set in its `partner` field (POST /jobs refuses anything "
            "else with 422), with each parameter's default.")
def get_partner() -> list[OptionOut]:
    return [OptionOut(**option_json(o)) for o in PARTNER_OPTIONS]

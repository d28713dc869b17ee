"""Interventions: a human partner points the running agent toward or away from a node of its landmark graph."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request

from api.routes.deps import BODY_ERRORS, JobId, SchedulerDep, UserDep, error, live_view, require_steer
from api.schemas import ErrorOut, InterventionIn, InterventionOut
from services.states import HfMode

router = APIRouter(tags=["interventions"])


@router.post(
    "/jobs/{job_id}/interventions",
    response_model=InterventionOut,
    status_code=201,
    responses={**BODY_ERRORS, 409: {"model": ErrorOut, "description": "the job takes no human feedback"}},
    summary="Send a human intervention",
    description="Points the running agent toward or away from a landmark node; delivered on the episode's key. "
    "The job's owner or an admin only.",
)
def post_intervention(job_id: JobId, body: InterventionIn, request: Request, scheduler: SchedulerDep, user: UserDep) -> Any:
    job = scheduler.job_status(job_id)
    require_steer(user, job_id, job.owner, "send interventions to its episodes")
    if job.hf_mode == HfMode.NONE:
        return error(409, "hf_mode", f"job {job_id} was submitted with hf_mode 'none' and takes no interventions")
    got = live_view(request, scheduler.current_lease(job_id=job_id, episode_key=body.episode_key).lease_id)
    nodes = sorted(int(n[0]) for n in got[1].landmarks) if got is not None else []
    # the partner sees the graph: a node it does not hold is a mistake to name at once. An empty graph (the agent
    # has none, or none yet) cannot judge a node: the intervention goes to the agent, which refuses it or not
    if nodes and body.node_id not in nodes:
        return error(422, "node_id", f"node {body.node_id} is not in the agent's landmark graph (it holds {nodes})")
    note = scheduler.add_intervention(job_id, body.episode_key, body.node_id, body.kind, body.source, actor=user.name)
    return InterventionOut.model_validate(note)

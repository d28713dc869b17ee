"""Episodes: a job's episodes (paged), one episode in full, and the live view of a running human-feedback one."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Query, Request

from api.read_cache import belongs_to_job, settled
from api.routes.deps import ERRORS, EpisodeId, JobId, Offset, SchedulerDep, error, live_view
from api.scheduler import finite_or_none
from api.schemas import (
    EpisodeDetailOut,
    EpisodeOut,
    EpisodePageOut,
    ErrorOut,
    InterventionOut,
    LandmarkOut,
    LiveViewOut,
    TaskState,
)
from services.states import TASK_TERMINAL, HfMode

router = APIRouter(tags=["episodes"])


@router.get(
    "/jobs/{job_id}/episodes",
    response_model=EpisodePageOut,
    responses=ERRORS,
    summary="A job's episodes, paged",
    description="In job order; `next_offset` gives the next page.",
)
def get_episodes(
    job_id: JobId,
    scheduler: SchedulerDep,
    state: Annotated[TaskState | None, Query(description="only episodes in this state")] = None,
    limit: Annotated[int, Query(ge=1, le=1000)] = 50,
    offset: Offset = 0,
) -> EpisodePageOut:
    page = scheduler.list_episodes(job_id, state, limit, offset)
    return EpisodePageOut(
        items=[EpisodeOut.model_validate(i) for i in page.items],
        total=page.total,
        limit=page.limit,
        offset=page.offset,
        next_offset=page.next_offset,
    )


@router.get(
    "/episodes/{episode_id}",
    response_model=EpisodeDetailOut,
    responses=ERRORS,
    summary="One episode: record, state, metrics and trajectory",
)
def get_episode(episode_id: EpisodeId, scheduler: SchedulerDep, request: Request) -> EpisodeDetailOut:
    detail = scheduler.episode_detail(episode_id)
    belongs_to_job(request, detail.info.job_id)  # reads its job's rows only: cached across other jobs' writes
    settled(request, detail.info.state in TASK_TERMINAL)
    metrics = None
    if detail.metrics:
        metrics = {k: finite_or_none(v) if isinstance(v, float) else v for k, v in detail.metrics.items()}
    return EpisodeDetailOut(
        episode=EpisodeOut.model_validate(detail.info),
        record=detail.record,
        metrics=metrics,
        trajectory=detail.trajectory,
        goal_trace=detail.goal_trace,
        interventions=[InterventionOut.model_validate(n) for n in detail.interventions],
        landmarks=detail.landmarks,
        frames=[{"step": f.step, "width": f.width, "height": f.height, "waypoint": f.waypoint, "dropped": f.jpeg is None}
                for f in detail.frames],
    )


@router.get(
    "/episodes/{episode_id}/live",
    response_model=LiveViewOut,
    responses={**ERRORS, 409: {"model": ErrorOut, "description": "the episode is not running with a human partner"}},
    summary="What the human partner sees of a running episode",
    description="For a job with hf_mode 'human': the newest first-person view, the goal image and the agent's "
                "landmark graph (the node ids POST /jobs/{id}/interventions takes). 409 while the episode does "
                "not run (queued or ended) or its job takes no human; 404 until its sim worker sent a first view.",
)
def get_live(episode_id: EpisodeId, request: Request, scheduler: SchedulerDep) -> Any:
    current = scheduler.current_lease(episode_id)
    if current.hf_mode != HfMode.HUMAN:
        return error(409, None, f"episode {episode_id} belongs to a job with hf_mode {current.hf_mode!r}; only 'human' jobs have a live view")
    if current.lease_id is None:
        return error(409, None, f"episode {episode_id} is not running now (queued, or ended: see GET /episodes/{episode_id})")
    got = live_view(request, current.lease_id)
    if got is None:
        return error(404, None, f"episode {episode_id} is running but its sim worker has sent no live view yet")
    age, view = got
    return LiveViewOut(
        episode_id=episode_id, job_id=current.job_id, episode_key=current.episode_key, step_index=view.step_index,
        age_s=age, landmarks=[LandmarkOut(node_id=int(n[0]), x_m=n[1], y_m=n[2]) for n in view.landmarks],
        current_node=view.landmark_current, view_jpeg=view.view_jpeg, goal_jpeg=view.goal_jpeg,
        goal_confidence=view.goal_confidence,
    )

"""Jobs: submit, list, follow, cancel; a job's results as Table 1 (JSON) or one CSV row per episode."""

from __future__ import annotations

import dataclasses
import io
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Query, Request, Response

from api.read_cache import settled
from api.routes.deps import BODY_ERRORS, ERRORS, JobId, Offset, SchedulerDep, UserDep, error, forbidden, require_steer
from api.scheduler import JobSpec, QueueLimit, Scheduler, finite_or_none
from api.schemas import CellOut, Curvature, Difficulty, ErrorOut, JobIn, JobOut, JobState, ResultsOut
from services.metrics import format_table, pooled_goal_auc, summarize
from services.results_csv import write_results_csv
from services.states import JOB_TERMINAL

router = APIRouter(tags=["jobs"])

CurvatureQ = Annotated[list[Curvature] | None, Query(description="only these curvatures")]
DifficultyQ = Annotated[list[Difficulty] | None, Query(description="only these difficulties")]
SceneQ = Annotated[list[str] | None, Query(description="only these scenes")]
QUEUE_LIMIT = {429: {"model": ErrorOut, "description": "the job would bring its user's queued episodes past the api's "
                     "max_queued_episodes_per_user; `message` names the limit"}}
STALE_EPISODES = {409: {"model": ErrorOut, "description": "the selected episode files were made by another episode "
                        "generator version; `message` names the `feudalnav episodes` command that rebuilds them"}}


@router.post(
    "/jobs",
    response_model=JobOut,
    status_code=201,
    responses={**BODY_ERRORS, **STALE_EPISODES, **QUEUE_LIMIT},
    summary="Submit a job",
    description="Stores the job, owned by the token's user (a submitter or an admin), and splits it into one task per "
    "selected episode; workers pick them up, sharing the workers fairly between users. "
    "`variant` is checked against the options its agent declares (services.agents.AgentSpec.options): an unknown option, or a value "
    "of the wrong type or out of range, gets 422 naming the option and the values it accepts.",
)
def post_job(body: JobIn, response: Response, scheduler: SchedulerDep, user: UserDep) -> Any:
    if not user.may_submit:
        raise forbidden(f"user {user.name} is a {user.role}: viewers read results and submit no jobs")
    # SelectionError for an agent neither installed nor offered; OptionError: 422 naming each option at fault
    scheduler.agent_spec(body.agent).check_options(body.variant)
    try:
        job_id = scheduler.create_job(JobSpec(
            owner=user.name,
            agent=body.agent,
            split=body.split,
            variant=body.variant,
            checkpoint=body.checkpoint,
            subset=body.subset,
            curvatures=body.curvatures,
            difficulties=body.difficulties,
            max_episodes=body.max_episodes,
            hf_mode=body.hf_mode,
            seed=body.seed,
            keep_frames=body.keep_frames,
            partner=body.partner,
            priority=body.priority,
            failures_of=body.failures_of,
        ))
    except QueueLimit as err:
        return error(429, None, str(err))
    response.headers["Location"] = f"/jobs/{job_id}"
    return JobOut.model_validate(scheduler.job_status(job_id))


@router.get("/jobs", response_model=list[JobOut], summary="List jobs", description="Newest first.")
def get_jobs(
    scheduler: SchedulerDep,
    state: Annotated[JobState | None, Query(description="only jobs in this state")] = None,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    offset: Offset = 0,
) -> list[JobOut]:
    return [JobOut.model_validate(j) for j in scheduler.list_jobs(state, limit, offset)]


@router.get(
    "/jobs/{job_id}",
    response_model=JobOut,
    responses=ERRORS,
    summary="A job's state and progress",
    description="State, per-state episode counts, progress and an ETA from the rate of finished episodes.",
)
def get_job(job_id: JobId, scheduler: SchedulerDep, request: Request) -> JobOut:
    job = scheduler.job_status(job_id)
    settled(request, job.state in JOB_TERMINAL)
    return JobOut.model_validate(job)


@router.delete(
    "/jobs/{job_id}",
    response_model=JobOut,
    responses=ERRORS,
    summary="Cancel a job",
    description="Queued and running episodes are cancelled (running ones are told to stop); stored results stay. "
    "Its owner or an admin only.",
)
def delete_job(job_id: JobId, scheduler: SchedulerDep, user: UserDep) -> JobOut:
    require_steer(user, job_id, scheduler.job_status(job_id).owner, "cancel it")
    return JobOut.model_validate(scheduler.cancel_job(job_id, actor=user.name))


def _results(
    scheduler: Scheduler, job_id: int, curvature: list[str] | None, difficulty: list[str] | None, scene: list[str] | None
) -> list[dict[str, Any]]:
    return scheduler.result_rows(job_id, curvatures=curvature, difficulties=difficulty, scenes=scene)


def _csv(job_id: int, rows: list[dict[str, Any]]) -> Response:
    buffer = io.StringIO()
    write_results_csv(buffer, rows)
    return Response(
        buffer.getvalue(),
        media_type="text/csv",
        headers={"Content-Disposition": f'attachment; filename="job-{job_id}-results.csv"'},
    )


@router.get(
    "/jobs/{job_id}/results",
    response_model=ResultsOut,
    responses={**ERRORS, 200: {"content": {"text/csv": {}}, "description": "Table 1 JSON, or CSV rows"}},
    summary="A job's results in the Table 1 layout",
    description="Aggregated over the stored results (filterable); `format=csv` gives one row per episode.",
)
def get_results(
    job_id: JobId,
    scheduler: SchedulerDep,
    request: Request,
    curvature: CurvatureQ = None,
    difficulty: DifficultyQ = None,
    scene: SceneQ = None,
    format: Annotated[Literal["json", "csv"], Query(description="json: Table 1; csv: per episode")] = "json",
) -> Any:
    rows = _results(scheduler, job_id, curvature, difficulty, scene)
    if format == "csv":
        return _csv(job_id, rows)
    job = scheduler.job_status(job_id)  # after the rows: a result stored between the two keeps the answer out of the cache
    settled(request, job.state in JOB_TERMINAL)
    table = summarize(rows)
    goal_auc, goal_steps = pooled_goal_auc(rows)
    return ResultsOut(
        job_id=job_id,
        state=job.state,  # type: ignore[arg-type]
        episodes=len(rows),
        filters={"curvature": curvature, "difficulty": difficulty, "scene": scene},  # type: ignore[dict-item]
        table=[CellOut.model_validate(dataclasses.asdict(c)) for c in table],
        goal_auc=finite_or_none(goal_auc),
        goal_steps=goal_steps,
        text=format_table(table, title=f"job {job_id}: {job.agent} on {job.split}", goal_auc=goal_auc),
    )


@router.get(
    "/jobs/{job_id}/results.csv",
    response_class=Response,
    responses={**ERRORS, 200: {"content": {"text/csv": {}}, "description": "one row per episode"}},
    summary="A job's per-episode results as CSV",
)
def get_results_csv(
    job_id: JobId, scheduler: SchedulerDep, curvature: CurvatureQ = None, difficulty: DifficultyQ = None,
    scene: SceneQ = None,
) -> Response:
    return _csv(job_id, _results(scheduler, job_id, curvature, difficulty, scene))

"""The REST api: submit jobs, follow them, read results as Table 1 or CSV, send human interventions.

`create_app` builds the app around a Scheduler (made from the settings when none is given: migrations are
applied first). The app runs without any bus; a bridge (api/bus_bridge.py, built by `bridge_factory`) is
started after the scheduler resumed and stopped on shutdown. Mutating endpoints need
`Authorization: Bearer <token>` (ApiSettings.api_token, else the token file in the data folder).
"""

# No `from __future__ import annotations`: FastAPI reads the route signatures, whose annotations name
# dependencies local to create_app.
import asyncio
import contextlib
import csv
import dataclasses
import hmac
import io
import logging
import math
from collections.abc import AsyncIterator, Callable, Sequence
from typing import Annotated, Any, Literal, Protocol

from fastapi import Depends, FastAPI, HTTPException, Path, Query, Request, status
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from api.dashboard import router as dashboard_router
from api.episode_selection import SelectionError
from api.scheduler import RESULT_FIELDS, JobSpec, Scheduler, UnknownEpisode, UnknownJob
from api.schemas import (
    CellOut,
    Curvature,
    Difficulty,
    EpisodeDetailOut,
    EpisodeOut,
    EpisodePageOut,
    ErrorOut,
    HealthOut,
    InterventionIn,
    InterventionOut,
    JobIn,
    JobOut,
    JobState,
    LandmarkOut,
    LiveViewOut,
    ResultsOut,
    TaskState,
    WorkerOut,
)
from api.settings import ApiSettings, ensure_api_token
from services.db import make_engine, session_factory, upgrade_to_head
from services.metrics import EPISODE_DIAGNOSTIC_COLUMNS, episode_diagnostics, format_table, pooled_goal_auc, summarize

log = logging.getLogger(__name__)

CSV_COLUMNS = ("episode_key", "scene_id", "curvature", "difficulty", *RESULT_FIELDS,
               *(c for c in EPISODE_DIAGNOSTIC_COLUMNS if c not in RESULT_FIELDS), "sim_worker", "agent_worker")


class Bridge(Protocol):
    """What the api needs of a bus bridge: started once the scheduler is ready, stopped at shutdown."""

    def start(self) -> None: ...
    def stop(self) -> None: ...


BridgeFactory = Callable[[Scheduler, ApiSettings], Bridge]
Hook = Callable[[FastAPI], None]


def build_scheduler(settings: ApiSettings) -> Scheduler:
    """Migrate the configured database to the current schema and open a scheduler on it."""
    engine = make_engine(settings.resolved_database_url)
    upgrade_to_head(engine)
    return Scheduler(session_factory(engine), settings)


def _error(status_code: int, field: str | None, message: str) -> JSONResponse:
    detail: Any = [{"loc": ["body", field], "msg": message, "type": "value_error"}] if field else message
    return JSONResponse({"detail": detail, "message": f"{field}: {message}" if field else message}, status_code=status_code)


def _validation_message(errors: Sequence[Any]) -> str:
    parts = []
    for err in errors:
        loc = [str(p) for p in err.get("loc", ()) if p not in ("body", "query", "path")]
        parts.append(f"{'.'.join(loc) or 'request'}: {err.get('msg', 'invalid')}")
    return "; ".join(parts)


def create_app(
    settings: ApiSettings,
    scheduler: Scheduler | None = None,
    *,
    bridge_factory: BridgeFactory | None = None,
    on_startup: Sequence[Hook] = (),
    on_shutdown: Sequence[Hook] = (),
    resume_on_start: bool = True,
) -> FastAPI:
    """The api app. `on_startup` hooks run after the scheduler resumed and before the bridge starts."""
    owned_engine = None
    if scheduler is None:
        owned_engine = make_engine(settings.resolved_database_url)
        upgrade_to_head(owned_engine)
        scheduler = Scheduler(session_factory(owned_engine), settings)
    token, token_file = ensure_api_token(settings)
    if token_file is not None:
        log.info("api token: %s", token_file)

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        if resume_on_start:
            await asyncio.to_thread(scheduler.resume)
        for hook in on_startup:
            hook(app)
        bridge = bridge_factory(scheduler, settings) if bridge_factory is not None else None
        if bridge is not None:
            await asyncio.to_thread(bridge.start)
        app.state.bridge = bridge
        sweeper = asyncio.create_task(_sweep_expired_leases(scheduler, settings.lease_check_interval_s))
        try:
            yield
        finally:
            sweeper.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await sweeper
            if bridge is not None:
                await asyncio.to_thread(bridge.stop)
                app.state.bridge = None
            for hook in on_shutdown:
                hook(app)
            if owned_engine is not None:
                owned_engine.dispose()

    app = FastAPI(
        title="feudalnav",
        version="0.1.0",
        description=(
            "Distributed evaluation of FeudalNav image-goal navigation agents. Submit a job (an agent x a set "
            "of episodes), follow its progress, read its results in the paper's Table 1 layout or as CSV. "
            "Mutating endpoints need `Authorization: Bearer <token>`."
        ),
        lifespan=lifespan,
    )
    app.state.settings = settings
    app.state.scheduler = scheduler
    app.state.bridge = None
    app.state.api_token_file = token_file

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = jsonable_encoder(exc.errors())
        return JSONResponse({"detail": errors, "message": _validation_message(errors)}, status_code=422)

    @app.exception_handler(SelectionError)
    async def _bad_selection(request: Request, exc: SelectionError) -> JSONResponse:
        return _error(exc.status_code, exc.field, exc.message)  # 422, or 409 for episode files to rebuild

    @app.exception_handler(UnknownJob)
    async def _no_job(request: Request, exc: UnknownJob) -> JSONResponse:
        return _error(404, None, str(exc))

    @app.exception_handler(UnknownEpisode)
    async def _no_episode(request: Request, exc: UnknownEpisode) -> JSONResponse:
        return _error(404, None, str(exc))

    bearer = HTTPBearer(auto_error=False, description="the api token (see ApiSettings.api_token)")

    def require_token(credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)]) -> None:
        if credentials is None:
            raise HTTPException(
                status.HTTP_401_UNAUTHORIZED,
                "missing bearer token: send 'Authorization: Bearer <token>'",
                headers={"WWW-Authenticate": "Bearer"},
            )
        if not hmac.compare_digest(credentials.credentials.encode(), token.encode()):
            raise HTTPException(status.HTTP_403_FORBIDDEN, "wrong bearer token")

    auth = [Depends(require_token)]
    errors: dict[int | str, dict[str, Any]] = {
        401: {"description": "missing bearer token"},
        403: {"description": "wrong bearer token"},
        404: {"model": ErrorOut, "description": "no such job"},
        422: {"model": ErrorOut, "description": "invalid input; `message` names the field"},
    }
    JobId = Annotated[int, Path(ge=1, description="job id")]

    @app.post(
        "/jobs",
        response_model=JobOut,
        status_code=201,
        dependencies=auth,
        responses={**errors, 409: {"model": ErrorOut, "description": "the selected episode files were made by another "
                                   "episode generator version; `message` names the `feudalnav episodes` command that "
                                   "rebuilds them"}},
        summary="Submit a job",
        description="Stores the job and splits it into one task per selected episode; workers pick them up.",
    )
    def post_job(body: JobIn, response: Response) -> JobOut:
        job_id = scheduler.create_job(
            JobSpec(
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
                priority=body.priority,
                failures_of=body.failures_of,
            )
        )
        response.headers["Location"] = f"/jobs/{job_id}"
        return JobOut.model_validate(scheduler.job_status(job_id))

    @app.get("/jobs", response_model=list[JobOut], summary="List jobs", description="Newest first.")
    def get_jobs(
        state: Annotated[JobState | None, Query(description="only jobs in this state")] = None,
        limit: Annotated[int, Query(ge=1, le=1000)] = 100,
        offset: Annotated[int, Query(ge=0)] = 0,
    ) -> list[JobOut]:
        return [JobOut.model_validate(j) for j in scheduler.list_jobs(state, limit, offset)]

    @app.get(
        "/jobs/{job_id}",
        response_model=JobOut,
        responses=errors,
        summary="A job's state and progress",
        description="State, per-state episode counts, progress and an ETA from the rate of finished episodes.",
    )
    def get_job(job_id: JobId) -> JobOut:
        return JobOut.model_validate(scheduler.job_status(job_id))

    @app.delete(
        "/jobs/{job_id}",
        response_model=JobOut,
        dependencies=auth,
        responses=errors,
        summary="Cancel a job",
        description="Queued and running episodes are cancelled (running ones are told to stop); stored results stay.",
    )
    def delete_job(job_id: JobId) -> JobOut:
        return JobOut.model_validate(scheduler.cancel_job(job_id))

    def _results(
        job_id: int, curvature: list[str] | None, difficulty: list[str] | None, scene: list[str] | None
    ) -> list[dict[str, Any]]:
        return scheduler.result_rows(job_id, curvatures=curvature, difficulties=difficulty, scenes=scene)

    def _csv(job_id: int, rows: list[dict[str, Any]]) -> Response:
        buffer = io.StringIO()
        writer = csv.DictWriter(buffer, fieldnames=CSV_COLUMNS, extrasaction="ignore", lineterminator="\n")
        writer.writeheader()
        writer.writerows({**row, **episode_diagnostics(row)} for row in rows)
        return Response(
            buffer.getvalue(),
            media_type="text/csv",
            headers={"Content-Disposition": f'attachment; filename="job-{job_id}-results.csv"'},
        )

    CurvatureQ = Annotated[list[Curvature] | None, Query(description="only these curvatures")]
    DifficultyQ = Annotated[list[Difficulty] | None, Query(description="only these difficulties")]
    SceneQ = Annotated[list[str] | None, Query(description="only these scenes")]

    @app.get(
        "/jobs/{job_id}/results",
        response_model=ResultsOut,
        responses={**errors, 200: {"content": {"text/csv": {}}, "description": "Table 1 JSON, or CSV rows"}},
        summary="A job's results in the Table 1 layout",
        description="Aggregated over the stored results (filterable); `format=csv` gives one row per episode.",
    )
    def get_results(
        job_id: JobId,
        curvature: CurvatureQ = None,
        difficulty: DifficultyQ = None,
        scene: SceneQ = None,
        format: Annotated[Literal["json", "csv"], Query(description="json: Table 1; csv: per episode")] = "json",
    ) -> Any:
        rows = _results(job_id, curvature, difficulty, scene)
        if format == "csv":
            return _csv(job_id, rows)
        job = scheduler.job_status(job_id)
        table = summarize(rows)
        goal_auc, goal_steps = pooled_goal_auc(rows)
        return ResultsOut(
            job_id=job_id,
            state=job.state,  # type: ignore[arg-type]
            episodes=len(rows),
            filters={"curvature": curvature, "difficulty": difficulty, "scene": scene},  # type: ignore[dict-item]
            table=[CellOut.model_validate(dataclasses.asdict(c)) for c in table],
            goal_auc=_json_float(goal_auc),
            goal_steps=goal_steps,
            text=format_table(table, title=f"job {job_id}: {job.agent} on {job.split}", goal_auc=goal_auc),
        )

    @app.get(
        "/jobs/{job_id}/results.csv",
        response_class=Response,
        responses={**errors, 200: {"content": {"text/csv": {}}, "description": "one row per episode"}},
        summary="A job's per-episode results as CSV",
    )
    def get_results_csv(
        job_id: JobId, curvature: CurvatureQ = None, difficulty: DifficultyQ = None, scene: SceneQ = None
    ) -> Response:
        return _csv(job_id, _results(job_id, curvature, difficulty, scene))

    @app.get(
        "/jobs/{job_id}/episodes",
        response_model=EpisodePageOut,
        responses=errors,
        summary="A job's episodes, paged",
        description="In job order; `next_offset` gives the next page.",
    )
    def get_episodes(
        job_id: JobId,
        state: Annotated[TaskState | None, Query(description="only episodes in this state")] = None,
        limit: Annotated[int, Query(ge=1, le=1000)] = 50,
        offset: Annotated[int, Query(ge=0)] = 0,
    ) -> EpisodePageOut:
        page = scheduler.list_episodes(job_id, state, limit, offset)
        return EpisodePageOut(
            items=[EpisodeOut.model_validate(i) for i in page.items],
            total=page.total,
            limit=page.limit,
            offset=page.offset,
            next_offset=page.next_offset,
        )

    @app.get(
        "/episodes/{episode_id}",
        response_model=EpisodeDetailOut,
        responses=errors,
        summary="One episode: record, state, metrics and trajectory",
    )
    def get_episode(episode_id: Annotated[int, Path(ge=1)]) -> EpisodeDetailOut:
        detail = scheduler.episode_detail(episode_id)
        return EpisodeDetailOut(
            episode=EpisodeOut.model_validate(detail.info),
            record=detail.record,
            metrics={k: _json_float(v) if isinstance(v, float) else v for k, v in detail.metrics.items()} if detail.metrics else None,
            trajectory=detail.trajectory,
            goal_trace=detail.goal_trace,
            interventions=[InterventionOut.model_validate(n) for n in detail.interventions],
        )

    def live_view(lease_id: str | None) -> Any:
        """The bridge's newest (age, LiveView) of a running lease; None without a lease, a bridge or a view."""
        bridge = app.state.bridge
        return bridge.live_view(lease_id) if lease_id and bridge is not None and hasattr(bridge, "live_view") else None

    @app.get(
        "/episodes/{episode_id}/live",
        response_model=LiveViewOut,
        responses={**errors, 409: {"model": ErrorOut, "description": "the episode is not running with a human partner"}},
        summary="What the human partner sees of a running episode",
        description="For a job with hf_mode 'human': the newest first-person view, the goal image and the agent's "
                    "landmark graph (the node ids POST /jobs/{id}/interventions takes). 409 while the episode does "
                    "not run (queued or ended) or its job takes no human; 404 until its sim worker sent a first view.",
    )
    def get_live(episode_id: Annotated[int, Path(ge=1)]) -> Any:
        current = scheduler.current_lease(episode_id)
        if current.hf_mode != "human":
            return _error(409, None, f"episode {episode_id} belongs to a job with hf_mode {current.hf_mode!r}; only 'human' jobs have a live view")
        if current.lease_id is None:
            return _error(409, None, f"episode {episode_id} is not running now (queued, or ended: see GET /episodes/{episode_id})")
        got = live_view(current.lease_id)
        if got is None:
            return _error(404, None, f"episode {episode_id} is running but its sim worker has sent no live view yet")
        age, view = got
        return LiveViewOut(
            episode_id=episode_id, job_id=current.job_id, episode_key=current.episode_key, step_index=view.step_index,
            age_s=age, landmarks=[LandmarkOut(node_id=int(n[0]), x_m=n[1], y_m=n[2]) for n in view.landmarks],
            current_node=view.landmark_current, view_jpeg=view.view_jpeg, goal_jpeg=view.goal_jpeg,
        )

    @app.post(
        "/jobs/{job_id}/interventions",
        response_model=InterventionOut,
        status_code=201,
        dependencies=auth,
        responses={**errors, 409: {"model": ErrorOut, "description": "the job takes no human feedback"}},
        summary="Send a human intervention",
        description="Points the running agent toward or away from a landmark node; delivered on the episode's key.",
    )
    def post_intervention(job_id: JobId, body: InterventionIn) -> Any:
        if scheduler.job_status(job_id).hf_mode == "none":
            return _error(409, "hf_mode", f"job {job_id} was submitted with hf_mode 'none' and takes no interventions")
        got = live_view(scheduler.current_lease(job_id=job_id, episode_key=body.episode_key).lease_id)
        nodes = sorted(int(n[0]) for n in got[1].landmarks) if got is not None else []
        # the partner sees the graph: a node it does not hold is a mistake to name at once. An empty graph (the agent
        # has none, or none yet) cannot judge a node: the intervention goes to the agent, which refuses it or not
        if nodes:
            if body.node_id not in nodes:
                return _error(422, "node_id", f"node {body.node_id} is not in the agent's landmark graph (it holds {nodes})")
        note = scheduler.add_intervention(job_id, body.episode_key, body.node_id, body.kind, body.source)
        return InterventionOut.model_validate(note)

    @app.get("/workers", response_model=list[WorkerOut], summary="Sim and agent workers seen on the bus")
    def get_workers() -> list[WorkerOut]:
        return [WorkerOut.model_validate(w) for w in scheduler.list_workers()]

    @app.get("/health", response_model=HealthOut, summary="Liveness of the api, its database and bus bridge")
    def get_health() -> HealthOut:
        try:
            scheduler.ping()
            database = "ok"
        except Exception as err:  # report, do not raise: this is what monitoring reads
            database = f"error: {type(err).__name__}"
        bridge = app.state.bridge
        bridge_state = "none" if bridge_factory is None else ("running" if bridge is not None else "stopped")
        return HealthOut(status="ok" if database == "ok" else "degraded", database=database, bridge=bridge_state)

    app.include_router(dashboard_router(scheduler))
    return app


def _json_float(value: float) -> float | None:
    return value if math.isfinite(value) else None  # JSON has no inf/NaN: an unreachable goal reads null


async def _sweep_expired_leases(scheduler: Scheduler, interval_s: float) -> None:
    while True:
        await asyncio.sleep(interval_s)
        try:
            expired = await asyncio.to_thread(scheduler.expire_leases)
            if expired:
                log.info("%d leases timed out and went back to the queue", expired)
        except Exception:  # keep sweeping: a transient database error must not end the loop
            log.exception("expiring leases failed")


def serve(settings: ApiSettings, bridge_factory: BridgeFactory | None = None) -> None:
    """Run the api under uvicorn until interrupted."""
    import uvicorn

    app = create_app(settings, bridge_factory=bridge_factory)
    uvicorn.run(app, host=settings.host, port=settings.port, log_level=settings.log_level.lower())

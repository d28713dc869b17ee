"""The REST api: submit jobs, follow them, read results as Table 1 or CSV, send human interventions.

`create_app` builds the app around a Scheduler (made from the settings when none is given: migrations are
applied first). The app runs without any bus; a bridge (api/bus_bridge.py, built by `bridge_factory`) is
started after the scheduler resumed and stopped on shutdown. The routes are in api/routes/, one APIRouter
module per resource; the dashboard's router is api/dashboard's. Mutating endpoints need
`Authorization: Bearer <token>` (ApiSettings.api_token, else the token file in the data folder).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import AsyncIterator, Callable, Sequence
from typing import Any, Protocol

from fastapi import FastAPI, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from api.auth import Authenticator
from api.dashboard import router as dashboard_router
from api.episode_selection import SelectionError
from api.read_cache import ReadCache, WriteCounter
from api.routes import ROUTERS
from api.routes.deps import error, option_error
from api.scheduler import Scheduler, UnknownEpisode, UnknownJob
from api.settings import ApiSettings, ensure_api_token
from api.users import sync_legacy_admin
from services.agent_options import OptionError
from services.db import make_engine, session_factory, upgrade_to_head

log = logging.getLogger(__name__)


class Bridge(Protocol):
    """What the api needs of a bus bridge: started once the scheduler is ready, stopped at shutdown."""

    def start(self) -> None: ...
    def stop(self) -> None: ...


BridgeFactory = Callable[[Scheduler, ApiSettings], Bridge]
Hook = Callable[[FastAPI], None]


def _validation_message(errors: Sequence[Any]) -> str:
    parts = []
    for err in errors:
        loc = [str(p) for p in err.get("loc", ()) if p not in ("body", "query", "path")]
        parts.append(f"{'.'.join(loc) or 'request'}: {err.get('msg', 'invalid')}")
    return "; ".join(parts)


def _install_error_handlers(app: FastAPI) -> None:
    """Every error reply carries a one-line `message` naming the field at fault (api.schemas.ErrorOut)."""

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = jsonable_encoder(exc.errors())
        return JSONResponse({"detail": errors, "message": _validation_message(errors)}, status_code=422)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        # 401/403 from the token check, 400 for a body that is not UTF-8, 404/405 of the router: `message` too
        reply = error(exc.status_code, None, str(exc.detail))
        reply.headers.update(exc.headers or {})
        return reply

    @app.exception_handler(SelectionError)
    async def _bad_selection(request: Request, exc: SelectionError) -> JSONResponse:
        return error(exc.status_code, exc.field, exc.message)  # 422, or 409 for episode files to rebuild

    @app.exception_handler(OptionError)
    async def _bad_options(request: Request, exc: OptionError) -> JSONResponse:
        return option_error(exc)

    @app.exception_handler(UnknownJob)
    async def _no_job(request: Request, exc: UnknownJob) -> JSONResponse:
        return error(404, None, str(exc))

    @app.exception_handler(UnknownEpisode)
    async def _no_episode(request: Request, exc: UnknownEpisode) -> JSONResponse:
        return error(404, None, str(exc))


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
    auth = Authenticator(scheduler.sessions, token, sync_legacy_admin(scheduler.sessions, token))
    sched = scheduler  # bound for the lifespan below

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        if resume_on_start:
            await asyncio.to_thread(sched.resume)
        for hook in on_startup:
            hook(app)
        bridge = bridge_factory(sched, settings) if bridge_factory is not None else None
        if bridge is not None:
            await asyncio.to_thread(bridge.start)
        app.state.bridge = bridge
        sweeper = asyncio.create_task(_sweep_expired_leases(sched, settings.lease_check_interval_s))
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
        version="0.3.0",  # 0.3.0: a job's `partner` and GET /partner; 0.2.0: users (a wrong token is 401, 403 is a refusal by role or owner), owner, GET /me, GET /audit
        description=(
            "Distributed evaluation of FeudalNav image-goal navigation agents. Submit a job (an agent x a set "
            "of episodes), follow its progress, read its results in the paper's Table 1 layout or as CSV. "
            "Mutating endpoints need `Authorization: Bearer <token>`: a user's token (`feudalnav users add`), or the api "
            "token of the first admin. Reads need none."
        ),
        lifespan=lifespan,
    )
    # what the route modules read (api/routes/deps.py)
    app.state.settings = settings
    app.state.scheduler = scheduler
    app.state.bridge = None
    app.state.bus_configured = bridge_factory is not None
    app.state.api_token = token
    app.state.auth = auth
    app.state.api_token_file = token_file
    _install_error_handlers(app)
    for router in ROUTERS:
        app.include_router(router)
    app.include_router(dashboard_router(scheduler))
    writes = WriteCounter()
    writes.watch(scheduler.engine, scheduler.sessions)
    app.add_middleware(ReadCache, counter=writes, max_age_s=settings.read_cache_s, lag_s=settings.read_cache_lag_s)
    return app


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
    uvicorn.run(app, host=settings.host, port=settings.port, log_level=settings.log_level.lower(),
                access_log=settings.access_log)

"""What the route modules share: the scheduler and bridge of the app, the user of the bearer token and what it may
do, error replies."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import Depends, HTTPException, Path, Query, Request, status
from fastapi.responses import JSONResponse
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from api.auth import InvalidToken, Principal
from api.scheduler import Scheduler
from api.schemas import DB_INT_MAX, ErrorOut
from services.agent_options import OptionError
from services.states import Role

bearer = HTTPBearer(auto_error=False, description="a user's token (`feudalnav users add`), or the api token of the first admin")


def get_scheduler(request: Request) -> Scheduler:
    return request.app.state.scheduler  # type: ignore[no-any-return]


def current_user(
    request: Request, credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)]
) -> Principal:
    """The user whose bearer token came with the request: 401 without one, or with one that is unknown, revoked or
    rotated (api/auth.py)."""
    if credentials is None:
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            "missing bearer token: send 'Authorization: Bearer <token>'",
            headers={"WWW-Authenticate": "Bearer"},
        )
    try:
        return request.app.state.auth.principal(credentials.credentials)  # type: ignore[no-any-return]
    except InvalidToken as err:
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, f"invalid bearer token: {err}",
                            headers={"WWW-Authenticate": 'Bearer error="invalid_token"'}) from None


def forbidden(message: str) -> HTTPException:
    """403: the token is good, its user may not do this; ``message`` says why."""
    return HTTPException(status.HTTP_403_FORBIDDEN, message)


def require_steer(user: Principal, job_id: int, owner: str | None, what: str) -> None:
    """403 unless ``user`` owns the job or is an admin; ``what``: the action refused, e.g. "cancel it"."""
    if not user.may_steer(owner):
        why = "viewers submit and steer no jobs" if user.role == Role.VIEWER else f"only its owner or an admin may {what}"
        raise forbidden(f"user {user.name} ({user.role}) may not {what}: job {job_id} is {owner or 'nobody'}'s; {why}")


def live_view(request: Request, lease_id: str | None) -> Any:
    """The bridge's newest (age, LiveView) of a running lease; None without a lease, a bridge or a view."""
    bridge = request.app.state.bridge
    return bridge.live_view(lease_id) if lease_id and bridge is not None and hasattr(bridge, "live_view") else None


def error(status_code: int, field: str | None, message: str) -> JSONResponse:
    """An error reply whose `message` names the field at fault (the shape of FastAPI's validation errors)."""
    detail: Any = [{"loc": ["body", field], "msg": message, "type": "value_error"}] if field else message
    return JSONResponse({"detail": detail, "message": f"{field}: {message}" if field else message}, status_code=status_code)


def option_error(exc: OptionError) -> JSONResponse:
    """422 for job options the agent (or the simulated partner) cannot be built with: one detail per option, at
    body.variant.<option> (body.partner.<parameter>)."""
    detail = [{"loc": ["body", exc.field, name], "msg": why, "type": "value_error"} for name, why in exc.problems.items()]
    message = f"agent {exc.agent}: {exc}" if exc.field == "variant" else str(exc)  # "partner.<parameter>: why"
    return JSONResponse({"detail": detail, "message": message}, status_code=422)


SchedulerDep = Annotated[Scheduler, Depends(get_scheduler)]
UserDep = Annotated[Principal, Depends(current_user)]
JobId = Annotated[int, Path(ge=1, le=DB_INT_MAX, description="job id")]
EpisodeId = Annotated[int, Path(ge=1, le=DB_INT_MAX, description="episode id")]
Offset = Annotated[int, Query(ge=0, le=DB_INT_MAX, description="skip this many")]
ERRORS: dict[int | str, dict[str, Any]] = {
    401: {"model": ErrorOut, "description": "missing bearer token, or one that is unknown, revoked or rotated"},
    403: {"model": ErrorOut, "description": "the token's user may not do this (its role, or another user's job); `message` says why"},
    404: {"model": ErrorOut, "description": "no such job"},
    422: {"model": ErrorOut, "description": "invalid input; `message` names the field"},
}
# operations with a JSON body: one that is not JSON text at all (bytes that are not UTF-8) gets 400
BODY_ERRORS: dict[int | str, dict[str, Any]] = {
    **ERRORS, 400: {"model": ErrorOut, "description": "the body could not be read (not UTF-8 JSON text)"},
}

"""What the route modules share: the scheduler and bridge of the app, the bearer-token check, error replies."""

from __future__ import annotations

import hmac
from typing import Annotated, Any

from fastapi import Depends, HTTPException, Path, Query, Request, status
from fastapi.responses import JSONResponse
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from api.scheduler import Scheduler
from api.schemas import DB_INT_MAX, ErrorOut
from services.agent_options import OptionError

bearer = HTTPBearer(auto_error=False, description="the api token (see ApiSettings.api_token)")


def get_scheduler(request: Request) -> Scheduler:
    return request.app.state.scheduler  # type: ignore[no-any-return]


def require_token(
    request: Request, credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)]
) -> None:
    """Mutating endpoints: 401 without a bearer token, 403 with another than the api's."""
    if credentials is None:
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            "missing bearer token: send 'Authorization: Bearer <token>'",
            headers={"WWW-Authenticate": "Bearer"},
        )
    token: str = request.app.state.api_token
    if not hmac.compare_digest(credentials.credentials.encode(), token.encode()):
        raise HTTPException(status.HTTP_403_FORBIDDEN, "wrong bearer token")


def live_view(request: Request, lease_id: str | None) -> Any:
    """The bridge's newest (age, LiveView) of a running lease; None without a lease, a bridge or a view."""
    bridge = request.app.state.bridge
    return bridge.live_view(lease_id) if lease_id and bridge is not None and hasattr(bridge, "live_view") else None


def error(status_code: int, field: str | None, message: str) -> JSONResponse:
    """An error reply whose `message` names the field at fault (the shape of FastAPI's validation errors)."""
    detail: Any = [{"loc": ["body", field], "msg": message, "type": "value_error"}] if field else message
    return JSONResponse({"detail": detail, "message": f"{field}: {message}" if field else message}, status_code=status_code)


def option_error(exc: OptionError) -> JSONResponse:
    """422 for job options the agent cannot be built with: one detail per option, at body.variant.<option>."""
    detail = [{"loc": ["body", "variant", name], "msg": why, "type": "value_error"} for name, why in exc.problems.items()]
    return JSONResponse({"detail": detail, "message": f"agent {exc.agent}: {exc}"}, status_code=422)


SchedulerDep = Annotated[Scheduler, Depends(get_scheduler)]
AUTH = [Depends(require_token)]
JobId = Annotated[int, Path(ge=1, le=DB_INT_MAX, description="job id")]
EpisodeId = Annotated[int, Path(ge=1, le=DB_INT_MAX, description="episode id")]
Offset = Annotated[int, Query(ge=0, le=DB_INT_MAX, description="skip this many")]
ERRORS: dict[int | str, dict[str, Any]] = {
    401: {"description": "missing bearer token"},
    403: {"description": "wrong bearer token"},
    404: {"model": ErrorOut, "description": "no such job"},
    422: {"model": ErrorOut, "description": "invalid input; `message` names the field"},
}
# operations with a JSON body: one that is not JSON text at all (bytes that are not UTF-8) gets 400
BODY_ERRORS: dict[int | str, dict[str, Any]] = {
    **ERRORS, 400: {"model": ErrorOut, "description": "the body could not be read (not UTF-8 JSON text)"},
}

"""Who am I, and the audit trail of every mutation (admins only). Users themselves are managed with `feudalnav
users` on the api's machine (api/users_cli.py): a token is shown once, to whoever runs it there."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query

from api import audit
from api.routes.deps import ERRORS, Offset, SchedulerDep, UserDep, forbidden
from api.schemas import AuditOut, MeOut
from services.states import AuditAction, Role

router = APIRouter(tags=["users"])
AUTH_ERRORS = {code: ERRORS[code] for code in (401, 403)}


@router.get("/me", response_model=MeOut, responses={401: ERRORS[401]}, summary="The user of the bearer token")
def get_me(user: UserDep) -> MeOut:
    return MeOut(name=user.name, role=user.role)


@router.get(
    "/audit",
    response_model=list[AuditOut],
    responses=AUTH_ERRORS,
    summary="The audit trail (admins)",
    description="Every mutation, newest first: jobs submitted and cancelled, interventions sent, users added, revoked "
    "and rotated, with who did it and when.",
)
def get_audit(
    user: UserDep,
    scheduler: SchedulerDep,
    actor: Annotated[str | None, Query(max_length=128, description="only what this user did")] = None,
    action: Annotated[AuditAction | None, Query(description="only this kind of mutation")] = None,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    offset: Offset = 0,
) -> list[AuditOut]:
    if user.role != Role.ADMIN:
        raise forbidden(f"user {user.name} is a {user.role}: only admins read the audit trail")
    rows = audit.entries(scheduler.sessions, actor=actor, action=action.value if action else None, limit=limit, offset=offset)
    return [AuditOut.model_validate(r) for r in rows]

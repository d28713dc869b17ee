"""The audit trail: every mutation of the service (jobs submitted and cancelled, interventions, users added,
revoked, rotated) stored with who, when and what, in the transaction of the mutation itself."""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from services.db.models import AuditEntry, utcnow
from services.states import AuditAction


@dataclass(frozen=True)
class AuditRecord:
    id: int
    at: datetime
    actor: str
    action: str
    target: str
    detail: dict[str, Any]


def record(s: Session, actor: str, action: AuditAction, target: str, at: datetime | None = None, **detail: Any) -> None:
    """Add one entry to the open transaction ``s`` (so it is stored exactly when the mutation is)."""
    s.add(AuditEntry(at=at or utcnow(), actor=actor, action=action.value, target=target, detail=detail))


def entries(
    sessions: sessionmaker[Session], *, actor: str | None = None, action: str | None = None, limit: int = 100, offset: int = 0
) -> list[AuditRecord]:
    """Newest first, optionally of one actor or one action."""
    query = select(AuditEntry).order_by(AuditEntry.id.desc()).limit(limit).offset(offset)
    if actor is not None:
        query = query.where(AuditEntry.actor == actor)
    if action is not None:
        query = query.where(AuditEntry.action == action)
    with sessions() as s:
        return [AuditRecord(e.id, e.at, e.actor, e.action, e.target, dict(e.detail)) for e in s.scalars(query)]

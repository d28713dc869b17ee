"""The users of one service and their tokens: add (the token is shown once), list, revoke, rotate; and the first
admin, the api token of before users, kept in step with <data_dir>/api_token or FEUDALNAV_API_TOKEN.

Called by `feudalnav users` (api/users_cli.py) on the database directly, and by the api at start
(sync_legacy_admin); the api reads the rows on every authenticated request (api/auth.py), so a revoked or rotated
token stops working at once, in a running api too.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass
from datetime import datetime

from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from api.audit import record
from api.tokens import hash_secret, new_token, parse_token, verify_secret
from services.db.models import User, utcnow
from services.states import ROLES, AuditAction, Role

log = logging.getLogger("api.users")

LEGACY_ADMIN = "admin"  # the user of the one api token of before users; the owner of the jobs stored before
USER_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")


class UserError(ValueError):
    """A users command that cannot be done; the message says why."""


@dataclass(frozen=True)
class UserInfo:
    name: str
    role: str
    created_at: datetime
    rotated_at: datetime | None
    revoked_at: datetime | None
    legacy: bool  # the api token's user

    @property
    def active(self) -> bool:
        return self.revoked_at is None


def _info(u: User) -> UserInfo:
    return UserInfo(u.name, u.role, u.created_at, u.rotated_at, u.revoked_at, u.legacy)


def check_name(name: str) -> str:
    if not USER_NAME.match(name):
        raise UserError(f"user name {name!r}: 1-64 letters, digits, '.', '_' or '-', starting with a letter or digit")
    return name


def check_role(role: str) -> Role:
    if role not in ROLES:
        raise UserError(f"role {role!r}: must be one of {', '.join(ROLES)}")
    return Role(role)


def _user(s: Session, name: str) -> User:
    user = s.scalars(select(User).where(User.name == name)).first()
    if user is None:
        raise UserError(f"no user {name!r} (feudalnav users list shows them)")
    return user


def add_user(sessions: sessionmaker[Session], name: str, role: str, actor: str) -> str:
    """Store a new user; returns its token (shown to the caller once, kept nowhere)."""
    check_name(name)
    if name == LEGACY_ADMIN:
        raise UserError(f"{LEGACY_ADMIN!r} is the api token's user (the first admin); choose another name")
    role = check_role(role)
    token_id, token = new_token()
    with sessions.begin() as s:
        existing = s.scalars(select(User).where(User.name == name)).first()
        if existing is not None:
            why = f", revoked at {existing.revoked_at:%Y-%m-%d %H:%M} UTC" if existing.revoked_at else ""
            raise UserError(f"user {name!r} exists ({existing.role}{why}); `feudalnav users rotate {name}` gives it a new token")
        now = utcnow()
        s.add(User(name=name, role=role.value, token_id=token_id, token_hash=hash_secret(parse_token(token).secret),
                   legacy=False, created_at=now))
        record(s, actor, AuditAction.USER_ADDED, f"user {name}", at=now, role=role.value)
    log.info("user %s added (%s) by %s", name, role.value, actor)
    return token


def revoke_user(sessions: sessionmaker[Session], name: str, actor: str) -> UserInfo:
    """The user's token stops working (its jobs and their results stay)."""
    with sessions.begin() as s:
        user = _user(s, name)
        if user.revoked_at is not None:
            raise UserError(f"user {name!r} was revoked already, at {user.revoked_at:%Y-%m-%d %H:%M:%S} UTC")
        user.revoked_at = utcnow()
        record(s, actor, AuditAction.USER_REVOKED, f"user {name}", at=user.revoked_at)
        return _info(user)


def rotate_user(sessions: sessionmaker[Session], name: str, actor: str) -> tuple[str, bool]:
    """A new token for the user; the old one stops working. Returns the new token (shown once), and whether the
    user's token was the api token of before users (its file then wants the new one)."""
    token_id, token = new_token()
    with sessions.begin() as s:
        user = _user(s, name)
        if user.revoked_at is not None:
            raise UserError(f"user {name!r} is revoked; add a user under a new name instead")
        was_api_token = user.legacy
        user.token_id, user.token_hash = token_id, hash_secret(parse_token(token).secret)
        user.legacy = False  # the api token of before is no longer this user's
        user.rotated_at = utcnow()
        record(s, actor, AuditAction.USER_ROTATED, f"user {name}", at=user.rotated_at)
    return token, was_api_token


def list_users(sessions: sessionmaker[Session]) -> list[UserInfo]:
    with sessions() as s:
        return [_info(u) for u in s.scalars(select(User).order_by(User.id))]


def sync_legacy_admin(sessions: sessionmaker[Session], api_token: str) -> str | None:
    """Keep the first admin's hash equal to the api token of before users; returns the hash the api may trust for it
    (None when the api token is no one's: a user token, or the admin's token was rotated since).

    First start: user "admin" (role admin, ``legacy``) with the token's hash. A token file replaced by hand, as one
    rotated the token before users, moves the hash with it; a revoked admin stays revoked.
    """
    if parse_token(api_token).token_id is not None:
        return None  # a user's token (e.g. the one `users rotate admin` wrote into the token file): found by its id
    with sessions.begin() as s:
        user = s.scalars(select(User).where(User.name == LEGACY_ADMIN)).first()
        if user is None:
            now = utcnow()
            user = User(name=LEGACY_ADMIN, role=Role.ADMIN.value, token_id=f"legacy-{new_token()[0]}",
                        token_hash=hash_secret(api_token), legacy=True, created_at=now)
            s.add(user)
            record(s, "api", AuditAction.USER_ADDED, f"user {LEGACY_ADMIN}", at=now, role=Role.ADMIN.value,
                   why="the api token of before users")
            return user.token_hash
        if not user.legacy:
            log.warning("the api token is no user's token: %s's token was rotated (feudalnav users rotate); "
                        "clients must send the rotated token", LEGACY_ADMIN)
            return None
        if not verify_secret(api_token, user.token_hash):
            user.token_hash = hash_secret(api_token)
            user.rotated_at = utcnow()
            record(s, "api", AuditAction.USER_ROTATED, f"user {LEGACY_ADMIN}", at=user.rotated_at,
                   why="the api token file or FEUDALNAV_API_TOKEN changed")
            log.info("the api token changed: %s's token follows it", LEGACY_ADMIN)
        return user.token_hash

"""Who sends a request, and what they may do: a bearer token becomes a Principal (a user and a role), checked
against the users table on every request so that a revoked or rotated token stops at once.

Roles (services.states.Role): a viewer reads; a submitter also submits jobs and cancels and steers (interventions)
its own; an admin does all of it to every job, and reads the audit trail. Reads of jobs and results need no token.

A token's scrypt check costs about 0.1 s, so the hash a token matched is remembered (in memory, by the token's
SHA-256): the next request of that token costs a row read and a comparison, and a rotated token's new hash differs
from the remembered one, so the old token is checked again, and fails.
"""

from __future__ import annotations

import hashlib
import hmac
import threading
from dataclasses import dataclass

from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from api.tokens import parse_token, verify_secret
from api.users import LEGACY_ADMIN
from services.db.models import User
from services.states import Role

MAX_REMEMBERED = 4096


@dataclass(frozen=True)
class Principal:
    name: str
    role: Role

    @property
    def may_submit(self) -> bool:
        return self.role in (Role.ADMIN, Role.SUBMITTER)

    def may_steer(self, owner: str | None) -> bool:
        """Cancel a job, or send interventions to its episodes."""
        return self.role == Role.ADMIN or (self.role == Role.SUBMITTER and owner == self.name)


class InvalidToken(Exception):
    """The token is no user's, or its user was revoked, or it was rotated; the message says which."""


class Authenticator:
    def __init__(self, sessions: sessionmaker[Session], api_token: str | None = None, api_token_hash: str | None = None) -> None:
        """``api_token``: the api token of before users (its user's hash is ``api_token_hash``, as
        api.users.sync_legacy_admin left it); compared in constant time, with no KDF, since the api holds it anyway."""
        self._sessions = sessions
        self._api_token = api_token
        self._api_token_hash = api_token_hash
        self._verified: dict[bytes, str] = {}  # sha256(token) -> the stored hash it matched
        self._lock = threading.Lock()

    def principal(self, token: str) -> Principal:
        parsed = parse_token(token)
        with self._sessions() as s:
            if parsed.token_id is None:
                return self._legacy(s, token)
            user = s.scalars(select(User).where(User.token_id == parsed.token_id)).first()
            if user is None:
                raise InvalidToken("unknown token (revoked by a rotation, or never issued)")
            if user.revoked_at is not None:
                raise InvalidToken(f"the token of user {user.name} was revoked at {user.revoked_at:%Y-%m-%d %H:%M:%S} UTC")
            key = hashlib.sha256(token.encode()).digest()
            with self._lock:
                known = self._verified.get(key) == user.token_hash
            if not known:
                if not verify_secret(parsed.secret, user.token_hash):
                    raise InvalidToken("unknown token")
                with self._lock:
                    if len(self._verified) >= MAX_REMEMBERED:
                        self._verified.clear()
                    self._verified[key] = user.token_hash
            return Principal(user.name, Role(user.role))

    def _legacy(self, s: Session, token: str) -> Principal:
        if self._api_token is None or not hmac.compare_digest(token.encode(), self._api_token.encode()):
            raise InvalidToken("unknown token")
        user = s.scalars(select(User).where(User.name == LEGACY_ADMIN, User.legacy.is_(True))).first()
        if user is None or self._api_token_hash is None or user.token_hash != self._api_token_hash:
            raise InvalidToken(f"the api token is no longer {LEGACY_ADMIN}'s: its token was rotated (feudalnav users rotate)")
        if user.revoked_at is not None:
            raise InvalidToken(f"the token of user {user.name} was revoked at {user.revoked_at:%Y-%m-%d %H:%M:%S} UTC")
        return Principal(user.name, Role(user.role))

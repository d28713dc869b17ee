"""Settings of the api process (environment FEUDALNAV_*, or .env): database, HTTP and Zenoh endpoints, token, leases.

There is no default token: when FEUDALNAV_API_TOKEN is unset the api uses the token in <data_dir>/api_token,
creating it (random, mode 0600) on first start, and logs where it is; clients such as `feudalnav submit` read
that file. That token is the first admin's (api/users.py); `feudalnav users add` makes the tokens of other users.
"""

from __future__ import annotations

import logging
import os
import secrets
from pathlib import Path

from pydantic import Field, SecretStr

from services.db import default_database_url
from services.bus_auth import BusAuthSettings

log = logging.getLogger(__name__)

API_TOKEN_FILE_NAME = "api_token"


class ApiSettings(BusAuthSettings):
    """The zenoh_* authentication fields (BusAuthSettings): zenoh_auth_dictionary for the embedded router,
    zenoh_credentials_file or zenoh_user/zenoh_password when connecting to an external one."""

    database_url: str | None = Field(
        default=None, description="any SQLAlchemy URL; unset: SQLite file <data_dir>/feudalnav.sqlite"
    )
    host: str = Field(default="127.0.0.1", description="HTTP listen address")
    port: int = Field(default=8000, ge=0, le=65535, description="HTTP listen port (0: any free port)")
    zenoh_listen: list[str] = Field(
        default_factory=lambda: ["tcp/127.0.0.1:7447"],
        description="endpoints the embedded Zenoh router listens on",
    )
    zenoh_connect: list[str] = Field(
        default_factory=list, description="endpoints of an external Zenoh router; set: no embedded router"
    )
    api_token: SecretStr | None = Field(
        default=None, description="bearer token of mutating endpoints; unset: <data_dir>/api_token (created 0600)"
    )
    lease_timeout_s: float = Field(default=900.0, gt=0, description="a lease not finished by then goes back to the queue")
    max_attempts: int = Field(default=3, ge=1, description="leases per episode before it is marked failed")
    lease_check_interval_s: float = Field(default=5.0, gt=0, description="how often expired leases are swept")
    read_cache_s: float = Field(
        default=1.0, ge=0,
        description="GETs of jobs, results, episodes and dashboard pages are answered from memory while no write that "
                    "can change them was committed since and the answer is at most this old (api/read_cache.py); 0: off",
    )
    read_cache_lag_s: float = Field(
        default=1.0, ge=0,
        description="a cached answer stays in use up to this old through workers' progress (leases, results that do "
                    "not end a job, frames, heartbeats), so a running job's pages are made about once per this "
                    "instead of after each result; REST writes, job state changes and unplaced writes drop it at "
                    "once; capped by read_cache_s; 0: every write that can change an answer drops it",
    )
    access_log: bool = Field(
        default=False,
        description="uvicorn's line per request on the log; off by default: pollers of cached pages would each "
                    "cost a formatted line more than their answer",
    )
    fair_share: bool = Field(
        default=True,
        description="lease across users by fair share: the user with the fewest episodes in flight gets the next lease, "
                    "then priority and age within a user's jobs (api/scheduler/fair_share.py); false: priority and age "
                    "over all jobs, whoever owns them",
    )
    max_queued_episodes_per_user: int | None = Field(
        default=None, ge=1,
        description="a job that would bring its user's queued episodes past this gets 429 naming the limit; unset: no limit",
    )
    frames_max_bytes_per_job: int = Field(
        default=16 << 20, ge=0,
        description="first-person frames a job keeps (its keep_frames option) are stored up to this many JPEG bytes; "
                    "later ones are dropped and the episode page says so",
    )

    @property
    def resolved_database_url(self) -> str:
        return self.database_url or default_database_url(self.data_dir)

    @property
    def api_token_file(self) -> Path:
        return self.data_dir / API_TOKEN_FILE_NAME


def ensure_api_token(settings: ApiSettings) -> tuple[str, Path | None]:
    """The token to require and the file it lives in (None when it came from the settings).

    An existing token file is reused so that clients keep working across api restarts; a new one is written
    atomically with mode 0600 before anyone can read it.
    """
    if settings.api_token is not None:
        token = settings.api_token.get_secret_value()
        if not token:
            raise ValueError("api_token: must not be empty (unset it to use a generated token file)")
        return token, None
    path = settings.api_token_file
    if path.is_file():
        token = path.read_text().strip()
        if token:
            if path.stat().st_mode & 0o077:
                os.chmod(path, 0o600)
            return token, path
    path.parent.mkdir(parents=True, exist_ok=True)
    token = secrets.token_urlsafe(32)
    write_token_file(path, token)
    log.info("generated an api token in %s (mode 0600); send it as 'Authorization: Bearer <token>'", path)
    return token, path


def write_token_file(path: Path, token: str) -> None:
    """Replace ``path`` atomically by a file of mode 0600 holding ``token``, unreadable by others at every moment."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as fh:
        fh.write(token + "\n")
    os.replace(tmp, path)

"""Database access shared by the api (and any tool that reads results): models, engine, sessions, migrations.

SQLite in the data folder by default; any SQLAlchemy URL works (e.g. postgresql+psycopg://...). The schema
is owned by the Alembic revisions under `migrations/`; `upgrade_to_head` applies them (the api calls it on
start), and a test keeps the revisions equal to the models.
"""

from __future__ import annotations

import importlib.util
import logging
import re
from pathlib import Path
from typing import Any

from sqlalchemy import Engine, create_engine, event, text
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.engine import make_url
from sqlalchemy.orm import Session, sessionmaker
from sqlalchemy.pool import StaticPool

from services.db.models import (
    Base,
    EpisodeTask,
    Intervention,
    Job,
    Result,
    Worker,
)

__all__ = [
    "Base",
    "EpisodeTask",
    "Intervention",
    "Job",
    "Result",
    "Worker",
    "DATABASE_FILE_NAME",
    "default_database_url",
    "make_engine",
    "session_factory",
    "upgrade_to_head",
    "alembic_config",
]

DATABASE_FILE_NAME = "feudalnav.sqlite"
SQLITE_BUSY_TIMEOUT_MS = 30_000


def default_database_url(data_dir: Path) -> str:
    return f"sqlite:///{(Path(data_dir) / DATABASE_FILE_NAME).resolve()}"


def _sqlite_pragmas(dbapi_conn: Any, _record: Any) -> None:
    # WAL lets readers (REST handlers, a second process reading results) run beside the writer; the busy
    # timeout makes a writer wait for the lock instead of failing at once; SQLite leaves foreign keys off
    # unless asked, per connection.
    cursor = dbapi_conn.cursor()
    try:
        cursor.execute("PRAGMA foreign_keys=ON")
        cursor.execute(f"PRAGMA busy_timeout={SQLITE_BUSY_TIMEOUT_MS}")
        cursor.execute("PRAGMA journal_mode=WAL")
        cursor.execute("PRAGMA synchronous=NORMAL")
    finally:
        cursor.close()


def make_engine(url: str) -> Engine:
    """An engine for `url`; for SQLite: WAL, busy timeout, foreign keys, usable from several threads.

    A file URL's parent folder is created. `sqlite://` (in memory) shares one connection across threads
    (StaticPool), which is what tests want.
    """
    parsed = make_url(url)
    if parsed.get_backend_name() != "sqlite":
        return create_engine(url, pool_pre_ping=True)
    database = parsed.database or ""
    kwargs: dict[str, Any] = {"connect_args": {"check_same_thread": False, "timeout": SQLITE_BUSY_TIMEOUT_MS / 1000}}
    if database in ("", ":memory:"):
        kwargs["poolclass"] = StaticPool
    else:
        Path(database).expanduser().parent.mkdir(parents=True, exist_ok=True)
    engine = create_engine(url, **kwargs)
    event.listen(engine, "connect", _sqlite_pragmas)
    return engine


def session_factory(engine: Engine) -> sessionmaker[Session]:
    # expire_on_commit=False: objects read in a transaction stay readable after it (handlers build
    # responses from them once the session is closed).
    return sessionmaker(bind=engine, expire_on_commit=False)


def migrations_dir() -> Path:
    """The Alembic environment shipped in the `migrations` package (found through the import system, not cwd).

    The package's search locations are scanned rather than its `__file__`: an editable install may present
    it as a namespace package.
    """
    spec = importlib.util.find_spec("migrations")
    for entry in (spec.submodule_search_locations or []) if spec is not None else []:
        if (Path(entry) / "alembic.ini").is_file():
            return Path(entry)
    raise FileNotFoundError("the feudalnav `migrations` package (with alembic.ini) is not installed")


def alembic_config(engine: Engine | None = None) -> Any:
    """An Alembic Config for the packaged environment; with `engine`, env.py runs on that engine."""
    from alembic.config import Config

    root = migrations_dir()
    config = Config(str(root / "alembic.ini"))
    config.set_main_option("script_location", str(root))
    if engine is not None:
        config.attributes["engine"] = engine
    return config


_REVISION_LINE = re.compile(r"^(revision|down_revision)\s*(?::[^=\n]*)?=\s*(?:'([^']*)'|\"([^\"]*)\"|None)\s*$", re.M)


def head_revisions() -> set[str] | None:
    """The packaged revisions no other one builds on, read from the scripts' own lines (without importing Alembic,
    whose import is most of an api start's migration cost); None when a script does not say both plainly."""
    revisions, parents = set(), set()
    for script in sorted((migrations_dir() / "versions").glob("*.py")):
        found = {m.group(1): m.group(2) or m.group(3) for m in _REVISION_LINE.finditer(script.read_text())}
        if not found.get("revision") or "down_revision" not in found:
            return None
        revisions.add(found["revision"])
        if found["down_revision"]:
            parents.add(found["down_revision"])
    return (revisions - parents) or None


def at_head(engine: Engine) -> bool:
    """Whether the database already holds exactly the packaged head revisions (False when unsure)."""
    heads = head_revisions()
    if heads is None:
        return False
    try:
        with engine.connect() as conn:
            stored = {row[0] for row in conn.execute(text("SELECT version_num FROM alembic_version"))}
    except SQLAlchemyError:
        return False
    return stored == heads


def upgrade_to_head(target: str | Engine) -> None:
    """Apply every Alembic revision not yet applied to the database at `target` (a URL or an engine)."""
    engine = make_engine(target) if isinstance(target, str) else target
    try:
        if at_head(engine):
            return
        from alembic import command

        alembic_log = logging.getLogger("alembic")
        if alembic_log.level == logging.NOTSET:
            alembic_log.setLevel(logging.WARNING)  # its INFO lines (plugins, each revision) drown the api's own log
        command.upgrade(alembic_config(engine), "head")
    finally:
        if isinstance(target, str):
            engine.dispose()

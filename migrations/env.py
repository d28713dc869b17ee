"""Alembic environment: runs revisions on the engine that services.db.upgrade_to_head passes in.

Without one (the `alembic` command line), the URL comes from FEUDALNAV_DATABASE_URL or the default SQLite file
in the data folder, built by the same make_engine the api uses.
"""

from __future__ import annotations

import os

from alembic import context
from sqlalchemy import Engine

from services.db import default_database_url, make_engine
from services.db.models import Base
from services.settings import CommonSettings

target_metadata = Base.metadata


def _engine() -> tuple[Engine, bool]:
    engine = context.config.attributes.get("engine")
    if engine is not None:
        return engine, False
    url = os.environ.get("FEUDALNAV_DATABASE_URL") or default_database_url(CommonSettings().data_dir)
    return make_engine(url), True


def run_migrations_online() -> None:
    engine, owned = _engine()
    try:
        with engine.connect() as connection:
            context.configure(
                connection=connection,
                target_metadata=target_metadata,
                render_as_batch=True,  # SQLite cannot ALTER most things; batch mode copies the table
                compare_type=True,
            )
            with context.begin_transaction():
                context.run_migrations()
    finally:
        if owned:
            engine.dispose()


if context.is_offline_mode():
    raise SystemExit("feudalnav migrations run online only (services.db.upgrade_to_head)")
run_migrations_online()

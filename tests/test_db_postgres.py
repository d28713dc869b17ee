"""The same schema and scheduler on PostgreSQL, with a throwaway server in a temp folder (skipped without one)."""

from __future__ import annotations

import os
import pwd
import shutil
import socket
import subprocess
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext

from api.scheduler import JobSpec
from services.db import make_engine, upgrade_to_head
from services.db.models import Base
from tests.test_api_support import api_settings, make_scheduler, make_split, metrics

pytestmark = pytest.mark.slow  # starts a PostgreSQL server (~10 s)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def postgres_url() -> Iterator[str]:
    pytest.importorskip("psycopg")
    initdb, pg_ctl = shutil.which("initdb"), shutil.which("pg_ctl")
    if not (initdb and pg_ctl):
        pytest.skip("PostgreSQL server binaries (initdb, pg_ctl) not installed")
    prefix: list[str] = []
    base = Path(tempfile.mkdtemp(prefix="feudalnav-pg-"))  # under /tmp: the server's user must reach it
    if os.geteuid() == 0:  # PostgreSQL refuses to run as root: run it as its own user
        try:
            user = pwd.getpwnam("postgres")
        except KeyError:
            pytest.skip("running as root and there is no 'postgres' user to run the server")
        os.chown(base, user.pw_uid, user.pw_gid)
        prefix = ["runuser", "-u", "postgres", "--"]
    data, port = base / "data", _free_port()
    try:
        subprocess.run([*prefix, initdb, "-D", str(data), "-U", "feudalnav", "--auth=trust", "-E", "UTF8"], check=True, capture_output=True, timeout=120)
        subprocess.run(
            [*prefix, pg_ctl, "-D", str(data), "-w", "-t", "60", "-l", str(base / "server.log"),
             "-o", f"-p {port} -k {base} -c listen_addresses=''", "start"],
            check=True, capture_output=True, timeout=90,
        )  # fmt: skip
        yield f"postgresql+psycopg://feudalnav@/postgres?host={base}&port={port}"
    finally:
        subprocess.run([*prefix, pg_ctl, "-D", str(data), "-m", "immediate", "stop"], capture_output=True, timeout=60)
        shutil.rmtree(base, ignore_errors=True)


def test_postgres_migrations_match_models(postgres_url: str) -> None:
    engine = make_engine(postgres_url)
    upgrade_to_head(engine)
    with engine.connect() as connection:
        assert compare_metadata(MigrationContext.configure(connection, opts={"compare_type": True}), Base.metadata) == []
    engine.dispose()


def test_postgres_scheduler_flow(postgres_url: str, tmp_path: Path) -> None:
    settings = api_settings(tmp_path, database_url=postgres_url, max_attempts=2)
    make_split(settings.episodes_dir, per_cell=1, cells=[("straight", "easy"), ("curved", "hard")])
    s = make_scheduler(settings)
    job = s.create_job(JobSpec(agent="random", split="test"))
    g1, g2 = s.request_lease("sim-1", ["agent-1"]), s.request_lease("sim-2", ["agent-1"])
    assert g1 and g2 and g1.episode_key != g2.episode_key
    assert s.report_result(g1.lease_id, job, g1.episode_key, metrics(distance_to_goal=float("inf")), [[0, 0, 0]]).stored
    assert s.report_result(g1.lease_id, job, g1.episode_key, metrics(success=0.0), []).duplicate
    assert s.worker_gone("sim-2") == 1
    again = make_scheduler(settings)  # a restarted api on the same database
    again.resume()
    g3 = again.request_lease("sim-3", ["agent-1"])
    assert g3 is not None and g3.episode_key == g2.episode_key and g3.attempt == 2
    assert again.report_result(g3.lease_id, job, g3.episode_key, metrics(), []).stored
    status = again.job_status(job)
    assert status.state == "done" and status.counts["done"] == 2
    rows = again.result_rows(job)
    assert [r["distance_to_goal"] for r in rows] == [float("inf"), 0.5]
    assert status.created_at.utcoffset() is not None and status.created_at.utcoffset().total_seconds() == 0  # type: ignore[union-attr]

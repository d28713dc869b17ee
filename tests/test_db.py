"""Database: migrations equal the models, upgrades keep rows, SQLite runs with WAL, busy timeout and foreign keys."""

from __future__ import annotations

from datetime import datetime, timezone
from pathlib import Path

import pytest
from alembic import command
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import inspect, select, text
from sqlalchemy.exc import IntegrityError

from services.db import (
    EpisodeTask,
    Job,
    Result,
    alembic_config,
    at_head,
    default_database_url,
    head_revisions,
    make_engine,
    session_factory,
    upgrade_to_head,
)
from services.db.models import Base


def test_migrations_produce_the_models_schema(tmp_path: Path) -> None:
    engine = make_engine(f"sqlite:///{tmp_path / 'db.sqlite'}")
    upgrade_to_head(engine)
    with engine.connect() as connection:
        diffs = compare_metadata(MigrationContext.configure(connection, opts={"compare_type": True}), Base.metadata)
    assert diffs == []
    assert set(inspect(engine).get_table_names()) == set(Base.metadata.tables) | {"alembic_version"}


def test_revisions_form_one_line_and_round_trip(tmp_path: Path) -> None:
    engine = make_engine(f"sqlite:///{tmp_path / 'db.sqlite'}")
    config = alembic_config(engine)
    assert len(ScriptDirectory.from_config(config).get_heads()) == 1
    upgrade_to_head(engine)
    command.downgrade(config, "base")
    assert set(inspect(engine).get_table_names()) == {"alembic_version"}
    upgrade_to_head(engine)
    upgrade_to_head(engine)  # applying again is a no-op
    with engine.connect() as connection:
        head = ScriptDirectory.from_config(config).get_current_head()
        assert connection.execute(text("select version_num from alembic_version")).scalar() == head


def test_a_database_at_head_is_known_without_alembic_and_only_then(tmp_path: Path) -> None:
    engine = make_engine(f"sqlite:///{tmp_path / 'db.sqlite'}")
    config = alembic_config(engine)
    assert head_revisions() == set(ScriptDirectory.from_config(config).get_heads())
    assert not at_head(engine)  # no alembic_version table yet
    command.upgrade(config, ScriptDirectory.from_config(config).get_base())
    assert not at_head(engine)  # an older revision: upgrade_to_head runs the migrations
    upgrade_to_head(engine)
    assert at_head(engine)


def test_upgrade_keeps_existing_rows(tmp_path: Path) -> None:
    """Rows written at the first revision survive the upgrade to head (and a second start)."""
    url = f"sqlite:///{tmp_path / 'db.sqlite'}"
    engine = make_engine(url)
    config = alembic_config(engine)
    first = ScriptDirectory.from_config(config).get_base()
    assert isinstance(first, str)
    command.upgrade(config, first)
    with engine.begin() as c:  # the columns of the initial revision, written as an old api would
        c.execute(
            text(
                "insert into jobs (id, created_at, state, agent, variant, split, filters, hf_mode, seed, priority,"
                " total_episodes, last_served_seq) values (1, '2026-01-01 00:00:00', 'running', 'random', '{}',"
                " 'test', '{}', 'none', 0, 0, 1, 3)"
            )
        )
        c.execute(
            text(
                "insert into episode_tasks (id, job_id, position, episode_key, scene_id, curvature, difficulty, record,"
                " state, attempts) values (1, 1, 0, 'a/1', 'a', 'straight', 'easy', '{\"scene_id\": \"a\"}', 'done', 1)"
            )
        )
        c.execute(
            text(
                "insert into results (id, job_id, task_id, episode_key, scene_id, curvature, difficulty, success, spl,"
                " soft_spl, distance_to_goal, euclidean_to_goal, num_steps, collisions, path_length, length_shortest,"
                " stopped, trajectory, created_at) values (1, 1, 1, 'a/1', 'a', 'straight', 'easy', 1.0, 0.5, 0.4,"
                " 0.3, 0.2, 12, 0, 3.0, 2.0, 1, '[[0, 0, 0]]', '2026-01-01 00:00:01')"
            )
        )
    engine.dispose()
    for _ in range(2):
        upgrade_to_head(url)
    engine = make_engine(url)
    with session_factory(engine)() as s:
        job = s.get(Job, 1)
        assert job is not None and (job.state, job.last_served_seq) == ("running", 3)
        assert job.owner == "admin"  # revision 0006: the jobs of the one token of then are the first admin's
        assert job.partner == {}  # revision 0007: the simulated partner's defaults
        assert job.created_at == datetime(2026, 1, 1, tzinfo=timezone.utc)
        task = s.scalars(select(EpisodeTask)).one()
        assert task.record == {"scene_id": "a"}
        result = s.scalars(select(Result)).one()
        assert (result.spl, result.num_steps, result.stopped, result.trajectory) == (0.5, 12, True, [[0, 0, 0]])
        # the diagnostics (revision 0002) read as unknown in a row stored before them, and summarize copes
        assert (result.reach, result.min_euclidean_to_goal, result.goal_trace) == (None, None, None)
        from api.scheduler import result_row
        from services.metrics import format_table, summarize

        cell = summarize([result_row(result)])[0]
        assert cell.success == 100.0 and cell.stop_precision == 100.0 and cell.reach != cell.reach  # NaN: unknown
        assert "Straight" in format_table([cell])


def test_sqlite_pragmas_and_foreign_keys(tmp_path: Path) -> None:
    url = default_database_url(tmp_path / "nested" / "data")
    assert url.endswith("/nested/data/feudalnav.sqlite")
    engine = make_engine(url)
    upgrade_to_head(engine)
    assert (tmp_path / "nested" / "data" / "feudalnav.sqlite").is_file()
    with engine.connect() as c:
        assert c.exec_driver_sql("pragma journal_mode").scalar() == "wal"
        assert c.exec_driver_sql("pragma foreign_keys").scalar() == 1
        assert c.exec_driver_sql("pragma busy_timeout").scalar() >= 1000
    with pytest.raises(IntegrityError):
        with session_factory(engine).begin() as s:
            s.add(
                EpisodeTask(
                    job_id=999, position=0, episode_key="a/1", scene_id="a", curvature="straight",
                    difficulty="easy", record={}, state="queued", attempts=0,
                )
            )  # fmt: skip


def test_times_are_aware_utc(tmp_path: Path) -> None:
    engine = make_engine("sqlite://")
    Base.metadata.create_all(engine)
    with session_factory(engine).begin() as s:
        s.add(Job(agent="random", split="test", variant={}, filters={}))
    with session_factory(engine)() as s:
        job = s.scalars(select(Job)).one()
        assert job.created_at.tzinfo is not None and job.created_at.utcoffset().total_seconds() == 0  # type: ignore[union-attr]
    with pytest.raises(Exception, match="naive datetime"):
        with session_factory(engine).begin() as s:
            s.add(Job(agent="random", split="test", variant={}, filters={}, created_at=datetime(2026, 1, 1)))


def test_revision_0004_adds_replay_data_to_existing_rows_and_frames_go_with_their_job(tmp_path: Path) -> None:
    """A job and result stored at revision 0003 read keep_frames 0 and no landmarks after the upgrade; frames are
    rows of episode_frames that a deleted job takes with it; the downgrade to 0003 drops them again."""
    from services.db.models import EpisodeFrame

    url = f"sqlite:///{tmp_path / 'db.sqlite'}"
    engine = make_engine(url)
    config = alembic_config(engine)
    command.upgrade(config, "0003")
    with engine.begin() as c:
        c.execute(text("insert into jobs (id, created_at, state, agent, variant, split, filters, hf_mode, seed, priority,"
                       " total_episodes, last_served_seq) values (1, '2026-01-01 00:00:00', 'done', 'feudalnav', '{}',"
                       " 'test', '{}', 'none', 0, 0, 1, 1)"))
        c.execute(text("insert into episode_tasks (id, job_id, position, episode_key, scene_id, curvature, difficulty, record,"
                       " state, attempts) values (1, 1, 0, 'a/1', 'a', 'straight', 'easy', '{}', 'done', 1)"))
        c.execute(text("insert into results (id, job_id, task_id, episode_key, scene_id, curvature, difficulty, success, spl,"
                       " soft_spl, num_steps, collisions, path_length, length_shortest, stopped, trajectory, created_at)"
                       " values (1, 1, 1, 'a/1', 'a', 'straight', 'easy', 1.0, 0.5, 0.4, 12, 0, 3.0, 2.0, 1, '[]',"
                       " '2026-01-01 00:00:01')"))
    upgrade_to_head(engine)
    with session_factory(engine).begin() as s:
        job, result = s.get(Job, 1), s.get(Result, 1)
        assert job is not None and job.keep_frames == 0 and result is not None and result.landmarks is None
        result.landmarks = [[0, 0, 1.5, 2.5]]
        s.add(EpisodeFrame(job_id=1, task_id=1, position=0, step=0, width=16, height=12, waypoint=[0.5, 0.5],
                           jpeg=b"\xff\xd8jpeg", n_bytes=6))
        s.add(EpisodeFrame(job_id=1, task_id=1, position=1, step=4, width=16, height=12, waypoint=None, jpeg=None))
    with session_factory(engine)() as s:
        assert s.get(Result, 1).landmarks == [[0, 0, 1.5, 2.5]]  # type: ignore[union-attr]
        assert [(f.jpeg, f.n_bytes) for f in s.scalars(select(EpisodeFrame).order_by(EpisodeFrame.position))] == [
            (b"\xff\xd8jpeg", 6), (None, 0)]
    with pytest.raises(IntegrityError):  # one frame per (episode, position)
        with session_factory(engine).begin() as s:
            s.add(EpisodeFrame(job_id=1, task_id=1, position=1, step=5, width=1, height=1, n_bytes=0))
    with engine.begin() as c:
        c.execute(text("delete from jobs where id = 1"))
        assert c.execute(text("select count(*) from episode_frames")).scalar() == 0
    command.downgrade(config, "0003")
    assert "episode_frames" not in inspect(engine).get_table_names()
    assert "keep_frames" not in {col["name"] for col in inspect(engine).get_columns("jobs")}

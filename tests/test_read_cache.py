"""The api's read cache (api/read_cache.py): repeated GETs are answered from memory until a write or max_age,
a write through the scheduler is seen by the next read, ETags give 304, uncached paths and errors pass through;
a job's pages survive writes to other jobs' rows, but no write the counter cannot place in jobs."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import text
from sqlalchemy.orm import Session

from api.app import create_app
from api.read_cache import CACHED_PATHS, ReadCache, WriteCounter
from api.scheduler import Scheduler
from services.db import make_engine
from tests.test_api_support import TOKEN, api_settings, make_split, metrics

AUTH = {"Authorization": f"Bearer {TOKEN}"}


@pytest.fixture
def client(tmp_path: Path) -> Iterator[TestClient]:
    settings = api_settings(tmp_path, read_cache_s=60.0)
    make_split(settings.episodes_dir, per_cell=1)
    with TestClient(create_app(settings)) as c:
        yield c


def scheduler_of(client: TestClient) -> Scheduler:
    return client.app.state.scheduler  # type: ignore[attr-defined]


def cache_of(client: TestClient) -> ReadCache:
    stack = client.app.middleware_stack  # type: ignore[attr-defined]
    while not isinstance(stack, ReadCache):
        stack = stack.app
    return stack


def submit(client: TestClient) -> int:
    r = client.post("/jobs", json={"agent": "random", "split": "test"}, headers=AUTH)
    assert r.status_code == 201, r.text
    return int(r.json()["id"])


def test_repeated_reads_hit_until_a_write_then_show_it(client: TestClient) -> None:
    job = submit(client)
    first = client.get(f"/jobs/{job}/results")
    again = client.get(f"/jobs/{job}/results")
    assert (first.headers["x-read-cache"], again.headers["x-read-cache"]) == ("miss", "hit")
    assert again.content == first.content and again.json()["episodes"] == 0
    s = scheduler_of(client)  # a result stored the way the bus bridge stores it, not through REST
    g = s.request_lease("sim-1", ["agent-1"])
    assert g is not None and s.report_result(g.lease_id, g.job_id, g.episode_key, metrics(), [[0, 0, 0]]).stored
    after = client.get(f"/jobs/{job}/results")
    assert after.headers["x-read-cache"] == "miss" and after.json()["episodes"] == 1
    assert client.get("/jobs").json()[0]["id"] == job  # the list made before the write is not served either


def test_query_strings_are_separate_answers(client: TestClient) -> None:
    job = submit(client)
    all_eps = client.get(f"/jobs/{job}/episodes", params={"limit": 5})
    fewer = client.get(f"/jobs/{job}/episodes", params={"limit": 2})
    assert fewer.headers["x-read-cache"] == "miss"
    assert len(all_eps.json()["items"]) == 5 and len(fewer.json()["items"]) == 2


def test_etag_gives_304_and_a_changed_answer_a_new_one(client: TestClient) -> None:
    job = submit(client)
    r = client.get(f"/jobs/{job}")
    etag = r.headers["etag"]
    assert r.headers["cache-control"] == "no-cache"
    same = client.get(f"/jobs/{job}", headers={"If-None-Match": etag})
    assert same.status_code == 304 and same.content == b""
    client.delete(f"/jobs/{job}", headers=AUTH)
    changed = client.get(f"/jobs/{job}", headers={"If-None-Match": etag})
    assert changed.status_code == 200 and changed.json()["state"] == "cancelled" and changed.headers["etag"] != etag


def test_errors_and_uncached_paths_pass_through(client: TestClient) -> None:
    assert client.get("/jobs/999").status_code == 404
    assert "x-read-cache" not in client.get("/jobs/999").headers  # not kept: a job 999 made later must show
    assert "x-read-cache" not in client.get("/health").headers
    assert not CACHED_PATHS.match("/episodes/3/live") and not CACHED_PATHS.match("/dashboard/static/app.js")
    assert CACHED_PATHS.match("/dashboard/episodes/3") and CACHED_PATHS.match("/jobs/3/results.csv")


def test_answers_expire_after_max_age(tmp_path: Path) -> None:
    now = [0.0]

    async def app(scope: dict, receive: object, send: object) -> None:  # type: ignore[type-arg]
        calls.append(scope["path"])
        await send({"type": "http.response.start", "status": 200, "headers": [(b"content-type", b"text/plain")]})  # type: ignore[operator]
        await send({"type": "http.response.body", "body": str(len(calls)).encode()})  # type: ignore[operator]

    calls: list[str] = []
    cache = ReadCache(app, WriteCounter(), max_age_s=1.0, clock=lambda: now[0])
    c = TestClient(cache)  # type: ignore[arg-type]  # (no lifespan: the fake app only answers http)
    assert [c.get("/jobs").text for _ in range(3)] == ["1", "1", "1"]
    now[0] = 1.5
    assert c.get("/jobs").text == "2"
    off = TestClient(ReadCache(app, WriteCounter(), max_age_s=0.0))  # type: ignore[arg-type]
    assert off.get("/jobs").text != off.get("/jobs").text


def test_write_counter_moves_at_each_write_its_commit_and_after_it_not_at_reads(tmp_path: Path) -> None:
    engine = make_engine(f"sqlite:///{tmp_path / 'c.sqlite'}")
    counter = WriteCounter()
    counter.watch(engine)
    with engine.begin() as conn:
        conn.execute(text("CREATE TABLE t (x INTEGER)"))
    base = counter.total
    with engine.begin() as conn:
        conn.execute(text("SELECT 1"))
    assert counter.total == base
    conn = engine.connect()
    conn.execute(text("INSERT INTO t VALUES (1)"))
    assert counter.total == base + 1
    conn.commit()
    assert counter.total == base + 2
    conn.close()  # back to the pool, after the database committed: an answer made in between is dropped too
    assert counter.total == base + 3
    with engine.connect() as conn:
        conn.execute(text("  update t SET x = 2"))
        conn.rollback()
    assert counter.total == base + 4  # the statement only: nothing was committed
    with engine.begin() as conn:
        conn.execute(text("SELECT * FROM t"))
    assert counter.total == base + 4  # the rolled-back write leaves no mark for the next commit
    with Session(engine) as s, s.begin():  # the scheduler's way: a session's transaction
        s.execute(text("DELETE FROM t"))
    assert counter.total == base + 7
    engine.dispose()


def test_concurrent_misses_of_one_answer_make_it_once() -> None:
    import asyncio

    import httpx

    calls: list[str] = []

    async def slow(scope: dict, receive: object, send: object) -> None:  # type: ignore[type-arg]
        calls.append(scope["path"])
        await asyncio.sleep(0.05)
        await send({"type": "http.response.start", "status": 200, "headers": []})  # type: ignore[operator]
        await send({"type": "http.response.body", "body": b"answer"})  # type: ignore[operator]

    async def many() -> list[httpx.Response]:
        transport = httpx.ASGITransport(app=ReadCache(slow, WriteCounter(), max_age_s=5.0))  # type: ignore[arg-type]
        async with httpx.AsyncClient(transport=transport, base_url="http://api") as c:
            return await asyncio.gather(*[c.get("/jobs/1") for _ in range(20)], c.get("/jobs/2"))

    replies = asyncio.run(many())
    assert [r.text for r in replies] == ["answer"] * 21
    assert sorted(calls) == ["/jobs/1", "/jobs/2"]
    assert sum(r.headers["x-read-cache"] == "miss" for r in replies) == 2


def test_a_request_after_a_write_does_not_wait_for_an_answer_begun_before_it() -> None:
    import asyncio

    import httpx

    counter = WriteCounter()
    state = ["before"]

    async def slow(scope: dict, receive: object, send: object) -> None:  # type: ignore[type-arg]
        seen = state[0]  # what the database says when the answer is made
        await asyncio.sleep(0.05)
        await send({"type": "http.response.start", "status": 200, "headers": []})  # type: ignore[operator]
        await send({"type": "http.response.body", "body": seen.encode()})  # type: ignore[operator]

    async def race() -> tuple[httpx.Response, httpx.Response, httpx.Response]:
        transport = httpx.ASGITransport(app=ReadCache(slow, counter, max_age_s=5.0))  # type: ignore[arg-type]
        async with httpx.AsyncClient(transport=transport, base_url="http://api") as c:
            first = asyncio.ensure_future(c.get("/jobs"))
            await asyncio.sleep(0.01)
            state[0] = "after"
            counter.bump()  # a write committed while the first answer is being made
            second = await c.get("/jobs")
            return await first, second, await c.get("/jobs")

    first, second, third = asyncio.run(race())
    assert (first.text, second.text, third.text) == ("before", "after", "after")


def counter_of(client: TestClient) -> WriteCounter:
    return cache_of(client)._counter  # type: ignore[attr-defined]


def finish_one_job(client: TestClient) -> tuple[int, int]:
    """A job of one episode, run to its end through the scheduler: (job id, episode id)."""
    r = client.post("/jobs", json={"agent": "random", "split": "test", "max_episodes": 1}, headers=AUTH)
    assert r.status_code == 201, r.text
    job = int(r.json()["id"])
    s = scheduler_of(client)
    g = s.request_lease("sim-1", ["agent-1"])
    assert g is not None and g.job_id == job
    assert s.report_result(g.lease_id, g.job_id, g.episode_key, metrics(), [[0, 0, 0]]).stored
    assert client.get(f"/jobs/{job}").json()["state"] == "done"
    return job, int(client.get(f"/jobs/{job}/episodes").json()["items"][0]["id"])


def states(client: TestClient, paths: list[str]) -> list[str]:
    return [client.get(p).headers.get("x-read-cache", "none") for p in paths]


def test_a_finished_jobs_pages_stay_cached_while_another_job_writes(client: TestClient) -> None:
    done, episode = finish_one_job(client)
    theirs = [f"/jobs/{done}", f"/jobs/{done}/results", f"/jobs/{done}/episodes", f"/jobs/{done}/results.csv",
              f"/episodes/{episode}", f"/dashboard/jobs/{done}", f"/dashboard/episodes/{episode}"]
    running = submit(client)
    ours = [f"/jobs/{running}", f"/jobs/{running}/results", f"/dashboard/jobs/{running}", "/jobs", "/dashboard", "/workers"]
    states(client, theirs + ours)
    assert states(client, theirs + ours) == ["hit"] * len(theirs + ours)
    s = scheduler_of(client)
    g = s.request_lease("sim-1", ["agent-1"])  # the running job's lease (and the sim worker's last_seen)
    assert g is not None and g.job_id == running
    assert s.report_result(g.lease_id, g.job_id, g.episode_key, metrics(), [[0, 0, 0]]).stored
    assert states(client, theirs) == ["hit"] * len(theirs)
    assert states(client, ours) == ["miss"] * len(ours)
    assert client.get(f"/jobs/{running}/results").json()["episodes"] == 1
    assert client.get("/workers").json()[0]["id"] == "sim-1"
    s.request_lease("sim-2", ["agent-1"])  # another lease of the running job: still nothing of the finished one
    assert states(client, theirs) == ["hit"] * len(theirs)


def test_writes_the_counter_cannot_place_drop_every_answer(client: TestClient) -> None:
    done, episode = finish_one_job(client)
    paths = [f"/jobs/{done}", f"/episodes/{episode}"]
    states(client, paths)
    s = scheduler_of(client)
    with s.sessions.begin() as ses:  # raw SQL through a session: its rows are unknown
        ses.execute(text("UPDATE jobs SET priority = 7 WHERE id = :id"), {"id": done})
    assert states(client, paths) == ["miss", "miss"]
    assert client.get(f"/jobs/{done}").json()["priority"] == 7
    with s.engine.begin() as conn:  # not through the scheduler's sessions at all
        conn.execute(text("UPDATE jobs SET priority = 3 WHERE id = :id"), {"id": done})
    assert states(client, paths) == ["miss", "miss"]
    assert client.get(f"/jobs/{done}").json()["priority"] == 3


def test_write_counter_places_orm_writes_in_their_jobs(client: TestClient) -> None:
    done, _ = finish_one_job(client)
    running = submit(client)
    counter = counter_of(client)
    before_done, before_running, everything = counter.stamp(done), counter.stamp(running), counter.everything
    s = scheduler_of(client)
    g = s.request_lease("sim-1", ["agent-1"])
    assert g is not None
    assert counter.current(before_done, done) and not counter.current(before_running, running)
    assert counter.everything == everything
    idle = counter.stamp(running)
    assert s.request_lease("sim-1", ["agent-1"]) is not None  # a second episode of it
    assert not counter.current(idle, running)
    mid, lists = counter.stamp(running), counter.stamp(None)
    s.worker_alive("agent-7", "agent")
    assert counter.current(mid, running)  # a worker's row only: no job's answers change...
    assert not counter.current(lists, None)  # ...but the lists (/workers, /dashboard) do
    assert counter.everything == everything


def lagging_client(tmp_path: Path, lag_s: float) -> tuple[TestClient, list[float]]:
    """A client of an api whose read cache keeps answers 60 s, lets workers' progress lag by `lag_s`, and reads
    the returned fake clock (seconds)."""
    settings = api_settings(tmp_path, read_cache_s=60.0, read_cache_lag_s=lag_s)
    make_split(settings.episodes_dir, per_cell=1)
    client = TestClient(create_app(settings))
    now = [0.0]
    client.__enter__()
    cache_of(client)._clock = lambda: now[0]  # type: ignore[attr-defined]
    return client, now


def test_workers_progress_lags_up_to_lag_s_and_a_jobs_end_shows_at_once(tmp_path: Path) -> None:
    client, now = lagging_client(tmp_path, lag_s=5.0)
    with client:
        r = client.post("/jobs", json={"agent": "random", "split": "test", "max_episodes": 3}, headers=AUTH)
        job = int(r.json()["id"])
        s = scheduler_of(client)
        leases = [s.request_lease("sim-1", ["agent-1"]) for _ in range(3)]  # the first starts the job: shown at once
        assert all(g is not None and g.job_id == job for g in leases)
        pages = [f"/jobs/{job}", f"/jobs/{job}/results", f"/dashboard/jobs/{job}", "/jobs", "/dashboard", "/workers"]
        assert client.get(f"/jobs/{job}").json()["state"] == "running"
        states(client, pages)
        g = leases[0]
        assert g is not None and s.report_result(g.lease_id, g.job_id, g.episode_key, metrics(), [[0, 0, 0]]).stored
        s.worker_alive("agent-7", "agent")
        now[0] = 4.9  # a result that does not end the job, a heartbeat: the answers stand until lag_s old
        assert states(client, pages) == ["hit"] * len(pages)
        assert client.get(f"/jobs/{job}/results").json()["episodes"] == 0
        now[0] = 5.1
        assert states(client, pages) == ["miss"] * len(pages)
        assert client.get(f"/jobs/{job}/results").json()["episodes"] == 1
        assert "agent-7" in [w["id"] for w in client.get("/workers").json()]
        for g in leases[1:]:  # the last result ends the job: every page of it, and the lists, at once
            assert g is not None and s.report_result(g.lease_id, g.job_id, g.episode_key, metrics(), [[0, 0, 0]]).stored
        assert states(client, pages) == ["miss"] * len(pages)
        assert client.get(f"/jobs/{job}").json()["state"] == "done"
        assert client.get(f"/jobs/{job}/results").json()["episodes"] == 3


def test_with_no_lag_every_progress_write_drops_its_answers(tmp_path: Path) -> None:
    client, now = lagging_client(tmp_path, lag_s=0.0)
    with client:
        job = submit(client)
        s = scheduler_of(client)
        g = s.request_lease("sim-1", ["agent-1"])
        pages = [f"/jobs/{job}/results", "/jobs"]
        states(client, pages)
        assert g is not None and s.report_result(g.lease_id, g.job_id, g.episode_key, metrics(), [[0, 0, 0]]).stored
        assert states(client, pages) == ["miss", "miss"]


def test_a_rest_write_shows_at_once_where_the_same_write_from_a_worker_may_lag(tmp_path: Path) -> None:
    client, now = lagging_client(tmp_path, lag_s=5.0)
    with client:
        r = client.post("/jobs", json={"agent": "random", "split": "test", "hf_mode": "human"}, headers=AUTH)
        job = int(r.json()["id"])
        s = scheduler_of(client)
        g = s.request_lease("sim-1", ["agent-1"])
        assert g is not None
        episode = next(e["id"] for e in client.get(f"/jobs/{job}/episodes").json()["items"] if e["episode_key"] == g.episode_key)
        page = f"/episodes/{episode}"
        states(client, [page])
        s.add_intervention(job, g.episode_key, 3, "toward")  # as the bus bridge would store one: may lag
        assert states(client, [page]) == ["hit"]
        r = client.post(f"/jobs/{job}/interventions", json={"episode_key": g.episode_key, "node_id": 4, "kind": "away"},
                        headers=AUTH)
        assert r.status_code == 201, r.text
        assert states(client, [page]) == ["miss"]  # the route's write, in the request's context: at once
        assert [n["node_id"] for n in client.get(page).json()["interventions"]] == [3, 4]


def test_a_finished_jobs_and_episodes_pages_outlive_the_age_limit_until_settled_max_age(tmp_path: Path) -> None:
    settings = api_settings(tmp_path, read_cache_s=1.0, read_cache_lag_s=1.0)
    make_split(settings.episodes_dir, per_cell=1)
    with TestClient(create_app(settings)) as client:
        now = [0.0]
        cache_of(client)._clock = lambda: now[0]  # type: ignore[attr-defined]
        done, episode = finish_one_job(client)
        running = submit(client)
        settled_pages = [f"/jobs/{done}", f"/jobs/{done}/results", f"/episodes/{episode}", f"/dashboard/jobs/{done}",
                         f"/dashboard/episodes/{episode}"]
        live_pages = [f"/jobs/{running}", f"/jobs/{running}/results", f"/dashboard/jobs/{running}", "/jobs",
                      f"/jobs/{done}/episodes"]  # (a job's episode list is not marked settled)
        states(client, settled_pages + live_pages)
        now[0] = 59.0
        assert states(client, settled_pages) == ["hit"] * len(settled_pages)
        assert states(client, live_pages) == ["miss"] * len(live_pages)
        now[0] = 61.0
        assert states(client, settled_pages) == ["miss"] * len(settled_pages)
        with scheduler_of(client).sessions.begin() as ses:  # a write it cannot place still drops them at once
            ses.execute(text("UPDATE jobs SET priority = 5 WHERE id = :id"), {"id": done})
        assert states(client, settled_pages) == ["miss"] * len(settled_pages)
        assert client.get(f"/jobs/{done}").json()["priority"] == 5

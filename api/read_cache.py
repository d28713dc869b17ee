"""A short-lived cache of the api's read answers, dropped by the writes to the database that can change them.

Many pollers (dashboards, scripts following a job) mostly ask what the previous poll was just told, and every
answer costs a query, a model or template render and the scheduler's lock, which the bus bridge needs for leases
and results: under 200 clients the job lost a third of its throughput (bench/bench_rest_load.py). Here a GET of
a path whose answer depends only on its path, its query and the database is answered from memory while

- no write that can change it was committed through the api's engine since it was made (WriteCounter: exact
  while this api is the database's only writer, as with the embedded SQLite), and
- the answer is at most `max_age_s` old (what bounds staleness for anything the counter cannot see: another
  writer on a shared database, ages and ETAs computed from the clock).

Which writes can change an answer: an answer about one job (/jobs/{id}..., /dashboard/jobs/{id}, and an episode's
pages, whose route names the episode's job: `belongs_to_job`) reads only that job's rows, so it is dropped by a
write to that job's rows or by a write the counter cannot place; every other answer (lists, workers, the dashboard)
is dropped by any write. A running job's results then leave a finished job's pages cached.

Workers' progress may lag by up to `lag_s`: a write made outside a REST request that changes no job's state (a
lease granted or renewed, a result that does not end its job, a frame, a worker's heartbeat) leaves the answers it
would change in use until they are `lag_s` old, so a page of a running job is made at most about once per `lag_s`
whatever the rate of its results, instead of after each one. Everything else drops them at once: a write made
while answering a REST request (submit, cancel, an intervention: a client reads its own writes), a change of a
job's state or a new or deleted job (a job seen done has every result in its pages), and unplaced writes.

Answers that no longer change, a finished job's or episode's pages (their routes call `settled`), are kept past
the age limit, up to `settled_max_age_s` (60 s), while no write drops them: nothing the api does writes to a
finished job's rows again, and the limit still bounds what an unseen writer could change.

Concurrent misses of one key are computed once (the others wait for it, unless a write came between). Answers
carry an ETag, and a request whose If-None-Match names the current one gets 304 without a body.
"""

from __future__ import annotations

import asyncio
import contextvars
import hashlib
import re
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from sqlalchemy import Engine, event, inspect
from sqlalchemy.orm import ORMExecuteState, Session, sessionmaker

from services.db.models import EpisodeFrame, EpisodeTask, Intervention, Job, LeaseRecord, Result, Worker

ASGIApp = Callable[..., Any]

# paths whose answer is a function of the path, the query and the database (not of headers, the bus or the
# live view); /episodes/{id}/live, /health and static files are never cached
CACHED_PATHS = re.compile(
    r"^/(jobs|workers|dashboard|dashboard/compare"
    r"|jobs/\d+|jobs/\d+/episodes|jobs/\d+/results|jobs/\d+/results\.csv"
    r"|episodes/\d+|dashboard/jobs/\d+|dashboard/episodes/\d+)$"
)
# of those, the answers about one job named in the path; an episode's pages name theirs with belongs_to_job
JOB_PATH = re.compile(r"^/(?:dashboard/)?jobs/(\d+)")
_STATE_JOB = "read_cache_job"  # the request.state attribute belongs_to_job sets
_STATE_SETTLED = "read_cache_settled"  # and the one settled sets
_WRITES = ("INSERT", "UPDATE", "DELETE", "REPLAC")  # REPLAC: REPLACE, cut to the six letters compared
_WROTE = "feudalnav_read_cache_wrote"  # keys in the pooled connection's info dict
_COMMITTED = "feudalnav_read_cache_committed"
_SCOPE = "feudalnav_read_cache_scope"
# rows that no answer about a job reads (a worker's liveness, the lease ledger the grant checks read)
_NO_JOB_ROWS = (Worker, LeaseRecord)
# set while the app answers a request that may write (ReadCache sets it): what it writes drops answers at once
_IN_REST_WRITE: contextvars.ContextVar[bool] = contextvars.ContextVar("feudalnav_read_cache_rest_write", default=False)


def belongs_to_job(request: Any, job_id: int) -> None:
    """Mark the answer being made as one about `job_id` only (a route's `request`): it then survives writes to
    other jobs. Only for answers that read no row of another job and no table but the job's own."""
    setattr(request.state, _STATE_JOB, int(job_id))


def settled(request: Any, is_settled: bool = True) -> None:
    """Mark the answer being made (a route's `request`) as one that no longer changes through the api: a page of
    a job or an episode in a final state. It is then kept up to the cache's `settled_max_age_s`."""
    setattr(request.state, _STATE_SETTLED, bool(is_settled))


class _TxScope:
    """What one session transaction wrote (from its flushes): the jobs whose rows it wrote, of those the jobs
    whose writes must show at once (`strict_jobs`: a state change, a new or deleted job, a REST request's writes),
    whether anything else it wrote must (`strict`), and `unplaced`: it also wrote something the counter cannot
    place (a Core DML statement, a row of an unknown kind), so every answer must go."""

    __slots__ = ("jobs", "strict_jobs", "strict", "unplaced")

    def __init__(self) -> None:
        self.jobs: set[int] = set()
        self.strict_jobs: set[int] = set()
        self.strict = False
        self.unplaced = False


@dataclass(frozen=True)
class Written:
    """One committed transaction's writes, as the counter places them (see _TxScope)."""

    jobs: frozenset[int]
    strict_jobs: frozenset[int] = frozenset()
    strict: bool = True


@dataclass(frozen=True)
class Stamp:
    """The counts an answer was made under: `total` (every write), `strict` (writes that must show at once),
    `everything` (writes not placed in jobs), and its job's own counts (all and strict)."""

    total: int
    strict: int
    everything: int
    job: int
    job_strict: int


class WriteCounter:
    """Counts committed writes through the engine (and session factory) it watches.

    Every committed write moves `total`; one whose rows all belong to known jobs (the ORM objects its session
    flushed) moves those jobs' counts, and any other moves `everything`; of those, the writes that must show at
    once (module docstring) move `strict` and their jobs' strict counts too. A write counts when its transaction
    commits (SQLAlchemy's commit event fires just before the database commits) and again when that connection
    goes back to the pool, which is after the commit: an answer that read the state before the commit is
    dropped then. (The api's sessions all return their connection when their transaction ends.) An
    INSERT/UPDATE/DELETE also moves `total` as it runs, for a connection shared across sessions (in-memory
    SQLite's one connection, for tests), where other readers see it before the commit; answers about one job
    are not covered there."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.total = 0
        self.strict = 0
        self.everything = 0
        self._jobs: dict[int, int] = {}
        self._jobs_strict: dict[int, int] = {}

    def stamp(self, job_id: int | None) -> Stamp:
        if job_id is None:
            return Stamp(self.total, self.strict, self.everything, 0, 0)
        return Stamp(self.total, self.strict, self.everything, self._jobs.get(job_id, 0), self._jobs_strict.get(job_id, 0))

    def current(self, stamp: Stamp, job_id: int | None, progress_ok: bool = False) -> bool:
        """Whether an answer made under `stamp` (about `job_id`, None: not about one job) still holds; with
        `progress_ok`, writes that need not show at once are let pass."""
        if job_id is None:
            return stamp.strict == self.strict and (progress_ok or stamp.total == self.total)
        if stamp.everything != self.everything or stamp.job_strict != self._jobs_strict.get(job_id, 0):
            return False
        return progress_ok or stamp.job == self._jobs.get(job_id, 0)

    def bump(self, written: Written | None = None) -> None:
        """A committed write (None: unplaced, the default)."""
        with self._lock:
            self.total += 1
            if written is None:
                self.everything += 1
                self.strict += 1
                return
            if written.strict or written.strict_jobs:
                self.strict += 1
            for job_id in written.jobs:
                self._jobs[job_id] = self._jobs.get(job_id, 0) + 1
            for job_id in written.strict_jobs:
                self._jobs_strict[job_id] = self._jobs_strict.get(job_id, 0) + 1

    def watch(self, engine: Engine, sessions: sessionmaker[Session] | None = None) -> None:
        """Count the writes through `engine`; writes through `sessions` are placed in jobs, all others unplaced."""
        event.listen(engine, "after_cursor_execute", self._executed)
        event.listen(engine, "commit", self._committed)
        event.listen(engine, "rollback", self._rolled_back)
        event.listen(engine, "checkin", self._checked_in)
        if sessions is not None:
            event.listen(sessions, "after_begin", self._session_began)
            event.listen(sessions, "after_transaction_end", self._session_ended)
            event.listen(sessions, "after_flush", self._flushed)
            event.listen(sessions, "do_orm_execute", self._orm_executed)

    # ---- session side: which jobs a transaction's writes belong to
    @staticmethod
    def _scope_of(session: Session) -> _TxScope:
        scope = session.info.get(_SCOPE)
        if scope is None:
            scope = session.info[_SCOPE] = _TxScope()
        return scope

    def _session_began(self, session: Session, transaction: Any, connection: Any) -> None:
        # (a statement may have marked the scope before the transaction took its connection)
        connection.info[_SCOPE] = self._scope_of(session)

    def _session_ended(self, session: Session, transaction: Any) -> None:
        if transaction.parent is None:  # the next transaction starts with nothing written
            session.info.pop(_SCOPE, None)

    def _flushed(self, session: Session, flush_context: Any) -> None:
        # (after_flush: new, dirty and deleted, and the attributes' history, are still those of the flush)
        scope = self._scope_of(session)
        rest = _IN_REST_WRITE.get()
        scope.strict = scope.strict or rest
        for obj in (*session.new, *session.dirty, *session.deleted):
            if isinstance(obj, Job):
                scope.jobs.add(obj.id)
                if rest or obj in session.new or obj in session.deleted or inspect(obj).attrs.state.history.has_changes():
                    scope.strict_jobs.add(obj.id)
            elif isinstance(obj, (EpisodeTask, Result, Intervention, EpisodeFrame)) and obj.job_id is not None:
                scope.jobs.add(obj.job_id)
                if rest:
                    scope.strict_jobs.add(obj.job_id)
            elif not isinstance(obj, _NO_JOB_ROWS):
                scope.unplaced = True

    def _orm_executed(self, state: ORMExecuteState) -> None:
        if not state.is_select:  # Core DML or raw SQL through a session: which rows it wrote is unknown
            self._scope_of(state.session).unplaced = True

    # ---- engine side: when they count
    def _executed(self, conn: Any, cursor: Any, statement: str, parameters: Any, context: Any, executemany: bool) -> None:
        if statement.lstrip()[:6].upper() in _WRITES:
            conn.info[_WROTE] = True
            with self._lock:
                self.total += 1

    def _committed(self, conn: Any) -> None:
        scope: _TxScope | None = conn.info.pop(_SCOPE, None)
        if conn.info.pop(_WROTE, False):
            written = (None if scope is None or scope.unplaced
                       else Written(frozenset(scope.jobs), frozenset(scope.strict_jobs), scope.strict))
            conn.info[_COMMITTED] = (written,)
            self.bump(written)

    def _rolled_back(self, conn: Any) -> None:
        conn.info.pop(_WROTE, None)
        conn.info.pop(_SCOPE, None)

    def _checked_in(self, dbapi_connection: Any, record: Any) -> None:
        committed = record.info.pop(_COMMITTED, None) if record is not None else None
        if committed is not None:
            self.bump(committed[0])


@dataclass(frozen=True)
class _Answer:
    stamp: Stamp
    job: int | None  # the job it is about, None: not about one job
    made_at: float
    max_age_s: float
    headers: list[tuple[bytes, bytes]]
    body: bytes
    etag: bytes


class ReadCache:
    """ASGI middleware: GETs of CACHED_PATHS answered from memory (see the module docstring); `max_age_s` <= 0
    turns it off, `lag_s` <= 0 drops answers at every write that can change them, `settled_max_age_s` is the age
    limit of settled answers. At most `max_bytes` of answers are kept, the least recently used dropped first."""

    def __init__(
        self,
        app: ASGIApp,
        counter: WriteCounter,
        *,
        max_age_s: float = 1.0,
        lag_s: float = 0.0,
        settled_max_age_s: float = 60.0,
        max_bytes: int = 32 << 20,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.app = app
        self._counter = counter
        self._max_age_s = max_age_s
        self._lag_s = lag_s
        self._settled_max_age_s = max(settled_max_age_s, max_age_s)
        self._max_bytes = max_bytes
        self._clock = clock
        self._answers: OrderedDict[tuple[str, bytes], _Answer] = OrderedDict()
        self._bytes = 0
        # key -> (total write count when its making began, its future)
        self._pending: dict[tuple[str, bytes], tuple[int, asyncio.Future[_Answer | None]]] = {}

    async def __call__(self, scope: dict[str, Any], receive: Any, send: Any) -> None:
        if scope["type"] == "http" and scope["method"] not in ("GET", "HEAD", "OPTIONS"):
            token = _IN_REST_WRITE.set(True)  # (the route's thread runs in a copy of this context)
            try:
                await self.app(scope, receive, send)
            finally:
                _IN_REST_WRITE.reset(token)
            return
        if self._max_age_s <= 0 or scope["type"] != "http" or scope["method"] != "GET" or not CACHED_PATHS.match(scope["path"]):
            await self.app(scope, receive, send)
            return
        key = (scope["path"], scope.get("query_string", b""))
        answer = self._fresh(key)
        if answer is not None:
            await _reply(answer, scope, send, b"hit")
            return
        pending = self._pending.get(key)
        # the same answer is being made from the database as it is now: wait for it rather than make it again
        if pending is not None and pending[0] == self._counter.total:
            answer = await asyncio.shield(pending[1])
            if answer is not None:
                await _reply(answer, scope, send, b"hit")
                return
            await self.app(scope, receive, send)
            return
        future: asyncio.Future[_Answer | None] = asyncio.get_running_loop().create_future()
        before = self._counter.stamp(None)  # before the app reads: a write while it reads keeps the answer out
        self._pending[key] = (before.total, future)
        answer = None
        try:
            answer = await self._make(key, before, scope, receive, send)
        finally:
            if self._pending.get(key, (None, None))[1] is future:
                del self._pending[key]
            future.set_result(answer)

    def _fresh(self, key: tuple[str, bytes]) -> _Answer | None:
        answer = self._answers.get(key)
        if answer is None:
            return None
        age = self._clock() - answer.made_at
        progress_ok = self._lag_s > 0 and age <= self._lag_s
        if age > answer.max_age_s or not self._counter.current(answer.stamp, answer.job, progress_ok):
            self._drop(key)
            return None
        self._answers.move_to_end(key)
        return answer

    async def _make(self, key: tuple[str, bytes], before: Stamp, scope: dict[str, Any], receive: Any,
                    send: Any) -> _Answer | None:
        """Run the app (its answer held back until complete), keep a 200 answer unless a write came while it was
        made (it may or may not show it), send it."""
        made_at = self._clock()
        start: dict[str, Any] = {}
        body: list[bytes] = []

        async def hold(message: dict[str, Any]) -> None:
            if message["type"] == "http.response.start":
                start.update(message)
            elif message["type"] == "http.response.body":
                body.append(message.get("body", b""))

        state = scope.setdefault("state", {})  # where belongs_to_job leaves its mark (request.state)
        await self.app(scope, receive, hold)
        content = b"".join(body)
        if start.get("status") != 200:
            await send(start)
            await send({"type": "http.response.body", "body": content})
            return None
        headers = [(k, v) for k, v in start.get("headers", []) if k.lower() not in (b"etag", b"cache-control")]
        path_job = JOB_PATH.match(scope["path"])
        job = int(path_job.group(1)) if path_job else state.get(_STATE_JOB)
        max_age_s = self._settled_max_age_s if state.get(_STATE_SETTLED) else self._max_age_s
        answer = _Answer(self._counter.stamp(job), job, made_at, max_age_s, headers, content,
                         b'"' + hashlib.blake2b(content, digest_size=12).hexdigest().encode() + b'"')
        if answer.stamp.total == before.total:
            self._keep(key, answer)
        await _reply(answer, scope, send, b"miss")
        return answer

    def _keep(self, key: tuple[str, bytes], answer: _Answer) -> None:
        if len(answer.body) > self._max_bytes:
            return
        self._drop(key)
        self._answers[key] = answer
        self._bytes += len(answer.body)
        while self._bytes > self._max_bytes:
            self._drop(next(iter(self._answers)))

    def _drop(self, key: tuple[str, bytes]) -> None:
        answer = self._answers.pop(key, None)
        if answer is not None:
            self._bytes -= len(answer.body)


def _if_none_match(scope: dict[str, Any]) -> bytes | None:
    for name, value in scope.get("headers", []):
        if name == b"if-none-match":
            return value
    return None


async def _reply(answer: _Answer, scope: dict[str, Any], send: Any, state: bytes) -> None:
    extra = [(b"etag", answer.etag), (b"cache-control", b"no-cache"), (b"x-read-cache", state)]
    tags = _if_none_match(scope)
    if tags is not None and (answer.etag in [t.strip() for t in tags.split(b",")] or tags.strip() == b"*"):
        await send({"type": "http.response.start", "status": 304, "headers": extra})
        await send({"type": "http.response.body", "body": b""})
        return
    await send({"type": "http.response.start", "status": 200, "headers": answer.headers + extra})
    await send({"type": "http.response.body", "body": answer.body})

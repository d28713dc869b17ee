"""A short-lived cache of the api's read answers, dropped by any write to the database.

Many pollers (dashboards, scripts following a job) mostly ask what the previous poll was just told, and every
answer costs a query, a model or template render and the scheduler's lock, which the bus bridge needs for leases
and results: under 200 clients the job lost a third of its throughput (bench/bench_rest_load.py). Here a GET of
a path whose answer depends only on its path, its query and the database is answered from memory while

- no write was committed through the api's engine since the answer was made (WriteCounter: exact while this api
  is the database's only writer, as with the embedded SQLite), and
- the answer is at most `max_age_s` old (what bounds staleness for anything the counter cannot see: another
  writer on a shared database, ages and ETAs computed from the clock).

Concurrent misses of one key are computed once (the others wait for it, unless a write came between). Answers
carry an ETag, and a request whose If-None-Match names the current one gets 304 without a body.
"""

from __future__ import annotations

import asyncio
import hashlib
import re
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from sqlalchemy import Engine, event

ASGIApp = Callable[..., Any]

# paths whose answer is a function of the path, the query and the database (not of headers, the bus or the
# live view); /episodes/{id}/live, /health and static files are never cached
CACHED_PATHS = re.compile(
    r"^/(jobs|workers|dashboard|dashboard/compare"
    r"|jobs/\d+|jobs/\d+/episodes|jobs/\d+/results|jobs/\d+/results\.csv"
    r"|episodes/\d+|dashboard/jobs/\d+|dashboard/episodes/\d+)$"
)
_WRITES = ("INSERT", "UPDATE", "DELETE", "REPLAC")  # REPLAC: REPLACE, cut to the six letters compared
_WROTE = "feudalnav_read_cache_wrote"  # keys in the pooled connection's info dict
_COMMITTED = "feudalnav_read_cache_committed"


class WriteCounter:
    """Counts writes through the engines it watches. An answer made while the count is n is kept only while the
    count is n, so the count must move after every committed write: when an INSERT/UPDATE/DELETE runs, when its
    transaction commits (SQLAlchemy's commit event fires just before the database commits) and again when that
    connection goes back to the pool, which is after the commit: an answer that read the state before the commit
    is dropped then. (The api's sessions all return their connection when their transaction ends.)"""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._value = 0

    @property
    def value(self) -> int:
        return self._value

    def bump(self) -> None:
        with self._lock:
            self._value += 1

    def watch(self, engine: Engine) -> None:
        event.listen(engine, "after_cursor_execute", self._executed)
        event.listen(engine, "commit", self._committed)
        event.listen(engine, "rollback", self._rolled_back)
        event.listen(engine, "checkin", self._checked_in)

    def _executed(self, conn: Any, cursor: Any, statement: str, parameters: Any, context: Any, executemany: bool) -> None:
        if statement.lstrip()[:6].upper() in _WRITES:
            conn.info[_WROTE] = True
            self.bump()

    def _committed(self, conn: Any) -> None:
        if conn.info.pop(_WROTE, False):
            conn.info[_COMMITTED] = True
            self.bump()

    def _rolled_back(self, conn: Any) -> None:
        conn.info.pop(_WROTE, None)

    def _checked_in(self, dbapi_connection: Any, record: Any) -> None:
        if record is not None and record.info.pop(_COMMITTED, False):
            self.bump()


@dataclass(frozen=True)
class _Answer:
    generation: int
    made_at: float
    headers: list[tuple[bytes, bytes]]
    body: bytes
    etag: bytes


class ReadCache:
    """ASGI middleware: GETs of CACHED_PATHS answered from memory (see the module docstring); `max_age_s` <= 0
    turns it off. At most `max_bytes` of answers are kept, the least recently used dropped first."""

    def __init__(
        self,
        app: ASGIApp,
        counter: WriteCounter,
        *,
        max_age_s: float = 1.0,
        max_bytes: int = 32 << 20,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.app = app
        self._counter = counter
        self._max_age_s = max_age_s
        self._max_bytes = max_bytes
        self._clock = clock
        self._answers: OrderedDict[tuple[str, bytes], _Answer] = OrderedDict()
        self._bytes = 0
        self._pending: dict[tuple[str, bytes], tuple[int, asyncio.Future[_Answer | None]]] = {}

    async def __call__(self, scope: dict[str, Any], receive: Any, send: Any) -> None:
        if (self._max_age_s <= 0 or scope["type"] != "http" or scope["method"] != "GET"
                or not CACHED_PATHS.match(scope["path"])):
            await self.app(scope, receive, send)
            return
        key = (scope["path"], scope.get("query_string", b""))
        answer = self._fresh(key)
        if answer is not None:
            await _reply(answer, scope, send, b"hit")
            return
        pending = self._pending.get(key)
        # the same answer is being made from the database as it is now: wait for it rather than make it again
        if pending is not None and pending[0] == self._counter.value:
            answer = await asyncio.shield(pending[1])
            if answer is not None:
                await _reply(answer, scope, send, b"hit")
                return
            await self.app(scope, receive, send)
            return
        future: asyncio.Future[_Answer | None] = asyncio.get_running_loop().create_future()
        generation = self._counter.value  # before the app reads: a write while it reads drops the answer
        self._pending[key] = (generation, future)
        answer = None
        try:
            answer = await self._make(key, generation, scope, receive, send)
        finally:
            if self._pending.get(key, (None, None))[1] is future:
                del self._pending[key]
            future.set_result(answer)

    def _fresh(self, key: tuple[str, bytes]) -> _Answer | None:
        answer = self._answers.get(key)
        if answer is None:
            return None
        if answer.generation != self._counter.value or self._clock() - answer.made_at > self._max_age_s:
            self._drop(key)
            return None
        self._answers.move_to_end(key)
        return answer

    async def _make(self, key: tuple[str, bytes], generation: int, scope: dict[str, Any], receive: Any,
                    send: Any) -> _Answer | None:
        """Run the app (its answer held back until complete), keep a 200 answer, send it."""
        made_at = self._clock()
        start: dict[str, Any] = {}
        body: list[bytes] = []

        async def hold(message: dict[str, Any]) -> None:
            if message["type"] == "http.response.start":
                start.update(message)
            elif message["type"] == "http.response.body":
                body.append(message.get("body", b""))

        await self.app(scope, receive, hold)
        content = b"".join(body)
        if start.get("status") != 200:
            await send(start)
            await send({"type": "http.response.body", "body": content})
            return None
        headers = [(k, v) for k, v in start.get("headers", []) if k.lower() not in (b"etag", b"cache-control")]
        answer = _Answer(generation, made_at, headers, content, b'"' + hashlib.blake2b(content, digest_size=12).hexdigest().encode() + b'"')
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

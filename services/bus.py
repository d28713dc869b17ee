"""The Zenoh bus: every key expression the project uses, session configuration, liveliness helpers.

Key names live here and only here. Zenoh rules the code below follows (REFERENCE.md section 4):
- every Query is dropped (`with query:`) once answered, else the caller's get waits out its timeout;
- no Zenoh calls or blocking work inside callbacks: handlers are channels, drained by threads;
- liveliness subscribers are declared with history=True, so workers already present are reported;
- sessions are closed (`with zenoh.open(conf) as session:`), else a process can hang at exit.
"""

from __future__ import annotations

import json
import logging
import os
import socket
import queue
import threading
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import zenoh
from pydantic import Field

from services.bus_auth import BusAuth, BusAuthSettings
from services.states import WORKER_KINDS

log = logging.getLogger(__name__)

ROOT = "feudalnav"
DEFAULT_PORT = 7447
DEFAULT_ENDPOINT = f"tcp/127.0.0.1:{DEFAULT_PORT}"


# ---------------------------------------------------------------------------------------------- keyspace
class Keys:
    """All key expressions. Ids are checked so that no id can add a chunk or a wildcard to a key."""

    # queryables (api), asked by each sim worker on its own key (api_key): the key names the worker, and the router's
    # access control (services/bus_acl.py) can bind it to the user the session authenticated as
    API_VERBS = ("lease", "result", "failure")  # LeaseRequest -> LeaseReply, ResultReport / FailureReport -> ResultAck
    LIVELINESS_ALL = f"{ROOT}/liveliness/*/*"  # liveliness tokens of every worker
    LIVE_ALL = f"{ROOT}/live/*/*"  # live views of every human-feedback episode (the api subscribes)

    @staticmethod
    def check_id(value: str, what: str = "id") -> str:
        if not value or any(c in value for c in "/*$?#@ ") or len(value) > 128:
            raise ValueError(f"{what} {value!r} must be 1-128 characters without '/', '*', '$', '?', '#', '@' or spaces")
        return value

    @classmethod
    def api_key(cls, verb: str, worker_id: str) -> str:
        """Where sim worker `worker_id` asks the api for a lease (verb "lease") or reports a result or failure."""
        return f"{ROOT}/api/{cls.check_id(worker_id, 'sim worker id')}/{cls._verb(verb)}"

    @classmethod
    def api_all(cls, verb: str) -> str:
        """The api's queryable of one verb, for every sim worker."""
        return f"{ROOT}/api/*/{cls._verb(verb)}"

    @classmethod
    def _verb(cls, verb: str) -> str:
        if verb not in cls.API_VERBS:
            raise ValueError(f"api verb must be one of {cls.API_VERBS}, got {verb!r}")
        return verb

    @classmethod
    def parse_api(cls, key: str) -> tuple[str, str] | None:
        """(sim worker id, verb) of a sim worker's api key; None for anything else, a wildcard key included."""
        ids = cls._ids(key, "api", None, None)
        return (ids[0], ids[1]) if ids is not None and ids[1] in cls.API_VERBS else None

    @classmethod
    def _ids(cls, key: str, *pattern: str | None) -> list[str] | None:
        """The chunks of `key` where `pattern` (after the root) has None, each a valid id, when the other chunks are
        the pattern's; None for any other key, a wildcard key included."""
        parts = str(key).split("/")
        if len(parts) != len(pattern) + 1 or parts[0] != ROOT:
            return None
        ids = []
        for part, want in zip(parts[1:], pattern):
            if want is None:
                try:
                    ids.append(cls.check_id(part))
                except ValueError:
                    return None
            elif part != want:
                return None
        return ids

    @classmethod
    def agent_step(cls, worker_id: str, caller_id: str) -> str:
        """Where sim worker `caller_id` asks agent worker `worker_id` for steps (StepRequest -> StepReply): the key
        names the caller, so that the router's access control can bind it to the asking session's user and the agent
        worker can keep each episode to the sim worker that started it."""
        return f"{ROOT}/agent/{cls.check_id(worker_id, 'agent worker id')}/step/{cls.check_id(caller_id, 'sim worker id')}"

    @classmethod
    def agent_serve(cls, worker_id: str) -> str:
        """Agent worker `worker_id`'s queryable: the step keys of every caller."""
        return f"{ROOT}/agent/{cls.check_id(worker_id, 'agent worker id')}/step/*"

    @classmethod
    def agent_catalog(cls, worker_id: str) -> str:
        """Agent worker `worker_id`'s queryable: the agents it serves (empty query -> AgentCatalog), asked by the api."""
        return f"{ROOT}/agent/{cls.check_id(worker_id, 'agent worker id')}/catalog"

    @classmethod
    def parse_agent_step(cls, key: str) -> tuple[str, str] | None:
        """(agent worker id, sim worker id) of a step key; None for anything else, a wildcard key included."""
        ids = cls._ids(key, "agent", None, "step", None)
        return (ids[0], ids[1]) if ids is not None else None

    # An episode's keys name the sim worker that holds its lease, so that the router's access control can keep a
    # lease's cancels and interventions to that worker, and its live views from it (services/bus_acl.py).
    @classmethod
    def episode_intervention(cls, sim_worker_id: str, lease_id: str) -> str:
        """Publication (api) -> subscriber (sim worker running the lease): Intervention."""
        return f"{cls._episode(sim_worker_id, lease_id)}/intervention"

    @classmethod
    def episode_cancel(cls, sim_worker_id: str, lease_id: str) -> str:
        """Publication (api) -> subscriber (sim worker running the lease): Cancel."""
        return f"{cls._episode(sim_worker_id, lease_id)}/cancel"

    @classmethod
    def episode_all(cls, sim_worker_id: str, lease_id: str) -> str:
        return f"{cls._episode(sim_worker_id, lease_id)}/*"

    @classmethod
    def _episode(cls, sim_worker_id: str, lease_id: str) -> str:
        return f"{ROOT}/episode/{cls.check_id(sim_worker_id, 'sim worker id')}/{cls.check_id(lease_id, 'lease id')}"

    @classmethod
    def live_view(cls, sim_worker_id: str, lease_id: str) -> str:
        """Publication (sim worker running a human-feedback lease) -> subscriber (api): LiveView. Outside
        episode/<sim worker>/<lease>/*, which the sim worker itself listens to."""
        return f"{ROOT}/live/{cls.check_id(sim_worker_id, 'sim worker id')}/{cls.check_id(lease_id, 'lease id')}"

    @classmethod
    def parse_live(cls, key: str) -> tuple[str, str] | None:
        """(sim worker id, lease id) of a live-view key; None for anything else."""
        ids = cls._ids(key, "live", None, None)
        return (ids[0], ids[1]) if ids is not None else None

    @classmethod
    def liveliness(cls, kind: str, worker_id: str) -> str:
        if kind not in WORKER_KINDS:
            raise ValueError(f"worker kind must be one of {WORKER_KINDS}, got {kind!r}")
        return f"{ROOT}/liveliness/{kind}/{cls.check_id(worker_id, 'worker id')}"

    @staticmethod
    def parse_liveliness(key: str) -> tuple[str, str] | None:
        """(kind, worker id) of a liveliness key, None if the key is not one."""
        parts = str(key).split("/")
        if len(parts) == 4 and parts[0] == ROOT and parts[1] == "liveliness" and parts[2] in WORKER_KINDS:
            return parts[2], parts[3]
        return None

    @classmethod
    def parse_episode(cls, key: str) -> tuple[str, str, str] | None:
        """(sim worker id, lease id, topic) of an episode key."""
        ids = cls._ids(key, "episode", None, None, None)
        return (ids[0], ids[1], ids[2]) if ids is not None else None


# ---------------------------------------------------------------------------------------------- settings
class BusSettings(BusAuthSettings):
    """How a process reaches the bus. Workers and a remote api connect; the embedded api router listens.

    The zenoh_* authentication fields come from BusAuthSettings (services/bus_auth.py)."""

    connect: list[str] = Field(default_factory=lambda: [DEFAULT_ENDPOINT], description="router endpoints to connect to")
    listen: list[str] = Field(default_factory=lambda: [f"tcp/127.0.0.1:{DEFAULT_PORT}"], description="endpoints the embedded router listens on")
    shared_memory: bool = Field(default=True, description="use Zenoh shared memory for large payloads on one host")


def check_endpoints(endpoints: Sequence[str], what: str) -> list[str]:
    out = [str(e).strip() for e in endpoints if str(e).strip()]
    if not out:
        raise ValueError(f"{what}: at least one endpoint such as {DEFAULT_ENDPOINT} is needed")
    for e in out:
        proto, sep, rest = e.partition("/")
        if not sep or proto not in ("tcp", "udp", "tls", "quic", "unixsock-stream", "ws") or not rest:
            raise ValueError(f"{what}: endpoint {e!r} must look like tcp/HOST:PORT")
    return out


def _config(mode: str, *, connect: Sequence[str] = (), listen: Sequence[str] = (), shared_memory: bool = True,
            auth: BusAuth | None = None, lease_s: float | None = None) -> zenoh.Config:
    conf = zenoh.Config()
    # No auth or lease given: those of the environment (FEUDALNAV_ZENOH_*), so that every process started with them
    # authenticates and keeps the service's link lease, whichever module opens its session (a bench's, a user's own)
    env = BusAuthSettings() if auth is None or lease_s is None else None
    auth = auth if auth is not None else BusAuth.from_settings(env)
    if lease_s is None and env is not None and "zenoh_lease_s" in env.model_fields_set:
        lease_s = env.zenoh_lease_s
    auth.check_endpoints(listen, mode)
    auth.apply(conf, mode)
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false" if mode == "client" else "true")
    conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    conf.insert_json5("transport/shared_memory/enabled", "true" if shared_memory else "false")
    if lease_s is not None:
        # the lease this process announces: its peer drops the link after that long without a message from it
        conf.insert_json5("transport/link/tx/lease", str(round(lease_s * 1000)))
    if mode == "client":
        # Keep retrying the router forever, so that a worker started before the api (or across an api restart)
        # waits for it instead of failing.
        conf.insert_json5("connect/timeout_ms", "-1")
        conf.insert_json5("connect/exit_on_failure", "false")
        # and try again soon: Zenoh's default backs off to 4 s between tries, so a worker would sit idle for up to
        # that long after the api came back; a try a second at most costs a refused TCP connection
        conf.insert_json5("connect/retry", json.dumps(RECONNECT))
    return conf


def router_config(listen: Sequence[str], *, shared_memory: bool = True, auth: BusAuth | None = None,
                  lease_s: float | None = None) -> zenoh.Config:
    """A router (the api embeds one by default): listens on `listen`, no multicast scouting; with
    `auth.dictionary_file` only the users it lists may connect (None: from the environment); `lease_s`: the link
    lease it announces (None: FEUDALNAV_ZENOH_LEASE_S, else Zenoh's)."""
    return _config("router", listen=check_endpoints(listen, "router listen endpoints"), shared_memory=shared_memory, auth=auth,
                   lease_s=lease_s)


# a client's tries to reach its router: the first 0.25 s after it went, then doubling up to 1 s
RECONNECT = {"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2}


def client_config(connect: Sequence[str], *, shared_memory: bool = True, auth: BusAuth | None = None,
                  lease_s: float | None = None) -> zenoh.Config:
    """A client (workers, a remote api): connects to the router endpoints, no scouting; authenticates with
    `auth`'s user/password (None: from the environment); `lease_s`: the link lease it announces (None:
    FEUDALNAV_ZENOH_LEASE_S, else Zenoh's)."""
    return _config("client", connect=check_endpoints(connect, "connect endpoints"), shared_memory=shared_memory, auth=auth,
                   lease_s=lease_s)


def default_worker_id(kind: str) -> str:
    """kind-HOST-PID: unique per process, readable in logs and in GET /workers."""
    return f"{kind}-{socket.gethostname().split('.')[0]}-{os.getpid()}"


def open_session(conf: zenoh.Config) -> zenoh.Session:
    """Open a session (use as a context manager so that it is closed)."""
    return zenoh.open(conf)


# ---------------------------------------------------------------------------------------------- payloads
class ShmWriter:
    """Puts large payloads in Zenoh shared memory when the platform offers it; plain bytes otherwise.

    Receivers need nothing special: a shared-memory payload reads like any other ZBytes. Across hosts Zenoh
    copies it into the transport itself.
    """

    def __init__(self, pool_bytes: int = 64 << 20, threshold: int = 64 << 10, enabled: bool = True) -> None:
        self.threshold = threshold
        self._provider: Any = None
        self._lock = threading.Lock()
        if enabled:
            try:
                from zenoh import shm

                self._shm = shm
                self._provider = shm.ShmProvider.default_backend(pool_bytes)
            except Exception as err:  # any platform without POSIX shared memory
                log.info("Zenoh shared memory unavailable (%s); sending plain bytes", err)
                self._provider = None

    @property
    def active(self) -> bool:
        return self._provider is not None

    def payload(self, data: bytes | bytearray) -> Any:
        if self._provider is None or len(data) < self.threshold:
            return data
        try:
            with self._lock:
                buf = self._provider.alloc(len(data), self._shm.GarbageCollect())
            buf[0 : len(data)] = data
            return zenoh.ZBytes(buf)
        except Exception as err:  # pool exhausted: plain bytes are always correct
            log.debug("shared memory allocation of %d bytes failed (%s); sending plain bytes", len(data), err)
            return data


def get_one(session: zenoh.Session, key: str, payload: Any, timeout: float) -> bytes | None:
    """One query, the first successful reply's bytes; None on timeout or when nobody answers.

    A reply error is logged and treated as no answer.
    """
    replies = session.get(key, payload=payload, timeout=timeout)
    out: bytes | None = None
    for reply in replies:
        if out is not None:
            continue  # drain the channel so that the query finishes
        if reply.ok is not None:
            out = reply.ok.payload.to_bytes()
        else:
            try:
                err = reply.err.payload.to_string()
            except Exception:
                err = "<binary>"
            log.warning("query on %s answered with an error: %s", key, err)
    return out


# ---------------------------------------------------------------------------------------------- liveliness
@dataclass(frozen=True)
class WorkerEvent:
    kind: str  # "sim" | "agent"
    worker_id: str
    alive: bool


def declare_worker_token(session: zenoh.Session, kind: str, worker_id: str) -> zenoh.LivelinessToken:
    """The worker's liveliness token; it vanishes when the session closes or the process dies."""
    return session.liveliness().declare_token(Keys.liveliness(kind, worker_id))


class LivelinessWatcher:
    """Reports workers coming and going (tokens already present included) to `on_event`, from its own thread.

    `alive(kind)` is the current set of worker ids of that kind.
    """

    def __init__(self, session: zenoh.Session, on_event: Callable[[WorkerEvent], None] | None = None) -> None:
        self._session = session
        self._on_event = on_event
        self._alive: dict[str, set[str]] = {k: set() for k in WORKER_KINDS}
        self._lock = threading.Lock()
        self._sub: Any = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    def start(self) -> "LivelinessWatcher":
        self._queue: "queue.Queue[Any]" = queue.Queue()
        self._sub = self._session.liveliness().declare_subscriber(Keys.LIVELINESS_ALL, self._queue.put, history=True)
        self._thread = threading.Thread(target=self._run, name="liveliness-watcher", daemon=True)
        self._thread.start()
        return self

    def alive(self, kind: str) -> list[str]:
        with self._lock:
            return sorted(self._alive[kind])

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                sample = self._queue.get(timeout=0.2)
            except queue.Empty:
                continue
            parsed = Keys.parse_liveliness(str(sample.key_expr))
            if parsed is None:
                log.warning("ignoring liveliness token on unexpected key %s", sample.key_expr)
                continue
            kind, worker_id = parsed
            alive = sample.kind == zenoh.SampleKind.PUT
            with self._lock:
                known = worker_id in self._alive[kind]
                if alive:
                    self._alive[kind].add(worker_id)
                else:
                    self._alive[kind].discard(worker_id)
            if alive == known:
                continue
            log.info("%s worker %s %s", kind, worker_id, "joined" if alive else "left")
            if self._on_event is not None:
                try:
                    self._on_event(WorkerEvent(kind, worker_id, alive))
                except Exception:
                    log.exception("liveliness handler failed for %s/%s", kind, worker_id)

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if self._sub is not None:
            try:
                self._sub.undeclare()
            except Exception:
                pass
            self._sub = None


@contextmanager
def watching(session: zenoh.Session, on_event: Callable[[WorkerEvent], None] | None = None) -> Iterator[LivelinessWatcher]:
    watcher = LivelinessWatcher(session, on_event).start()
    try:
        yield watcher
    finally:
        watcher.stop()


def queue_handler() -> "tuple[Callable[[Any], None], queue.Queue[Any]]":
    """A Zenoh callback that only enqueues (never blocks), and the queue that a worker thread drains."""
    q: "queue.Queue[Any]" = queue.Queue()
    return q.put, q

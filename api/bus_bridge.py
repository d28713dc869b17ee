"""The api's side of the Zenoh bus: the embedded router, the lease/result/failure queryables, liveliness.

`BusBridge(scheduler, settings).start()` opens a Zenoh session in the api process: a router listening on
`settings.zenoh_listen` (the embedded default), or a client of `settings.zenoh_connect` when an external router
is deployed. It then
- answers LeaseRequest on each sim worker's Keys.api_key("lease", id) with Scheduler.request_lease (the agent
  workers passed are those whose liveliness tokens it sees), ResultReport on its "result" key with
  Scheduler.report_result and FailureReport on its "failure" key with Scheduler.report_failure; each in its own
  thread, draining a channel (no work in callbacks). A message naming another sim worker than the key it came on
  is refused (the key is what the router's access control binds to a user: services/bus_acl.py);
- calls Scheduler.worker_alive / worker_gone as liveliness tokens come and go, and asks each new agent worker for the
  agents it serves (Keys.agent_catalog -> AgentCatalog, Scheduler.worker_offers);
- keeps the newest LiveView of each human-feedback episode (Keys.LIVE_ALL, published by the sim worker running
  it, on a key that names that worker: a view from any other is dropped) for the dashboard: `live_view(lease_id)`;
  a view is dropped when its lease ends or after LIVE_TTL_S silent;
- publishes Cancel on Keys.episode_cancel(holder, lease) once a lease it granted is no longer current (job cancelled,
  lease revoked or timed out), and each intervention on Keys.episode_intervention(holder, lease) (at once through the
  scheduler's intervention listener, and again every second while undelivered: the sim worker drops repeats).
`stop()` undeclares everything and closes the session. Malformed messages get a reply error and a logged error.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import queue
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import zenoh

from services import bus
from services import messages as m
from services.bus_auth import BusAuth, open_listen_warning
from services.episodes import episode_seed
from services.nav_types import MAX_EPISODE_STEPS
from services.states import HfMode

if TYPE_CHECKING:
    from api.scheduler import Scheduler
    from api.settings import ApiSettings

log = logging.getLogger(__name__)

CATALOG_TRIES = 5  # asks for a new agent worker's catalog, 0.2 s more apart each time
CATALOG_TIMEOUT_S = 2.0
LIVE_TTL_S = 120.0  # a live view this old is forgotten (its sim worker went quiet)
MAX_LIVE_VIEWS = 1024  # live views kept at once (the oldest go first)


@dataclass
class _Tracked:
    sim_worker_id: str
    hf_mode: str
    granted_at: float
    last_intervention_check: float = 0.0


class BusBridge:
    def __init__(
        self,
        scheduler: Any,
        settings: Any,
        *,
        max_steps: int = MAX_EPISODE_STEPS,
        run_options: m.RunOptions | None = None,
        sweep_interval_s: float = 0.2,
    ) -> None:
        self.scheduler = scheduler
        self.listen: list[str] = list(getattr(settings, "zenoh_listen", None) or [bus.DEFAULT_ENDPOINT])
        self.connect: list[str] = list(getattr(settings, "zenoh_connect", None) or [])
        self.shared_memory = bool(getattr(settings, "shared_memory", True))
        self.lease_s: float | None = getattr(settings, "zenoh_lease_s", None)
        self.auth = BusAuth.from_settings(settings)  # checked here: a bad credentials file fails before serving
        if self.auth.bind_worker_ids:
            if self.connect:
                raise ValueError("zenoh_bind_worker_ids binds ids on the api's embedded router; an external router takes "
                                 "the access control `feudalnav zenoh-acl DICTIONARY` prints, in its own config")
            self.auth.check_endpoints(self.listen, "router")
        self.max_steps = max_steps
        self.run_options = run_options or m.RunOptions()
        self.sweep_interval_s = sweep_interval_s
        self.session: zenoh.Session | None = None
        self.watcher: bus.LivelinessWatcher | None = None
        self._declared: list[Any] = []  # queryables and the live-view subscriber, undeclared at stop
        self._threads: list[threading.Thread] = []
        self._stop = threading.Event()
        self._leases: dict[str, _Tracked] = {}
        self._gone_sims: set[str] = set()  # sim workers whose liveliness token went (and has not come back)
        self._live: dict[str, tuple[float, m.LiveView]] = {}
        self._lock = threading.Lock()
        self.rejected = 0

    @property
    def embedded_router(self) -> bool:
        return not self.connect

    # ------------------------------------------------------------------------------------ life cycle
    def start(self) -> "BusBridge":
        if self.embedded_router:
            conf = bus.router_config(self.listen, shared_memory=self.shared_memory, auth=self.auth, lease_s=self.lease_s)
            log.info("embedded Zenoh router listening on %s (%s)", ", ".join(self.listen),
                     f"authentication: {self.auth.dictionary_file}" if self.auth.dictionary_file else "no authentication")
            warning = open_listen_warning(self.listen, self.auth)
            if warning:
                log.warning("%s", warning)
                print(f"feudalnav api: {warning}", file=sys.stderr, flush=True)
        else:
            conf = bus.client_config(self.connect, shared_memory=self.shared_memory, auth=self.auth, lease_s=self.lease_s)
            log.info("api connecting to the Zenoh router at %s", ", ".join(self.connect))
        self.session = zenoh.open(conf)
        self._stop.clear()
        self.watcher = bus.LivelinessWatcher(self.session, self._on_worker).start()
        for verb, handler in (("lease", self._lease), ("result", self._result), ("failure", self._failure)):
            callback, inbox = bus.queue_handler()
            self._declared.append(self.session.declare_queryable(bus.Keys.api_all(verb), callback))
            self._spawn(f"bridge-{verb}", self._serve, verb, inbox, handler)
        callback, live_inbox = bus.queue_handler()
        self._declared.append(self.session.declare_subscriber(bus.Keys.LIVE_ALL, callback))
        self._spawn("bridge-live", self._serve_live, live_inbox)
        self._spawn("bridge-sweeper", self._sweep)
        add_listener = getattr(self.scheduler, "add_intervention_listener", None)
        if add_listener is not None:
            add_listener(self._on_intervention)
        return self

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)
        self._threads.clear()
        if self.watcher is not None:
            self.watcher.stop()
            self.watcher = None
        for q in self._declared:
            try:
                q.undeclare()
            except Exception:
                pass
        self._declared.clear()
        if self.session is not None:
            self.session.close()
            self.session = None

    def __enter__(self) -> "BusBridge":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _spawn(self, name: str, target: Callable[..., None], *args: Any) -> None:
        t = threading.Thread(target=target, args=args, name=name, daemon=True)
        self._threads = [other for other in self._threads if other.is_alive()]  # the catalog fetches come and go
        t.start()
        self._threads.append(t)

    # ------------------------------------------------------------------------------------ liveliness
    def _on_worker(self, event: bus.WorkerEvent) -> None:
        if event.kind == "sim":
            with self._lock:  # before the scheduler hears of it: see _holder_gone
                (self._gone_sims.discard if event.alive else self._gone_sims.add)(event.worker_id)
        if event.alive:
            self.scheduler.worker_alive(event.worker_id, event.kind)
            if event.kind == "agent":
                self._spawn(f"catalog-{event.worker_id}", self._fetch_catalog, event.worker_id)
        else:
            released = self.scheduler.worker_gone(event.worker_id)
            if released:
                log.warning("%s worker %s vanished: %d leases back in the queue", event.kind, event.worker_id, released)

    def _fetch_catalog(self, worker_id: str) -> None:
        """Ask a new agent worker which agents it serves (AgentCatalog); one that never answers (a build before
        catalogs) is taken to serve the built-in agents (api.scheduler.catalog)."""
        from api.scheduler.catalog import offers_of

        key = bus.Keys.agent_catalog(worker_id)
        for attempt in range(CATALOG_TRIES):
            if self._stop.is_set() or self.session is None:
                return
            try:
                data = bus.get_one(self.session, key, b"", timeout=CATALOG_TIMEOUT_S)
                msg = m.decode(data, m.AgentCatalog) if data is not None else None
            except m.MessageError as err:
                log.error("agent worker %s sent a catalog that cannot be read: %s", worker_id, err)
                return
            except Exception as err:  # the session is closing
                log.debug("catalog query to %s failed: %s", worker_id, err)
                msg = None
            if msg is not None:
                assert isinstance(msg, m.AgentCatalog)
                if msg.agent_worker_id != worker_id:
                    log.error("the catalog on %s names agent worker %r: ignored", key, msg.agent_worker_id)
                    return
                offers = offers_of(msg)
                self.scheduler.worker_offers(worker_id, offers)
                log.info("agent worker %s serves %s", worker_id, ", ".join(o.name for o in offers) or "no agent")
                return
            self._stop.wait(0.2 * (attempt + 1))
        log.info("agent worker %s announces no catalog (an older build?): taken to serve the built-in agents", worker_id)

    # ------------------------------------------------------------------------------------ queryables
    def _serve(self, verb: str, inbox: "queue.Queue[Any]", handler: Callable[[m.Message], m.Message]) -> None:
        expected = {"lease": m.LeaseRequest, "result": m.ResultReport, "failure": m.FailureReport}[verb]
        while not self._stop.is_set():
            try:
                query = inbox.get(timeout=0.2)
            except queue.Empty:
                continue
            with query:
                key = str(query.key_expr)
                asker = bus.Keys.parse_api(key)
                if asker is None:  # a wildcard: no one worker's key
                    self.rejected += 1
                    log.error("rejected %s asked on %s: the key must name one sim worker", expected.KIND, key)
                    query.reply_err(f"{expected.KIND}: ask on {bus.Keys.api_all(verb).replace('*', '<sim worker id>')}")
                    continue
                payload = query.payload
                try:
                    msg = m.decode(payload.to_bytes() if payload is not None else b"", expected)
                except m.MessageError as err:
                    self.rejected += 1
                    log.error("rejected malformed message on %s: %s", key, err)
                    query.reply_err(f"malformed {expected.KIND}: {err}")
                    continue
                if getattr(msg, "sim_worker_id", None) != asker[0]:
                    self.rejected += 1
                    log.warning("rejected %s on %s: it names sim worker %r", expected.KIND, key, getattr(msg, "sim_worker_id", None))
                    query.reply_err(f"{expected.KIND} names sim worker {getattr(msg, 'sim_worker_id', None)!r} but came on "
                                    f"the key of {asker[0]!r}")
                    continue
                try:
                    reply = handler(msg)
                except Exception as err:  # the database is down, ...: the worker retries
                    log.exception("scheduler failed on %s", key)
                    query.reply_err(f"api error: {type(err).__name__}: {err}")
                    continue
                query.reply(key, m.encode(reply))

    def _lease(self, msg: m.Message) -> m.LeaseReply:
        assert isinstance(msg, m.LeaseRequest)
        agents = self.watcher.alive("agent") if self.watcher is not None else None
        grant = self.scheduler.request_lease(msg.sim_worker_id, agents)
        if grant is None:
            return m.LeaseReply(retry_after_s=0.5)
        if self._holder_gone(msg.sim_worker_id, grant.lease_id):
            return m.LeaseReply(retry_after_s=0.5)
        options = dict(grant.agent_options)
        if getattr(grant, "checkpoint", None):
            options.setdefault("checkpoint", grant.checkpoint)
        self.track(grant.lease_id, msg.sim_worker_id, getattr(grant, "hf_mode", HfMode.NONE))
        return m.LeaseReply(
            lease_id=grant.lease_id,
            job_id=int(grant.job_id),
            episode_key=grant.episode_key,
            episode=dict(grant.episode),
            agent_name=grant.agent,
            agent_options=options,
            agent_worker_id=grant.agent_worker_id,
            seed=episode_seed(int(grant.seed), grant.episode_key),
            max_steps=self.max_steps,
            hf_mode=getattr(grant, "hf_mode", HfMode.NONE),
            attempt=int(getattr(grant, "attempt", 1)),
            # result_extras: this api stores landmark nodes and kept frames (ResultReport schema 3); live_extras: it
            # shows the human partner the agent's goal confidence (LiveView schema 5)
            options=dataclasses.replace(self.run_options, result_extras=True, live_extras=True,
                                        keep_frames=int(getattr(grant, "keep_frames", 0)) or None,
                                        partner=dict(getattr(grant, "partner", {})) or None).as_options(),
        )

    def _holder_gone(self, sim_worker_id: str, lease_id: str) -> bool:
        """A lease just granted to a sim worker whose liveliness token has gone is handed back at once.

        A request that was on its way when the worker died can be answered after the api saw the token go and
        requeued the worker's leases; a lease granted then would wait for lease_timeout_s (900 s by default), as no
        token would go again. _on_worker marks the worker gone before it requeues, so this check, after the grant,
        sees every such lease. A worker that comes back (its token again) is served again.
        """
        with self._lock:
            gone = sim_worker_id in self._gone_sims
        if not gone:
            return False
        log.warning("lease %s granted to sim worker %s, whose token has gone: handed back", lease_id, sim_worker_id)
        self.scheduler.report_failure(lease_id, f"sim worker {sim_worker_id} gone when the lease was granted", handed_back=True)
        return True

    def _result(self, msg: m.Message) -> m.ResultAck:
        assert isinstance(msg, m.ResultReport)
        tracked = self._tracked(msg.lease_id)
        if tracked is not None and tracked.sim_worker_id != msg.sim_worker_id:  # not the holder: the lease stays
            tracked = None
        if tracked is not None and tracked.hf_mode != HfMode.NONE:
            self.scheduler.pending_interventions(msg.lease_id, mark_delivered=True)
        ack = self.scheduler.report_result(msg.lease_id, msg.job_id, msg.episode_key, msg.metrics, msg.trajectory,
                                           msg.interventions, msg.goal_trace, sim_worker_id=msg.sim_worker_id,
                                           landmarks=msg.landmarks, frames=msg.frames)
        if not ack.rejected or tracked is not None:
            self._forget(msg.lease_id)
        if ack.rejected:
            log.error("result of lease %s (job %s, %s) rejected: %s", msg.lease_id, msg.job_id, msg.episode_key, ack.reason)
        return m.ResultAck(lease_id=msg.lease_id, stored=bool(ack.stored or ack.duplicate), duplicate=bool(ack.duplicate), rejected=bool(ack.rejected), message=ack.reason or "")

    def _failure(self, msg: m.Message) -> m.ResultAck:
        assert isinstance(msg, m.FailureReport)
        fack = self.scheduler.report_failure(msg.lease_id, msg.reason, handed_back=msg.handed_back, sim_worker_id=msg.sim_worker_id)
        if getattr(fack, "rejected", False):  # not the holder's: the lease and its tracking stay
            log.error("failure of lease %s (job %s, %s) rejected: %s", msg.lease_id, msg.job_id, msg.episode_key, fack.reason)
            return m.ResultAck(lease_id=msg.lease_id, stored=False, rejected=True, message=fack.reason or "")
        self._forget(msg.lease_id)
        state = getattr(fack, "task_state", None)
        return m.ResultAck(lease_id=msg.lease_id, stored=True, duplicate=not getattr(fack, "current", True), message=f"episode now {state}" if state else "")

    def track(self, lease_id: str, sim_worker_id: str, hf_mode: str = HfMode.NONE) -> None:
        """A lease granted to `sim_worker_id`: its cancels and interventions go to that worker's keys, and only its live
        views are kept."""
        with self._lock:
            self._leases[lease_id] = _Tracked(sim_worker_id, hf_mode, time.monotonic())

    def _tracked(self, lease_id: str) -> _Tracked | None:
        with self._lock:
            return self._leases.get(lease_id)

    def _forget(self, lease_id: str) -> None:
        with self._lock:
            self._leases.pop(lease_id, None)
            self._live.pop(lease_id, None)

    # ------------------------------------------------------------------------------------ live views
    def _serve_live(self, inbox: "queue.Queue[Any]") -> None:
        while not self._stop.is_set():
            try:
                sample = inbox.get(timeout=0.2)
            except queue.Empty:
                continue
            self.store_live(str(sample.key_expr), sample.payload.to_bytes())

    def store_live(self, key: str, payload: bytes) -> bool:
        """Keep a LiveView published on `key`; a malformed one, one for another lease's key, or one on the key of a
        sim worker that does not hold the lease is logged and dropped."""
        parsed = bus.Keys.parse_live(key)
        try:
            msg = m.decode(payload, m.LiveView)
        except m.MessageError as err:
            self.rejected += 1
            log.error("rejected malformed message on %s: %s", key, err)
            return False
        assert isinstance(msg, m.LiveView)
        if parsed is None or parsed[1] != msg.lease_id:
            self.rejected += 1
            log.error("rejected live view of lease %s on the key %s", msg.lease_id, key)
            return False
        tracked = self._tracked(msg.lease_id)
        if tracked is None or tracked.sim_worker_id != parsed[0]:
            self.rejected += 1
            log.error("rejected live view of lease %s from sim worker %s: %s", msg.lease_id, parsed[0],
                      "not a lease of this api" if tracked is None else f"held by {tracked.sim_worker_id}")
            return False
        with self._lock:
            self._live.pop(msg.lease_id, None)
            self._live[msg.lease_id] = (time.monotonic(), msg)
            while len(self._live) > MAX_LIVE_VIEWS:
                self._live.pop(next(iter(self._live)))
        return True

    def live_view(self, lease_id: str) -> tuple[float, m.LiveView] | None:
        """(age in seconds, the newest LiveView) of a lease, or None."""
        with self._lock:
            got = self._live.get(lease_id)
        return None if got is None else (time.monotonic() - got[0], got[1])

    # ------------------------------------------------------------------------------------ cancel, interventions
    def publish_cancel(self, lease_id: str, sim_worker_id: str, reason: str = "cancelled") -> None:
        if self.session is not None:
            self.session.put(bus.Keys.episode_cancel(sim_worker_id, lease_id), m.encode(m.Cancel(lease_id=lease_id, reason=reason)))

    def publish_intervention(self, lease_id: str, sim_worker_id: str, note: Any) -> None:
        if self.session is None:
            return
        msg = m.Intervention(lease_id=lease_id, intervention_id=str(note.id), node_id=int(note.node_id), kind=note.kind, source=str(note.source))
        self.session.put(bus.Keys.episode_intervention(sim_worker_id, lease_id), m.encode(msg))

    def _on_intervention(self, note: Any, lease_id: str | None) -> None:
        # Called by the scheduler from a REST handler's thread (not a Zenoh callback): publishing here is fine.
        tracked = self._tracked(lease_id) if lease_id is not None else None
        if lease_id is not None and tracked is None:  # granted before this api started: requeued at its start
            log.warning("intervention %s for lease %s, which this api did not grant: not published", note.id, lease_id)
        elif lease_id is not None and tracked is not None:
            self.publish_intervention(lease_id, tracked.sim_worker_id, note)

    def _sweep(self) -> None:
        while not self._stop.wait(self.sweep_interval_s):
            now = time.monotonic()
            with self._lock:
                for lease_id in [k for k, (t, _) in self._live.items() if now - t > LIVE_TTL_S]:
                    del self._live[lease_id]
            with self._lock:
                leases = list(self._leases.items())
            for lease_id, tracked in leases:
                try:
                    if self.scheduler.is_cancelled(lease_id):
                        self._forget(lease_id)
                        log.info("lease %s is no longer current: telling sim worker %s to stop", lease_id, tracked.sim_worker_id)
                        self.publish_cancel(lease_id, tracked.sim_worker_id, "lease no longer current (job cancelled, lease revoked or timed out)")
                    elif tracked.hf_mode != HfMode.NONE and now - tracked.last_intervention_check >= 1.0:
                        tracked.last_intervention_check = now
                        for note in self.scheduler.pending_interventions(lease_id, mark_delivered=False):
                            self.publish_intervention(lease_id, tracked.sim_worker_id, note)
                except Exception:
                    log.exception("sweeping lease %s failed", lease_id)


def _step_ms(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--human-step-ms must be a number of milliseconds, got {text!r}") from None
    if not 0.0 <= value <= 60_000.0:
        raise argparse.ArgumentTypeError(f"--human-step-ms must be within 0..60000 ms, got {text}")
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `feudalnav api` that belong to the bus."""
    parser.add_argument("--connect", action="append", metavar="ENDPOINT", help="connect to an external Zenoh router (repeatable); no embedded router")
    parser.add_argument("--max-steps", type=int, help=f"actions per episode before it ends (default {MAX_EPISODE_STEPS})")
    parser.add_argument("--width", type=int, help="camera width the sim workers render (default: theirs)")
    parser.add_argument("--height", type=int, help="camera height the sim workers render (default: theirs)")
    parser.add_argument("--human-step-ms", type=_step_ms, help="in human-feedback jobs, run at most one step per MS so that the "
                        "partner can follow (default 200)")


@dataclass(frozen=True)
class BridgeOptions:
    """The bus options of `feudalnav api` (add_arguments), read once from its arguments."""

    connect: tuple[str, ...] = ()  # an external Zenoh router's endpoints; empty: the embedded router
    max_steps: int = MAX_EPISODE_STEPS
    run: m.RunOptions = field(default_factory=m.RunOptions)  # sent with every lease

    def __post_init__(self) -> None:
        if self.max_steps < 1:
            raise ValueError(f"--max-steps must be at least 1, got {self.max_steps}")

    @classmethod
    def from_args(cls, args: argparse.Namespace | None) -> BridgeOptions:
        """From the parsed command line; options it lacks (no bus flags given) keep their defaults."""
        if args is None:
            return cls()
        width, height, pace = (getattr(args, k, None) for k in ("width", "height", "human_step_ms"))
        return cls(connect=tuple(getattr(args, "connect", None) or ()),
                   max_steps=getattr(args, "max_steps", None) or MAX_EPISODE_STEPS,
                   run=m.RunOptions(width=width, height=height, human_step_ms=pace))


def make_bridge(scheduler: Scheduler, settings: ApiSettings, args: argparse.Namespace | None = None) -> BusBridge:
    """What `feudalnav api` calls: a bridge that the app's lifespan starts and stops."""
    options = BridgeOptions.from_args(args)
    if options.connect:
        settings = settings.model_copy(update={"zenoh_connect": list(options.connect)})
    return BusBridge(scheduler, settings, max_steps=options.max_steps, run_options=options.run)

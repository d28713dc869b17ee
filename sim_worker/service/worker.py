"""The sim worker: pulls leases from the api over Zenoh and runs their episodes, K at a time.

Each of the K runner threads takes its episode's house env from the process's EnvPool (exclusively, until the
episode ends; with the EGL renderer, whose GL context belongs to its thread, each thread keeps its own) and loops:
ask the api for a lease (a get on its own Keys.api_key("lease", id), so that idle workers pull work and the load balances itself),
run the episode through sim_worker.evaluation.loop.run_episode against a RemoteAgent (the agent worker the lease names)
or the privileged agent built locally (oracle), then deliver the result: ResultReport on its "result" key, repeated
with backoff until the api answers stored=True. A result is never dropped; a lease that cannot be completed is
reported on its "failure" key with its reason, and the api decides whether to retry it elsewhere.

While an episode runs, the thread listens on Keys.episode_all(its id, lease_id): a Cancel stops the episode (reported as
a failure with reason "cancelled"), an Intervention is handed to the agent (forwarded to the agent worker).
In human-feedback mode it also publishes what the partner sees each step (sim_worker.service.live_view), at their pace.
With K > 1 the threads overlap simulation and agent work across the two processes.

pybullet holds the GIL while it renders, so the threads of one process never render at once, and a reply that
arrives during another thread's frame waits for it: within one process, K > 1 overlaps the agent's compute but
not the sim's own work. ``processes`` P > 1 makes this one worker a supervisor of P runner processes (ids
``<id>.0`` ... ``<id>.P-1``, each with its own session, liveliness token and K threads), which render in parallel
on P cores; a runner that dies is restarted, and the api requeues its leases when its token goes.

``max_concurrency`` M > K lets a runner take up to M episodes at once while its episodes mostly wait on agent
replies and the host has idle CPU (an agent worker across a slow link), and go back towards K when the host is
busy (sim_worker/service/slots.py).
"""

from __future__ import annotations

import logging
import os
import queue
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import zenoh
from pydantic import Field, model_validator

from services import bus
from services import messages as m
from services.agent_registry import agent_spec
from services.agents import capabilities
from services.episodes import Episode
from services.bus_auth import BusAuth
from services.signals import die_with_parent, freeze_heap_for_exit, stop_on_signals
from services.states import HfMode
from sim_worker.service.frames import FrameKeeper, landmark_nodes
from sim_worker.service.remote_agent import AgentWorkerError, RemoteAgent
from sim_worker.service.slots import SlotGovernor, WaitMeter, Window

log = logging.getLogger(__name__)


class SimWorkerSettings(bus.BusSettings):
    worker_id: str = Field(default_factory=lambda: bus.default_worker_id("sim"))
    concurrency: int = Field(default=2, ge=1, le=256, description="episodes run at once per runner process (threads)")
    max_concurrency: int | None = Field(
        default=None, ge=1, le=256,
        description="up to this many episodes per runner process while they mostly wait on agent replies and the host "
                    "has idle CPU (sim_worker/service/slots.py; for an agent worker across a slow link); unset: concurrency")
    processes: int = Field(default=1, ge=1, le=64, description="runner processes (each renders on its own core)")
    width: int | None = Field(default=None, ge=8, description="camera width in pixels (default: the renderer's)")
    height: int | None = Field(default=None, ge=8, description="camera height in pixels (default: the renderer's)")
    renderer: str = Field(default="tiny", description="pybullet renderer: tiny (CPU, deterministic) or egl")
    houses_path: Path | None = Field(default=None, description="houses folder (default DATA_DIR/houses)")
    step_timeout_s: float = Field(default=30.0, gt=0, description="wait this long for an agent worker's reply")
    step_retries: int = Field(default=2, ge=0, description="retries of a step that got no reply")
    lease_timeout_s: float = Field(default=5.0, gt=0)
    idle_poll_s: float = Field(default=0.5, gt=0, description="wait between lease requests when there is no work")
    report_timeout_s: float = Field(default=5.0, gt=0)
    drain_timeout_s: float = Field(default=120.0, ge=0, description="after a stop, keep delivering unacknowledged results this long")
    always_render: bool = Field(default=False, description="render and send images even to agents that ignore them (benchmarks)")
    nice: int = Field(default=0, ge=0, le=19, description="lower the runners' CPU priority by this much (an agent worker on the same cores keeps them)")

    @model_validator(mode="after")
    def _slots(self) -> "SimWorkerSettings":
        if self.max_concurrency is not None and self.max_concurrency < self.concurrency:
            raise ValueError(f"max_concurrency ({self.max_concurrency}) must be at least concurrency ({self.concurrency})")
        return self


class _LeaseInbox:
    """Messages on a running lease's keys (Keys.episode_all, which name this worker): a Cancel sets `cancelled`, an Intervention goes to
    the agent once (the api republishes undelivered ones; repeats are dropped). Drained between steps, never in the
    Zenoh callback, which only queues."""

    def __init__(self, lease: m.LeaseReply) -> None:
        self.lease = lease
        self._queue: "queue.Queue[Any]" = queue.Queue()
        self.put = self._queue.put  # the subscriber's callback
        self.cancelled = threading.Event()
        self.agent: Any = None
        self._seen: set[str] = set()

    def drain(self) -> None:
        lease = self.lease
        while True:
            try:
                sample = self._queue.get_nowait()
            except queue.Empty:
                return
            try:
                msg = m.decode(sample.payload.to_bytes(), (m.Cancel, m.Intervention))
            except m.MessageError as err:
                log.error("rejected message on %s: %s", sample.key_expr, err)
                continue
            if msg.lease_id != lease.lease_id:
                log.error("rejected %s for lease %s on the key of lease %s", msg.KIND, msg.lease_id, lease.lease_id)
            elif isinstance(msg, m.Cancel):
                log.info("lease %s cancelled: %s", lease.lease_id, msg.reason)
                self.cancelled.set()
            elif isinstance(msg, m.Intervention) and msg.intervention_id not in self._seen:
                self._seen.add(msg.intervention_id)
                self._intervene(msg)

    def _intervene(self, msg: m.Intervention) -> None:
        if not capabilities(self.agent).interventions:
            log.info("agent %s takes no interventions; ignoring %s", self.lease.agent_name, msg.intervention_id)
            return
        try:
            self.agent.intervene(msg.model_dump(mode="json"))
        except (AgentWorkerError, ValueError, KeyError) as err:  # e.g. a node the graph lacks
            log.warning("intervention %s of lease %s refused, episode goes on: %s", msg.intervention_id, self.lease.lease_id, err)


class SimWorker:
    """K runner threads sharing one session."""

    def __init__(self, session: zenoh.Session, settings: SimWorkerSettings, stop: threading.Event) -> None:
        self.session = session
        self.settings = settings
        self.stop = stop
        self.writer = bus.ShmWriter(enabled=settings.shared_memory)
        # pybullet comes in with these; imported here so that the settings (cli, supervisor) need none of it
        from sim_worker.world.env import EnvCache, EnvPool
        from sim_worker.evaluation.loop import build_agent, run_episode

        self._env_cache, self._build_agent, self._run_episode = EnvCache, build_agent, run_episode
        self.houses_dir = settings.houses_path or settings.houses_dir
        # one pool for the process's episode threads (tiny renderer): a thread the governor adds finds the houses built
        self.env_pool = EnvPool.of_houses(self.houses_dir, settings.renderer, settings.concurrency) if settings.renderer != "egl" else None
        self.completed = 0
        self.failed = 0
        self._lock = threading.Lock()
        self.wait_meter = WaitMeter()

    # ------------------------------------------------------------------------------------ api calls
    def _ask(self, key: str, msg: m.Message, expected: type[m.Message], timeout: float) -> m.Message | None:
        raw = bus.get_one(self.session, key, m.encode(msg), timeout)
        if raw is None:
            return None
        try:
            return m.decode(raw, expected)
        except m.MessageError as err:
            log.error("bad reply on %s: %s", key, err)
            return None

    def request_lease(self) -> m.LeaseReply | None:
        reply = self._ask(bus.Keys.api_key("lease", self.settings.worker_id), m.LeaseRequest(sim_worker_id=self.settings.worker_id), m.LeaseReply, self.settings.lease_timeout_s)
        return reply if isinstance(reply, m.LeaseReply) else None

    def deliver(self, key: str, msg: m.ResultReport | m.FailureReport) -> bool:
        """Send until the api acknowledges it stored the message; False only if stopped past the drain time."""
        delay, stopped_at = 0.1, None
        while True:
            ack = self._ask(key, msg, m.ResultAck, self.settings.report_timeout_s)
            if isinstance(ack, m.ResultAck) and ack.rejected:
                log.error("api rejected %s of lease %s: %s", msg.KIND, msg.lease_id, ack.message)
                return True
            if isinstance(ack, m.ResultAck) and ack.stored:
                return True
            if self.stop.is_set():
                stopped_at = stopped_at or time.monotonic()
                if time.monotonic() - stopped_at > self.settings.drain_timeout_s:
                    log.error("giving up delivering %s of lease %s after the drain time", msg.KIND, msg.lease_id)
                    return False
            time.sleep(delay)
            delay = min(delay * 2, 5.0)

    def report_failure(self, lease: m.LeaseReply, reason: str, handed_back: bool = False) -> None:
        """Tell the api the lease ends unfinished; `handed_back`: because this worker stops (no attempt used)."""
        if handed_back:
            log.info("lease %s (%s) handed back: %s", lease.lease_id, lease.episode_key, reason)
        else:
            log.warning("lease %s (%s) failed: %s", lease.lease_id, lease.episode_key, reason)
            with self._lock:
                self.failed += 1
        self.deliver(
            bus.Keys.api_key("failure", self.settings.worker_id),
            m.FailureReport(lease_id=lease.lease_id or "?", job_id=lease.job_id, episode_key=lease.episode_key or "",
                            sim_worker_id=self.settings.worker_id, reason=reason[:2000], handed_back=handed_back),
        )

    # ------------------------------------------------------------------------------------ one lease
    def run_lease(self, lease: m.LeaseReply, envs: Any) -> None:
        assert lease.lease_id is not None
        inbox = _LeaseInbox(lease)
        sub = self.session.declare_subscriber(bus.Keys.episode_all(self.settings.worker_id, lease.lease_id), inbox.put)
        agent: Any = None
        env: Any = None
        try:
            try:
                episode, env, agent, run_options = self._start_lease(lease, envs)
            except Exception as err:
                self.report_failure(lease, f"cannot start episode: {type(err).__name__}: {err}")
                return
            inbox.agent = agent

            def should_stop() -> bool:
                inbox.drain()
                return inbox.cancelled.is_set() or self.stop.is_set()

            try:
                on_step = None
                if lease.hf_mode == HfMode.HUMAN:  # the partner watches on the dashboard: publish each step, at their pace
                    from sim_worker.service.live_view import DEFAULT_HUMAN_STEP_MS, LivePublisher

                    pace_ms = run_options.human_step_ms if run_options.human_step_ms is not None else DEFAULT_HUMAN_STEP_MS
                    on_step = LivePublisher(self.session, self.settings.worker_id, lease.lease_id, env.observe(episode.goal), agent,
                                            pace_ms / 1000.0, bool(run_options.live_extras)).on_step
                keeper = FrameKeeper(run_options.keep_frames, agent) if _keeps_frames(run_options) else None
                run = self._run_episode(
                    env, episode, agent, seed=lease.seed, max_steps=lease.max_steps, should_stop=should_stop,
                    on_step=on_step, hf_mode=lease.hf_mode, after_act=keeper.after_act if keeper else None,
                    partner=run_options.partner,
                )
            except Exception as err:
                self.report_failure(lease, f"{type(err).__name__}: {err}")
                return
            if inbox.cancelled.is_set():
                self.report_failure(lease, "cancelled")
                return
            if run.cancelled:
                self.report_failure(lease, "sim worker stopping", handed_back=True)
                return
            self._deliver_run(lease, episode, run, keeper, agent, run_options)
        finally:
            if isinstance(agent, RemoteAgent):
                agent.end()
            sub.undeclare()
            if env is not None:
                envs.give_back(env)

    def _start_lease(self, lease: m.LeaseReply, envs: Any) -> tuple[Episode, Any, Any, m.RunOptions]:
        """The lease's episode, its house's env (taken from `envs`: given back by run_lease, or here if the start
        fails) and its agent (built here, or a RemoteAgent); raises if it cannot run."""
        assert lease.lease_id is not None
        if lease.episode is None or not lease.agent_name:
            raise ValueError("lease carries no episode or no agent name")
        episode = Episode.from_record(lease.episode, f"lease {lease.lease_id}")
        run_options = m.RunOptions.from_options(lease.options)
        width = run_options.width if run_options.width is not None else self.settings.width
        height = run_options.height if run_options.height is not None else self.settings.height
        env = envs.take(width, height, episode.scene_id)
        try:
            return episode, env, self._start_agent(lease, env, episode, run_options), run_options
        except BaseException:
            envs.give_back(env)
            raise

    def _start_agent(self, lease: m.LeaseReply, env: Any, episode: Episode, run_options: m.RunOptions) -> Any:
        """The privileged agent built here on `env`, or a RemoteAgent for the agent worker the lease names (which
        may serve an agent that is not installed here)."""
        assert lease.lease_id is not None and lease.agent_name
        if not lease.agent_worker_id:  # the api names no agent worker for a privileged agent only
            if not agent_spec(lease.agent_name).privileged:
                raise ValueError(f"lease names no agent worker for agent {lease.agent_name!r}")
            return self._build_agent(lease.agent_name, lease.agent_options, env, episode)
        agent = RemoteAgent(
            self.session, lease.agent_worker_id, lease.lease_id, lease.agent_name, lease.agent_options, caller_id=self.settings.worker_id,
            timeout_s=self.settings.step_timeout_s, retries=self.settings.step_retries, writer=self.writer,
            meter=self.wait_meter,
        )
        agent.want_waypoint = _keeps_frames(run_options)
        if not self.settings.always_render:
            agent.describe()
        return agent

    def _deliver_run(self, lease: m.LeaseReply, episode: Episode, run: Any, keeper: FrameKeeper | None, agent: Any,
                     run_options: m.RunOptions) -> None:
        assert lease.lease_id is not None
        result = run.result_dict()
        extras = bool(run_options.result_extras)  # the api reads landmarks and frames (ResultReport schema 3)
        report = m.ResultReport(
            lease_id=lease.lease_id,
            job_id=lease.job_id if lease.job_id is not None else -1,
            episode_key=lease.episode_key or episode.key,
            sim_worker_id=self.settings.worker_id,
            metrics=result["metrics"],
            trajectory=result["trajectory"],
            interventions=list(run.agent_info.get("interventions", [])),
            goal_trace=result["goal_trace"],
            landmarks=landmark_nodes(agent, result["trajectory"]) if extras else None,
            frames=(keeper.report() or None) if keeper is not None and extras else None,
        )
        if self.deliver(bus.Keys.api_key("result", self.settings.worker_id), report):
            with self._lock:
                self.completed += 1

    # ------------------------------------------------------------------------------------ threads
    def runner_loop(self, slot: int, retire: threading.Event | None = None) -> None:
        """Lease, run, deliver, until the worker stops or (an extra slot) `retire` is set."""
        envs = self.env_pool if self.env_pool is not None else _ThreadEnvs(self._thread_cache)
        while not self.stop.is_set() and not (retire is not None and retire.is_set()):
            try:
                lease = self.request_lease()
            except Exception as err:
                log.warning("lease request failed: %s", err)
                lease = None
            if lease is None or lease.lease_id is None:
                self.stop.wait(lease.retry_after_s if lease is not None else self.settings.idle_poll_s)
                continue
            log.info("slot %d: lease %s episode %s agent %s on %s", slot, lease.lease_id, lease.episode_key, lease.agent_name, lease.agent_worker_id or "local")
            try:
                self.run_lease(lease, envs)
            except Exception:
                log.exception("lease %s crashed the runner thread's loop", lease.lease_id)
        if envs is not self.env_pool:
            envs.close()

    def _thread_cache(self, width: int | None, height: int | None) -> Any:
        return self._env_cache(self.houses_dir, width, height, renderer=self.settings.renderer)

    def run(self) -> None:
        started = 0

        def start_slot(retire: threading.Event) -> threading.Thread:
            nonlocal started
            t = threading.Thread(target=self.runner_loop, args=(started, retire), name=f"sim-slot-{started}", daemon=True)
            started += 1
            t.start()
            return t

        def changed(slots: int, w: Window) -> None:
            if self.env_pool is not None:
                self.env_pool.slots = slots  # the pool keeps environments for the slots there are
            log.info("sim worker %s: %d episodes in flight (host CPU %.0f %% idle, slots waiting on agent replies %.0f %% of the time)",
                     self.settings.worker_id, slots, 100 * w.host_idle, 100 * w.waiting)

        most = self.settings.max_concurrency or self.settings.concurrency
        try:
            SlotGovernor(start_slot, self.settings.concurrency, most, self.wait_meter, self.stop, on_change=changed).run()
        finally:
            if self.env_pool is not None:
                self.env_pool.close()


class _ThreadEnvs:
    """One thread's own house environments, for the EGL renderer (its GL context belongs to the thread that made
    it): the EnvPool's take / give_back over an EnvCache per camera size."""

    def __init__(self, make_cache: Callable[[int | None, int | None], Any]) -> None:
        self._make = make_cache
        self._caches: dict[tuple[int | None, int | None], Any] = {}

    def take(self, width: int | None, height: int | None, scene_id: str) -> Any:
        if (width, height) not in self._caches:
            self._caches[(width, height)] = self._make(width, height)
        return self._caches[(width, height)].env(scene_id)

    def give_back(self, env: Any) -> None:
        pass  # it stays in this thread's cache

    def close(self) -> None:
        for cache in self._caches.values():
            cache.close()


def _keeps_frames(run_options: m.RunOptions) -> bool:
    return bool(run_options.result_extras and run_options.keep_frames)


def _runner_process(settings_json: str, supervisor_pid: int) -> None:
    """Entry point of one runner process (spawned): stops on SIGTERM/SIGINT like the command (a terminal's
    Ctrl-C reaches the runners too, and the supervisor's SIGTERM follows it: only the first one counts), and when
    its supervisor dies without stopping it (SIGKILL): the parent-death signal."""
    die_with_parent(supervisor_pid)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    stop = stop_on_signals()
    code = main(SimWorkerSettings.model_validate_json(settings_json), stop)
    freeze_heap_for_exit()
    raise SystemExit(code)


def supervise(settings: SimWorkerSettings, stop: threading.Event, restart_delay_s: float = 1.0) -> int:
    """Run ``settings.processes`` runner processes until ``stop``; restart any that exits on its own."""
    import multiprocessing

    ctx = multiprocessing.get_context("spawn")  # a fresh interpreter: no inherited zenoh or pybullet state
    ids = [f"{settings.worker_id}.{i}" for i in range(settings.processes)]
    child_settings = {wid: settings.model_copy(update={"worker_id": wid, "processes": 1}).model_dump_json() for wid in ids}
    procs: dict[str, Any] = {}
    restarts = 0

    def start(wid: str) -> None:
        procs[wid] = ctx.Process(target=_runner_process, args=(child_settings[wid], os.getpid()), name=f"sim-runner-{wid}", daemon=False)
        procs[wid].start()

    for wid in ids:
        start(wid)
    log.info("sim worker %s: %d runner processes x %d threads", settings.worker_id, settings.processes, settings.concurrency)
    try:
        while not stop.wait(0.5):
            for wid, proc in procs.items():
                if not proc.is_alive():
                    restarts += 1
                    log.error("runner %s exited (code %s); restarting it", wid, proc.exitcode)
                    stop.wait(restart_delay_s)
                    if not stop.is_set():
                        start(wid)
    finally:
        for proc in procs.values():
            if proc.is_alive():
                proc.terminate()  # SIGTERM: the runner stops taking leases and drains its results
        deadline = time.monotonic() + settings.drain_timeout_s + 10
        for proc in procs.values():
            proc.join(max(0.0, deadline - time.monotonic()))
            if proc.is_alive():
                log.error("runner %s did not stop in time; killing it", proc.name)
                proc.kill()
                proc.join()
    log.info("sim worker %s stopped (%d runner restarts)", settings.worker_id, restarts)
    return 0


def main(settings: SimWorkerSettings, stop: threading.Event | None = None, on_ready: Callable[[SimWorker], None] | None = None) -> int:
    stop = stop or threading.Event()
    if settings.processes > 1:
        if on_ready is not None:
            raise ValueError("on_ready needs an in-process worker (processes=1)")
        return supervise(settings, stop)
    if settings.nice:
        os.nice(settings.nice)  # the runner's process (each supervised runner comes through here too)
    conf = bus.client_config(settings.connect, shared_memory=settings.shared_memory, auth=BusAuth.from_settings(settings),
                             lease_s=settings.zenoh_lease_s)
    log.info("sim worker %s (concurrency %d) connecting to %s", settings.worker_id, settings.concurrency, ", ".join(settings.connect))
    with zenoh.open(conf) as session:
        token = bus.declare_worker_token(session, "sim", settings.worker_id)
        try:
            worker = SimWorker(session, settings, stop)
            if on_ready is not None:
                on_ready(worker)
            worker.run()
            log.info("sim worker %s stopping: %d results delivered, %d failures", settings.worker_id, worker.completed, worker.failed)
        finally:
            token.undeclare()
    return 0

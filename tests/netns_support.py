"""Hosts on one machine: the api + router, a sim worker and an agent worker each in a network namespace of its own.

Topology (point-to-point veth pairs, each end with its own non-loopback address; `T` is unique per run):

    root ns (the test)    10.N.3.2  <-- vcT / vcpT -->  10.N.3.1   api ns: uvicorn (HTTP), the embedded Zenoh router
    sim ns (sim-0)        10.N.1.2  <-- vsT / vspT -->  10.N.1.1   (router listens here for the sim worker)
    agent ns (agent-0)    10.N.2.2  <-- vgT / vgpT -->  10.N.2.1   (and here for the agent worker)

Sim and agent worker reach each other only through the router, as across real hosts. `cut_sim_link` takes the
api's end of the sim worker's pair down (carrier lost on both ends, addresses kept), `restore_sim_link` brings it
back. `run_cut_scenario` is the whole measured scenario, shared by tests/test_service_netns.py (which asserts
on it) and bench/bench_netns_cut.py (which records it in bench/results/netns_cut.json).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from tests.test_service_support import SPLIT, Proc, Service, tls, wait_for  # SPLIT: build_job's two houses

SEED = 3
MAX_STEPS = 200  # random walks of at most 200 steps, each rendered (start_tree)
# The api's lease timeout (FEUDALNAV_LEASE_TIMEOUT_S; default 900 s): kept well above the longest episode on a busy
# 2-core VM (the first of each house builds its renderer), since a shorter one expires leases of running episodes and
# has them redone (in one run at load average 7.5, 8 s expired the leases of 5 running episodes besides the 2 cut off).
LEASE_TIMEOUT_S = 30.0
# What notices a cut link is Zenoh's link lease (FEUDALNAV_ZENOH_LEASE_S; Zenoh's default 10 s, 4 s here): the router
# drops the session and with it the worker's liveliness token, and the api requeues the worker's leases. The cut
# outlasts it, and is shorter than Zenoh's default, so that a requeue within the cut shows the setting was applied.
ZENOH_LEASE_S = 4.0
CUT_S = 8.0


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], check=check, capture_output=True, text=True, timeout=20)


def netns_unavailable() -> str | None:
    """Why network namespaces cannot be used here (None: they can), found by creating and deleting one."""
    if not sys.platform.startswith("linux"):
        return f"network namespaces are Linux only (this is {sys.platform})"
    if shutil.which("ip") is None:
        return "the `ip` command (iproute2) is not installed"
    probe = f"fnprobe{os.getpid()}"
    made = _ip("netns", "add", probe, check=False)
    if made.returncode != 0:
        return f"`ip netns add` is not permitted here ({made.stderr.strip() or made.returncode}); needs root or CAP_SYS_ADMIN"
    try:
        pair = _ip("link", "add", f"fnp{os.getpid()}", "type", "veth", "peer", "name", f"fnq{os.getpid()}", "netns", probe, check=False)
        if pair.returncode != 0:
            return f"veth links cannot be made here ({pair.stderr.strip()})"
    finally:
        _ip("link", "del", f"fnp{os.getpid()}", check=False)
        _ip("netns", "del", probe, check=False)
    return None


@dataclass
class NetnsLab:
    """Three namespaces and their links; `close()` deletes them all (it is safe to call twice, or half-built)."""

    tag: str = field(default_factory=lambda: str(os.getpid() % 1_000_000))
    net: int = field(default_factory=lambda: 200 + os.getpid() % 50)
    made: list[str] = field(default_factory=list)  # namespaces created so far
    root_links: list[str] = field(default_factory=list)

    def ns(self, role: str) -> str:
        return f"fn{role}{self.tag}"

    def addr(self, link: int, end: int) -> str:
        return f"10.{self.net}.{link}.{end}"

    @property
    def sim_link(self) -> str:
        return f"vsp{self.tag}"  # the api's end of the sim worker's pair

    def build(self) -> "NetnsLab":
        for role in ("api", "sim", "agent"):
            _ip("netns", "add", self.ns(role))
            self.made.append(self.ns(role))
            _ip("-n", self.ns(role), "link", "set", "lo", "up")
        self._pair(f"vs{self.tag}", self.ns("sim"), f"vsp{self.tag}", 1)
        self._pair(f"vg{self.tag}", self.ns("agent"), f"vgp{self.tag}", 2)
        self._pair(f"vc{self.tag}", None, f"vcp{self.tag}", 3)
        return self

    def _pair(self, near: str, near_ns: str | None, api_end: str, link: int) -> None:
        """A veth pair: `near` (in near_ns, or the root namespace) at .2, its peer in the api namespace at .1."""
        _ip("link", "add", near, "type", "veth", "peer", "name", api_end, "netns", self.ns("api"))
        if near_ns is None:
            self.root_links.append(near)
        else:
            _ip("link", "set", near, "netns", near_ns)
        near_cmd = ["-n", near_ns] if near_ns else []
        _ip(*near_cmd, "addr", "add", f"{self.addr(link, 2)}/24", "dev", near)
        _ip(*near_cmd, "link", "set", near, "up")
        _ip("-n", self.ns("api"), "addr", "add", f"{self.addr(link, 1)}/24", "dev", api_end)
        _ip("-n", self.ns("api"), "link", "set", api_end, "up")

    def cut_sim_link(self) -> None:
        _ip("-n", self.ns("api"), "link", "set", self.sim_link, "down")

    def restore_sim_link(self) -> None:
        _ip("-n", self.ns("api"), "link", "set", self.sim_link, "up")

    def close(self) -> None:
        for link in self.root_links:  # deleting one end of a pair deletes both
            _ip("link", "del", link, check=False)
        for ns in reversed(self.made):  # a namespace takes its links with it
            _ip("netns", "del", ns, check=False)
        self.root_links.clear()
        self.made.clear()


@contextlib.contextmanager
def netns_lab() -> Iterator[NetnsLab]:
    lab = NetnsLab()
    try:
        yield lab.build()
    finally:
        lab.close()


@dataclass
class NetnsService(Service):
    """Service (tests.test_service_support) whose processes run inside the lab's namespaces."""

    lab: NetnsLab = field(default_factory=NetnsLab)
    lease_timeout_s: float = LEASE_TIMEOUT_S
    zenoh_lease_s: float | None = ZENOH_LEASE_S  # None: Zenoh's own (10 s)

    @property
    def url(self) -> str:
        return f"http://{self.lab.addr(3, 1)}:{self.http_port}"

    def router(self, link: int) -> str:
        return f"tcp/{self.lab.addr(link, 1)}:{self.zenoh_port}"

    def env(self) -> dict[str, str]:
        env = super().env()
        env["FEUDALNAV_LEASE_TIMEOUT_S"] = str(self.lease_timeout_s)
        if self.zenoh_lease_s is not None:
            env["FEUDALNAV_ZENOH_LEASE_S"] = str(self.zenoh_lease_s)
        return env

    def _spawn_in(self, role: str, name: str, *args: str) -> Proc:
        argv = ["ip", "netns", "exec", self.lab.ns(role), sys.executable, "-m", "services.cli", *args]
        p = Proc(name, argv, self.log_dir / f"{name}.log")
        p.start(self.env())
        self.procs[name] = p
        return p

    def start_api(self, timeout: float = 60.0, *extra: str) -> Proc:
        import httpx

        p = self._spawn_in("api", "api", "api", "--data-dir", str(self.data_dir), "--host", self.lab.addr(3, 1),
                           "--port", str(self.http_port), "--listen", self.router(1), "--listen", self.router(2), *extra)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if not p.alive():
                raise RuntimeError(f"api exited:\n{p.log()}")
            with contextlib.suppress(httpx.HTTPError):
                if httpx.get(f"{self.url}/health", timeout=2, verify=tls()).status_code == 200:
                    return p
            time.sleep(0.2)
        raise RuntimeError(f"api did not come up:\n{p.log()}")

    def start_sim(self, name: str = "sim-0", concurrency: int = 2, *extra: str) -> Proc:
        return self._spawn_in("sim", name, "sim-worker", "--connect", self.router(1), "--id", name, "--data-dir", str(self.data_dir),
                              "--concurrency", str(concurrency), "--step-timeout", "5", *extra)

    def start_agent(self, name: str = "agent-0", *extra: str) -> Proc:
        return self._spawn_in("agent", name, "agent-worker", "--connect", self.router(2), "--id", name, *extra)


def build_job(data_dir: Path) -> list[Any]:
    """The job's split in data_dir: two generated houses (those of tests.test_service_support.make_data, whose
    textures the suite's other service tests share), two episodes in each of their cells; the episodes."""
    from tests.test_service_support import make_data

    return make_data(data_dir, houses=2, per_cell=2)


def _parse_time(text: str | None) -> float | None:
    if text is None:
        return None
    t = datetime.fromisoformat(text)
    return (t if t.tzinfo else t.replace(tzinfo=timezone.utc)).timestamp()


@dataclass
class CutFigures:
    """What one cut measured (seconds; wall-clock from the test's side of the links)."""

    job_s: float  # from submission to done, the cut included
    done_at_cut: int
    leased_at_cut: list[str]
    cut_to_requeue_s: dict[str, float]  # per episode leased at the cut: until the api listed it queued again
    requeue_reasons: dict[str, str]
    restore_to_first_new_result_s: float | None
    results_after_restore: int  # stored after the link came back (all from the same sim-0 process)
    leases_redone: int  # leases granted beyond one per episode: the work the cut (and any lease timeout) cost

    def as_json(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def start_tree(svc: NetnsService) -> None:
    """api + router in the api namespace, agent-0 and sim-0 (2 runner threads) in theirs.

    The sim worker renders and sends every image (--always-render) although the random agent ignores them, so that
    episodes last long enough for the cut to find some done and some running (unrendered, a random walk's episode
    is over in a few tens of milliseconds).
    """
    from tests.test_service_support import HEIGHT, WIDTH

    svc.start_api(60.0, "--max-steps", str(MAX_STEPS), "--width", str(WIDTH), "--height", str(HEIGHT))
    svc.start_agent("agent-0")
    svc.start_sim("sim-0", 2, "--always-render")


def run_cut_scenario(svc: NetnsService, cut_s: float = CUT_S) -> tuple[int, CutFigures]:
    """A random-agent job across the links whose sim link is cut for `cut_s` once the job is under way, then restored.

    Returns (the job id, figures); the caller checks the job's results.
    """
    start_tree(svc)
    t0 = time.monotonic()
    job = svc.submit(agent="random", split=SPLIT, seed=SEED)["id"]

    def under_way() -> bool:
        counts = svc.job(job)["counts"]
        return counts.get("done", 0) >= 1 and counts.get("leased", 0) >= 1

    wait_for(under_way, 120, "the job to be under way", svc)
    svc.lab.cut_sim_link()
    t_cut = time.monotonic()
    done_at_cut = [e["episode_key"] for e in svc.episodes(job) if e["state"] == "done"]
    leased = sorted(e["episode_key"] for e in svc.episodes(job) if e["state"] == "leased")
    requeued: dict[str, float] = {}
    reasons: dict[str, str] = {}
    while time.monotonic() - t_cut < cut_s:
        for e in svc.episodes(job):
            if e["episode_key"] in leased and e["episode_key"] not in requeued and e["state"] != "leased":
                requeued[e["episode_key"]] = round(time.monotonic() - t_cut, 2)
                reasons[e["episode_key"]] = str(e["last_error"])
        time.sleep(0.1)
    svc.lab.restore_sim_link()
    restored_at = time.time()
    assert svc.wait_job(job, timeout=120)["state"] == "done", svc.logs()
    rows = svc.episodes(job)
    after = sorted(t for e in rows if (t := _parse_time(e["finished_at"])) is not None and t > restored_at)
    figures = CutFigures(
        job_s=round(time.monotonic() - t0, 2), done_at_cut=len(done_at_cut), leased_at_cut=leased, cut_to_requeue_s=requeued,
        requeue_reasons=reasons, restore_to_first_new_result_s=round(after[0] - restored_at, 2) if after else None,
        results_after_restore=len(after), leases_redone=sum(e["attempts"] for e in rows) - len(rows),
    )
    print(f"netns cut: {figures.as_json()}")
    return job, figures

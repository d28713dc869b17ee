"""A pre-imported interpreter that forks the service processes of the tests, so that none imports its libraries anew.

Every `feudalnav api`, `sim-worker` and `agent-worker` a test starts would import FastAPI, SQLAlchemy, Alembic,
pybullet or torch anew, over a hundred starts a suite (what that costs: bench/bench_process_start.py). The zygote
imports them once (`python -m tests.zygote`, one per test process, started at the first request) and forks a child
per request. The child becomes what `python -m services.cli ARGS` would be: a session of its own, the request's
environment, working folder and log file on stdout and stderr, the command's argv, then `services.cli` run as
`__main__`, so it leaves through the interpreter's own shutdown (non-daemon threads joined, atexit handlers, exit
status). Only the interpreter start differs; the code run and its arguments are those of the real command.

Parent death: the zygote gets SIGTERM when the test process dies (however it dies), and each child gets
SIGTERM when the zygote dies, so a SIGKILLed harness takes the whole tree with it (tests/test_process_tree.py).
Nothing is preloaded that starts a thread at import (a fork keeps only the forking thread): onnxruntime does,
so it is imported by each agent worker that needs it.

Protocol: requests are JSON lines on the zygote's stdin, {"argv": [...], "env": {...}, "cwd": ..., "log": ...};
on its stdout it answers each with {"pid": N} (or {"error": ...}) in order, and sends {"exit": N, "code": C}
when a child ends (C as Popen's returncode: -signal for a signal). FEUDALNAV_TEST_ZYGOTE=0 in the tests'
environment turns it off: every process is then started by subprocess.Popen, as is one whose environment
changes what an interpreter reads at its start (PYTHONPATH, say: START_VARS).
"""

from __future__ import annotations

import gc
import importlib
import json
import os
import selectors
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import IO, Any

from services.signals import die_with_parent, parent_death_preexec

ROOT = Path(__file__).resolve().parents[1]
MODULE = "services.cli"
# what the three service commands import (none of them starts a thread at import)
PRELOAD = ("services.cli", "services.service_cli", "api.app", "uvicorn", "alembic.command", "alembic.runtime.migration",
           "sim_worker.service.worker", "agent_worker.serve.worker", "agent_worker.feudalnav.agent")


# ------------------------------------------------------------------------------------------------ the zygote
def _serve() -> dict[str, Any]:
    """The zygote's loop; returns, in a forked child only, the request that child is to run."""
    proto = os.fdopen(os.dup(1), "w", buffering=1)
    os.dup2(2, 1)  # stray prints of the preloaded modules must not reach the protocol
    for name in PRELOAD:
        importlib.import_module(name)
    # the preloaded objects out of the collector's reach: each child's collections would otherwise walk (and,
    # touching their headers, copy) the whole inherited heap
    gc.collect()
    gc.freeze()
    native = os.listdir("/proc/self/task") if os.path.isdir("/proc/self/task") else []
    if threading.active_count() != 1 or len(native) > 1:
        proto.write(json.dumps({"error": f"a preloaded module started a thread (native threads {native})"}) + "\n")
        sys.exit(1)
    r, w = os.pipe()
    os.set_blocking(w, False)
    signal.set_wakeup_fd(w)
    signal.signal(signal.SIGCHLD, lambda *_: None)  # the wakeup fd is written only for a handled signal
    sel = selectors.DefaultSelector()
    sel.register(sys.stdin.fileno(), selectors.EVENT_READ, "request")
    sel.register(r, selectors.EVENT_READ, "child")
    stdin = os.fdopen(sys.stdin.fileno(), "rb", buffering=0, closefd=False)
    pending = b""
    zygote = os.getpid()
    proto.write(json.dumps({"ready": zygote}) + "\n")
    while True:
        for key, _ in sel.select():
            if key.data == "child":
                os.read(r, 4096)
                _reap(proto)
                continue
            chunk = stdin.read(65536)
            if not chunk:  # the test process closed the pipe or died: leave; the children get SIGTERM
                sys.exit(0)
            pending += chunk
            while b"\n" in pending:
                line, pending = pending.split(b"\n", 1)
                request = json.loads(line)
                pid = os.fork()
                if pid == 0:
                    signal.set_wakeup_fd(-1)
                    signal.signal(signal.SIGCHLD, signal.SIG_DFL)
                    sel.close()
                    for fd in (r, w, proto.fileno(), 0):
                        os.close(fd)
                    os.setsid()
                    die_with_parent(zygote)
                    return request
                proto.write(json.dumps({"pid": pid}) + "\n")
        _reap(proto)


def _reap(proto: IO[str]) -> None:
    while True:
        try:
            pid, status = os.waitpid(-1, os.WNOHANG)
        except ChildProcessError:
            return
        if pid == 0:
            return
        proto.write(json.dumps({"exit": pid, "code": os.waitstatus_to_exitcode(status)}) + "\n")


def _become(request: dict[str, Any]) -> None:
    """Turn this forked child into `python -m services.cli ARGV`."""
    devnull = os.open(os.devnull, os.O_RDONLY)  # fd 0 itself, the zygote's stdin being closed
    if devnull != 0:
        os.dup2(devnull, 0)
        os.close(devnull)
    log = os.open(request["log"], os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    os.dup2(log, 1)
    os.dup2(log, 2)
    if log > 2:
        os.close(log)
    os.chdir(request["cwd"])
    os.environ.clear()
    os.environ.update(request["env"])
    sys.argv = [MODULE, *request["argv"]]


# ------------------------------------------------------------------------------------------------ the client
def enabled() -> bool:
    return os.environ.get("FEUDALNAV_TEST_ZYGOTE", "1") != "0"


class ZygoteChild:
    """The parts of subprocess.Popen the tests use, for a process the zygote forked (and reaps). The exit code is
    kept on this object, not by pid: a pid the kernel hands out again later belongs to another child."""

    def __init__(self, zygote: "Zygote", pid: int) -> None:
        self._zygote = zygote
        self.pid = pid
        self._code: int | None = None

    @property
    def returncode(self) -> int | None:
        return self._code

    def poll(self) -> int | None:
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._zygote.changed:
            while self._code is None:
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    raise subprocess.TimeoutExpired(f"{MODULE} (pid {self.pid})", timeout or 0.0)
                if not self._zygote.alive():
                    raise RuntimeError(f"the test zygote died while pid {self.pid} ran")
                self._zygote.changed.wait(0.5 if left is None else min(left, 0.5))
            return self._code

    def send_signal(self, sig: int) -> None:
        if self.returncode is None:  # a reaped pid may be another process's by now
            os.kill(self.pid, sig)

    def terminate(self) -> None:
        self.send_signal(signal.SIGTERM)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)


class Zygote:
    """The test process's side: starts the zygote, sends requests, hands each child its exit code."""

    def __init__(self, env: dict[str, str]) -> None:
        self._proc = subprocess.Popen([sys.executable, "-m", "tests.zygote"], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                      stderr=None, env=env, cwd=ROOT, start_new_session=True, preexec_fn=parent_death_preexec())
        self.changed = threading.Condition()
        self._running: dict[int, ZygoteChild] = {}
        self._replies: list[ZygoteChild | str] = []
        self._lock = threading.Lock()  # one request at a time: replies come in order
        ready = json.loads(self._proc.stdout.readline() or b'{"error": "the zygote exited before it was ready"}')  # type: ignore[union-attr]
        if "ready" not in ready:
            raise RuntimeError(f"tests.zygote: {ready.get('error')}")
        threading.Thread(target=self._read, name="zygote-reader", daemon=True).start()

    def alive(self) -> bool:
        return self._proc.poll() is None

    def _read(self) -> None:
        for line in self._proc.stdout:  # type: ignore[union-attr]
            msg = json.loads(line)
            with self.changed:  # an exit always comes after the reply that named its pid
                if "exit" in msg:
                    child = self._running.pop(msg["exit"], None)
                    if child is not None:
                        child._code = msg["code"]
                elif "pid" in msg:
                    child = self._running[msg["pid"]] = ZygoteChild(self, msg["pid"])
                    self._replies.append(child)
                else:
                    self._replies.append(str(msg.get("error")))
                self.changed.notify_all()
        with self.changed:
            self.changed.notify_all()

    def spawn(self, argv: list[str], env: dict[str, str], log: Path, cwd: Path = ROOT) -> ZygoteChild:
        """`python -m services.cli ARGV` forked from the zygote, its output appended to `log`."""
        with self._lock:
            request = json.dumps({"argv": argv, "env": env, "cwd": str(cwd), "log": str(log)}) + "\n"
            self._proc.stdin.write(request.encode())  # type: ignore[union-attr]
            self._proc.stdin.flush()  # type: ignore[union-attr]
            with self.changed:
                while not self._replies:
                    if not self.alive():
                        raise RuntimeError("tests.zygote exited")
                    self.changed.wait(0.5)
                reply = self._replies.pop(0)
        if isinstance(reply, str):
            raise RuntimeError(f"tests.zygote: {reply}")
        return reply


# what the interpreter and the native libraries read when they start (sys.path, buffering, hash seed, OpenMP's
# thread count): a child forked from the zygote keeps the zygote's, so only requests that agree are forked
START_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "LD_LIBRARY_PATH", "LD_PRELOAD")
ZYGOTE_START = {"PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1"}  # what the tests' service processes run with

_shared: Zygote | None = None
_shared_lock = threading.Lock()


def start_key(env: dict[str, str]) -> dict[str, str]:
    return {k: v for k, v in env.items() if k.startswith("PYTHON") or k in START_VARS}


def serves(env: dict[str, str], base: dict[str, str]) -> bool:
    """Whether a process with environment `env` may be forked from a zygote started with `base`."""
    return enabled() and start_key(env) == start_key({**base, **ZYGOTE_START})


def shared(base: dict[str, str]) -> Zygote:
    """This test process's zygote, started at the first call with `base` and ZYGOTE_START; each child gets its
    own request's environment, which `serves` must have accepted."""
    global _shared
    with _shared_lock:
        if _shared is None or not _shared.alive():
            _shared = Zygote({**base, **ZYGOTE_START})
        return _shared


def _run_and_exit() -> None:
    """Run the command as the interpreter runs `-m`, then leave as it does: an exit status as SystemExit's or an
    uncaught exception's, non-daemon threads joined, atexit handlers run, streams flushed. The interpreter's
    teardown of every module the zygote preloaded (torch, FastAPI and pybullet in every child) is skipped, which
    would add a second or more to each stop and change nothing a test can see."""
    import atexit
    import runpy

    code = 0
    try:
        sys.modules.pop(MODULE, None)  # as `-m` runs it: __main__ first, `services.cli` only when imported
        runpy.run_module(MODULE, run_name="__main__", alter_sys=True)
    except SystemExit as exit_:
        if exit_.code is None or isinstance(exit_.code, int):
            code = exit_.code or 0
        else:
            print(exit_.code, file=sys.stderr)
            code = 1
    except BaseException:
        sys.excepthook(*sys.exc_info())
        code = 1
    threading._shutdown()  # type: ignore[attr-defined]
    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        stream.flush()
    os._exit(code & 0xFF)


if __name__ == "__main__":
    _become(_serve())
    _run_and_exit()

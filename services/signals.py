"""Stopping a worker process on SIGTERM / SIGINT (the handler every worker entry point installs), and children
that die with the process that started them.

A process that starts others (`feudalnav up`, a sim worker's runner processes, a bench's or a test's service
tree) gives each child a parent-death signal (Linux prctl PR_SET_PDEATHSIG): when the parent dies, however it
dies (SIGKILL included), the kernel sends the child SIGTERM, and each child in turn takes its own children down.
Children often sit in sessions of their own (so that a terminal's Ctrl-C reaches only the parent, which stops them
in order), where a signal to the parent's group would not reach them: the parent-death signal does. It fires when
the *thread* that started the child ends, so children are started from a thread that lives as long as its process
(the main thread everywhere here).

And a quick exit: `freeze_heap_for_exit` at the end of each entry point (the command, a sim runner, a parallel
evaluation's child).
"""


from __future__ import annotations

import gc
import os
import signal
import sys
import threading
from collections.abc import Callable, Iterable

PR_SET_PDEATHSIG = 1


def stop_on_signals(
    stop: threading.Event | None = None, signals: Iterable[int] = (signal.SIGTERM, signal.SIGINT)
) -> threading.Event:
    """Install handlers (main thread only) that set `stop` on the first of `signals`; returns the event.

    Only the first signal sets the event. Event.set() takes the event's lock, and Python runs a handler in the
    main thread between two bytecodes, so a second signal handled while the first handler is inside set()
    (Ctrl-C, then `feudalnav up`'s SIGTERM) would wait on that lock for ever: the process would hang instead of
    stopping. Later signals therefore return at once; the flag is set before set() is called, so a handler
    nested inside set() always sees it.
    """
    event = stop if stop is not None else threading.Event()
    signalled = False

    def on_signal(signum: int, frame: object) -> None:
        nonlocal signalled
        if not signalled:
            signalled = True
            event.set()

    for sig in signals:
        signal.signal(sig, on_signal)
    return event


def _prctl() -> Callable[..., int] | None:
    if not sys.platform.startswith("linux"):
        return None
    import ctypes

    try:
        return ctypes.CDLL(None, use_errno=True).prctl  # type: ignore[no-any-return]
    except (OSError, AttributeError):
        return None


def parent_death_preexec(sig: int = signal.SIGTERM) -> Callable[[], None] | None:
    """A `preexec_fn` for subprocess.Popen / run: the child gets `sig` when its parent dies (None off Linux).

    libc is looked up here, in the parent, so that the forked child only makes the call before exec.
    """
    prctl = _prctl()
    if prctl is None:
        return None
    return lambda: prctl(PR_SET_PDEATHSIG, int(sig))  # type: ignore[misc]


def die_with_parent(parent_pid: int, sig: int = signal.SIGTERM) -> None:
    """For a child that starts itself (multiprocessing's spawn, a Pool's initializer): ask for `sig` when the
    parent dies, and exit at once if `parent_pid` is already gone (it died before the request was made)."""
    prctl = _prctl()
    if prctl is not None:
        prctl(PR_SET_PDEATHSIG, int(sig))
    if os.getppid() != parent_pid:
        os._exit(1)


def freeze_heap_for_exit() -> None:
    """Collect once, then move what is left out of the collector's reach, as the process is about to exit.

    Module teardown at exit sets off collections that each walk the whole heap, which is large once torch (or
    pybullet) is imported; after this they skip it (bench/bench_process_exit.py). The collection here runs the
    finalizers of the garbage cycles there are, as the exit's own would. For entry points only: a process that goes
    on running keeps what is frozen for good."""
    gc.collect()
    gc.freeze()


__all__ = ["die_with_parent", "freeze_heap_for_exit", "parent_death_preexec", "stop_on_signals"]

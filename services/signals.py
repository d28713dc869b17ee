"""Stopping a worker process on SIGTERM / SIGINT: the handler every worker entry point installs."""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterable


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


__all__ = ["stop_on_signals"]

"""More episodes in flight while they wait on a far agent worker: a runner process's slot count between its
`concurrency` and `max_concurrency`.

Each episode waits one agent round trip per step, so a runner whose agent worker is across a 20 ms link spends
most of its time waiting and its host's cores sit idle (Little's law: steps/s = episodes in flight / time per
step). More slots hide the round trip, but on a host whose cores are already busy they only add contention
(docs/service.md, "A 20 ms round trip"). So the
governor adds a slot only while both hold over its last window: the host has idle CPU, and the runner's slots
spent most of their time waiting for agent replies; it lets an extra slot go (after that slot's episode) when
the host has no idle CPU left. Decisions come from measurements of this host and process only.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

ADD_IDLE = 0.15  # host CPU idle fraction at or above which a slot may be added
DROP_IDLE = 0.05  # below which an extra slot is let go
ADD_WAITING = 0.5  # share of the slots' time spent waiting for agent replies at or above which a slot may be added
HISTORY = 1000  # windows kept in SlotGovernor.history (a worker runs for days)


@dataclass(frozen=True)
class Window:
    """What one governor window measured."""

    host_idle: float | None  # fraction of the host's CPU time idle (None: unknown, e.g. no /proc/stat)
    waiting: float  # agent round-trip seconds summed over the slots / (slots x window seconds)
    slots: int


def decide(w: Window, base: int, most: int) -> int:
    """+1, -1 or 0 slots for the next window."""
    if w.host_idle is None:
        return 0
    if w.host_idle >= ADD_IDLE and w.waiting >= ADD_WAITING and w.slots < most:
        return 1
    if w.host_idle < DROP_IDLE and w.slots > base:
        return -1
    return 0


def host_cpu_jiffies(stat: Path = Path("/proc/stat")) -> tuple[int, int] | None:
    """(total, idle + iowait) jiffies of all CPUs since boot; None where /proc/stat cannot be read."""
    try:
        fields = [int(v) for v in stat.read_text().split("\n", 1)[0].split()[1:]]
    except (OSError, ValueError):
        return None
    if len(fields) < 5:
        return None
    return sum(fields[:8]), fields[3] + fields[4]


class WaitMeter:
    """Seconds the slots spent waiting for agent replies (RemoteAgent adds each round trip), read and reset by
    the governor once per window."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._seconds = 0.0

    def add(self, seconds: float) -> None:
        with self._lock:
            self._seconds += seconds

    def take(self) -> float:
        with self._lock:
            seconds, self._seconds = self._seconds, 0.0
        return seconds


class SlotGovernor:
    """Runs the slots of one runner process: `base` always, up to `most` while `decide` says so.

    `start_slot(retire)` starts one slot thread, which must stop taking leases once `retire` is set (it finishes
    its episode first) and return."""

    def __init__(self, start_slot: Callable[[threading.Event], threading.Thread], base: int, most: int,
                 meter: WaitMeter, stop: threading.Event, *, window_s: float = 0.5,
                 cpu: Callable[[], tuple[int, int] | None] = host_cpu_jiffies,
                 on_change: Callable[[int, Window], None] | None = None) -> None:
        if not 1 <= base <= most:
            raise ValueError(f"slots: need 1 <= concurrency ({base}) <= max_concurrency ({most})")
        self._start_slot, self.base, self.most = start_slot, base, most
        self._meter, self._stop, self._window_s, self._cpu = meter, stop, window_s, cpu
        self._on_change = on_change
        self.slots: list[tuple[threading.Thread, threading.Event]] = []
        self.history: deque[int] = deque(maxlen=HISTORY)  # slot count after the last windows, for tests

    def _add(self) -> None:
        retire = threading.Event()
        self.slots.append((self._start_slot(retire), retire))

    def run(self) -> None:
        """Until `stop` and every slot has returned."""
        for _ in range(self.base):
            self._add()
        cpu0, t0 = self._cpu(), time.monotonic()
        self._meter.take()
        while not self._stop.wait(self._window_s):
            self.slots = [(t, r) for t, r in self.slots if t.is_alive() or not r.is_set()]
            cpu1, t1 = self._cpu(), time.monotonic()
            idle = None
            if cpu0 is not None and cpu1 is not None and cpu1[0] > cpu0[0]:
                idle = (cpu1[1] - cpu0[1]) / (cpu1[0] - cpu0[0])
            active = sum(1 for _, r in self.slots if not r.is_set())
            window = Window(idle, self._meter.take() / (max(1, active) * max(t1 - t0, 1e-6)), active)
            cpu0, t0 = cpu1, t1
            change = decide(window, self.base, self.most)
            if change > 0:
                self._add()
            elif change < 0:
                next(r for _, r in reversed(self.slots) if not r.is_set()).set()
            if change and self._on_change is not None:
                self._on_change(active + change, window)
            self.history.append(active + change)
        for t, _ in self.slots:
            while t.is_alive():
                t.join(timeout=0.5)

"""The sim worker's slot governor (sim_worker/service/slots.py): more episodes in flight only while the host has idle CPU
and the slots mostly wait on agent replies, extra ones let go when the host is saturated, never outside
[concurrency, max_concurrency]; and the worker settings refuse a max below the base."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from sim_worker.service.slots import ADD_IDLE, ADD_WAITING, DROP_IDLE, SlotGovernor, WaitMeter, Window, decide, host_cpu_jiffies
from sim_worker.service.worker import SimWorkerSettings

fractions = st.floats(min_value=0.0, max_value=1.0)


@given(idle=st.one_of(st.none(), fractions), waiting=st.floats(min_value=0.0, max_value=4.0),
       base=st.integers(1, 8), extra=st.integers(0, 8), slots=st.integers(1, 20))
def test_decide_stays_within_bounds_and_follows_its_rule(idle: float | None, waiting: float, base: int, extra: int, slots: int) -> None:
    most = base + extra
    slots = min(max(slots, base), most)
    change = decide(Window(idle, waiting, slots), base, most)
    assert base <= slots + change <= most
    if change == 1:
        assert idle is not None and idle >= ADD_IDLE and waiting >= ADD_WAITING
    if change == -1:
        assert idle is not None and idle < DROP_IDLE
    if idle is None:
        assert change == 0


def test_decide_cases() -> None:
    assert decide(Window(0.5, 0.8, 3), 3, 12) == 1  # a far agent worker: idle cores, slots waiting
    assert decide(Window(0.5, 0.1, 3), 3, 12) == 0  # idle but not waiting on agents: the queue is empty
    assert decide(Window(0.1, 0.9, 5), 3, 12) == 0  # between the thresholds: hold
    assert decide(Window(0.01, 0.9, 5), 3, 12) == -1  # saturated: let one go
    assert decide(Window(0.01, 0.9, 3), 3, 12) == 0  # never below concurrency
    assert decide(Window(0.9, 0.9, 12), 3, 12) == 0  # never above max_concurrency


def test_host_cpu_jiffies(tmp_path: Path) -> None:
    stat = tmp_path / "stat"
    stat.write_text("cpu  100 5 50 800 20 3 2 10 0 0\ncpu0 1 2 3 4 5 6 7 8 0 0\n")
    assert host_cpu_jiffies(stat) == (990, 820)
    stat.write_text("garbage\n")
    assert host_cpu_jiffies(stat) is None
    assert host_cpu_jiffies(tmp_path / "missing") is None


class FakeHost:
    """Jiffies that advance by 100 a call with the idle share the test sets."""

    def __init__(self) -> None:
        self.idle = 0.5
        self.total = 0
        self.idle_jiffies = 0

    def __call__(self) -> tuple[int, int]:
        self.total += 100
        self.idle_jiffies += int(100 * self.idle)
        return self.total, self.idle_jiffies


def test_governor_grows_while_waiting_on_idle_host_then_lets_extra_slots_go() -> None:
    stop = threading.Event()
    meter = WaitMeter()
    host = FakeHost()
    running: set[int] = set()
    lock = threading.Lock()
    finished_episodes: list[int] = []

    def start_slot(retire: threading.Event) -> threading.Thread:
        def slot() -> None:
            me = threading.get_ident()
            with lock:
                running.add(me)
            while not stop.is_set() and not retire.is_set():
                meter.add(0.009)  # 90 % of each 10 ms spent waiting on an agent reply
                time.sleep(0.01)
            finished_episodes.append(me)  # a retired slot ends its episode, then returns
            with lock:
                running.discard(me)

        t = threading.Thread(target=slot, daemon=True)
        t.start()
        return t

    gov = SlotGovernor(start_slot, 2, 5, meter, stop, window_s=0.05, cpu=host)
    runner = threading.Thread(target=gov.run)
    runner.start()
    deadline = time.monotonic() + 10
    while len(running) < 5 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert len(running) == 5, f"grew only to {len(running)} (history {gov.history})"
    time.sleep(0.2)
    assert max(gov.history) == 5, "must not grow past max_concurrency"
    host.idle = 0.0  # saturated: extra slots go, down to the base
    deadline = time.monotonic() + 10
    while len(running) > 2 and time.monotonic() < deadline:
        time.sleep(0.01)
    time.sleep(0.2)
    assert len(running) == 2 and min(list(gov.history)[-3:]) == 2
    assert len(finished_episodes) == 3
    stop.set()
    runner.join(timeout=10)
    assert not runner.is_alive() and not running


def test_governor_holds_at_base_without_waiting_or_without_proc_stat() -> None:
    for cpu in (FakeHost(), lambda: None):
        stop = threading.Event()
        started: list[threading.Event] = []

        def start_slot(retire: threading.Event) -> threading.Thread:
            started.append(retire)
            t = threading.Thread(target=stop.wait, daemon=True)
            t.start()
            return t

        gov = SlotGovernor(start_slot, 3, 8, WaitMeter(), stop, window_s=0.02, cpu=cpu)  # type: ignore[arg-type]
        runner = threading.Thread(target=gov.run)
        runner.start()
        time.sleep(0.3)
        stop.set()
        runner.join(timeout=5)
        assert len(started) == 3 and set(gov.history) == {3}


def test_settings_refuse_a_max_below_the_base() -> None:
    assert SimWorkerSettings(concurrency=3, max_concurrency=12).max_concurrency == 12
    with pytest.raises(ValueError, match=r"max_concurrency \(2\) must be at least concurrency \(3\)"):
        SimWorkerSettings(concurrency=3, max_concurrency=2)
    with pytest.raises(ValueError, match="slots: need 1 <= concurrency"):
        SlotGovernor(lambda r: threading.Thread(), 4, 2, WaitMeter(), threading.Event())


def test_the_command_names_a_max_below_the_base(capsys: pytest.CaptureFixture[str]) -> None:
    from services.cli import main

    assert main(["sim-worker", "--connect", "tcp/127.0.0.1:9", "--concurrency", "3", "--max-concurrency", "2"]) == 2
    err = capsys.readouterr().err
    assert "feudalnav sim-worker: error:" in err and "max_concurrency (2) must be at least concurrency (3)" in err

"""Worker processes stop on the first SIGTERM/SIGINT, and later signals cannot hang them (services.signals).

A handler that calls Event.set() on every signal deadlocks when a second signal is handled inside the first
one's set(), which holds the event's lock (Ctrl-C to the terminal's group, then `feudalnav up`'s SIGTERM).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest

from services.signals import stop_on_signals

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def _restore_handlers() -> Iterator[None]:
    old = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)}
    yield
    for s, handler in old.items():
        signal.signal(s, handler)


def second_signal_inside_set_returns(stop: threading.Event) -> bool:
    """Handle a SIGTERM, then a SIGINT while the event's lock is held (as Event.set() holds it); whether the second
    handler returns instead of waiting on the lock. (A thread stands in for the nested call, which would deadlock.)"""
    signal.getsignal(signal.SIGTERM)(signal.SIGTERM, None)  # type: ignore[operator]
    assert stop.is_set()
    with stop._cond:  # noqa: SLF001 - the lock Event.set() takes
        t = threading.Thread(target=signal.getsignal(signal.SIGINT), args=(signal.SIGINT, None), daemon=True)
        t.start()
        t.join(2.0)
        return not t.is_alive()


def test_only_the_first_signal_sets_the_event() -> None:
    stop = stop_on_signals()
    assert not stop.is_set()
    assert second_signal_inside_set_returns(stop)
    # the test itself tells the two apart: a handler that sets the event every time waits on the lock
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    assert not second_signal_inside_set_returns(stop)


@pytest.mark.parametrize("command", ["sim-worker", "agent-worker", "sim-runner"])
def test_every_worker_entry_point_installs_the_once_only_handler(command: str, monkeypatch: pytest.MonkeyPatch) -> None:
    import agent_worker.serve.worker
    import sim_worker.service.worker
    from services.cli import build_parser

    seen: list[bool] = []

    def fake_main(settings: object, stop: threading.Event) -> int:
        seen.append(second_signal_inside_set_returns(stop))
        return 0

    module = agent_worker.serve.worker if command == "agent-worker" else sim_worker.service.worker
    monkeypatch.setattr(module, "main", fake_main)
    if command == "sim-runner":  # one runner process of `sim-worker --processes N`
        parents: list[int] = []  # it asks to die with its supervisor (not done here: this is pytest's process)
        monkeypatch.setattr(sim_worker.service.worker, "die_with_parent", parents.append)
        with pytest.raises(SystemExit) as done:
            sim_worker.service.worker._runner_process(sim_worker.service.worker.SimWorkerSettings().model_dump_json(), os.getppid())  # noqa: SLF001
        assert done.value.code == 0 and parents == [os.getppid()]
    else:
        args = build_parser().parse_args([command])
        assert args.func(args) == 0
    assert seen == [True]


def test_a_burst_of_signals_ends_the_process_at_once() -> None:
    code = (
        "from services.signals import stop_on_signals\n"
        "stop = stop_on_signals()\n"
        "print('ready', flush=True)\n"
        "while not stop.wait(0.001):\n"
        "    pass\n"
    )
    for _ in range(5):
        proc = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, stdout=subprocess.PIPE)
        try:
            assert proc.stdout is not None and proc.stdout.readline() == b"ready\n"
            for k in range(200):  # SIGTERM and SIGINT in quick succession, many inside the first handler's set()
                if proc.poll() is not None:
                    break
                proc.send_signal(signal.SIGTERM if k % 2 else signal.SIGINT)
            assert proc.wait(timeout=5) in (0, -signal.SIGTERM, -signal.SIGINT)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            if proc.stdout is not None:
                proc.stdout.close()


def test_the_exit_freeze_finalizes_the_garbage_first_and_the_command_goes_through_it() -> None:
    # a garbage cycle with a finalizer, made before the freeze: collected (its finalizer run) before what is left
    # is frozen, as the interpreter's own exit would have done
    code = (
        "import gc, sys\n"
        "from services.signals import freeze_heap_for_exit\n"
        "class Node:\n"
        "    def __del__(self):\n"
        "        print('finalized', flush=True)\n"
        "a, b = Node(), Node()\n"
        "a.other, b.other = b, a\n"
        "del a, b\n"
        "gc.disable()\n"  # only the freeze's own collection may find the cycle
        "freeze_heap_for_exit()\n"
        "print('frozen', gc.get_freeze_count() > 1000, flush=True)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60, check=True).stdout
    assert out.splitlines() == ["finalized", "finalized", "frozen True"], out
    # `python -m services.cli` and the console script end through run(), which freezes after main()
    probe = ("import gc, runpy, sys\n"
             "sys.argv = ['feudalnav', 'agents', '--json']\n"
             "try:\n"
             "    runpy.run_module('services.cli', run_name='__main__')\n"
             "except SystemExit as e:\n"
             "    print('exit', e.code, 'frozen', gc.get_freeze_count() > 0, file=sys.stderr)\n")
    done = subprocess.run([sys.executable, "-c", probe], cwd=ROOT, capture_output=True, text=True, timeout=120, check=True)
    assert done.stderr.strip().splitlines()[-1] == "exit 0 frozen True", done.stderr
    import tomllib

    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert scripts["feudalnav"] == "services.cli:run"

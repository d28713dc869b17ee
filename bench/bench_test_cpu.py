"""Where the test suite's CPU goes, by process: `make test`'s pytest run with every process of its tree sampled.

`make test` keeps both cores busy, so its wall time follows the CPU its processes spend; `pytest --durations` shows
wall time, and bench/bench_test_files.py runs each file alone. This runs the suite as `make test` runs it (the
Makefile's pytest command) while a thread here reads /proc every 0.25 s: each process of the pytest run's tree
(its pid, start time, parent, command line and CPU seconds so far), grouped by kind: the pytest controller, the
xdist workers (the tests' own code), the tests' zygote and the service processes it forks (tests/zygote.py),
processes started by multiprocessing's spawn (sim runner processes, parallel evaluations, episode generation),
other `python -m services.cli` commands by subcommand, the browser, the rest. Beside them, the machine's busy CPU
seconds over the run (/proc/stat): what the sampling missed (processes shorter than a sample, other load) is the
difference. A process of this checkout's interpreter that started during the run counts even where it left the tree
(the zygote's children are reparented to init). Nothing else should run meanwhile. Linux only.

    python bench/bench_test_cpu.py [-- PYTEST_ARGS ...]

Records bench/results/test_cpu.json.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import threading
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

from benchlib import PYTEST_SUMMARY, all_and_idle_jiffies, machine_info, record  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
HZ = os.sysconf("SC_CLK_TCK")
MAKE_PYTEST = ["-q", "-n", "auto", "--dist", "loadfile", "--no-loadscope-reorder"]  # the Makefile's `test` target


def read_proc(pid: str) -> tuple[str, int, float, str] | None:
    """(start time, parent pid, CPU seconds, command line) of a live process, or None if it is gone."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace").strip()
    except OSError:
        return None
    fields = stat.rpartition(")")[2].split()  # after the command name, which may hold spaces
    return fields[19], int(fields[1]), (int(fields[11]) + int(fields[12])) / HZ, cmdline


class Sampler(threading.Thread):
    """Every process's latest CPU seconds, parent and command line, keyed by (pid, start time)."""

    def __init__(self, interval_s: float = 0.25) -> None:
        super().__init__(daemon=True)
        self.interval_s = interval_s
        self.seen: dict[tuple[str, str], dict[str, Any]] = {}
        self.before: set[tuple[str, str]] = set()
        self.stop = threading.Event()
        self.sample()
        self.before = set(self.seen)  # running before the suite: not the suite's

    def sample(self) -> None:
        for pid in os.listdir("/proc"):
            if pid.isdigit() and (info := read_proc(pid)) is not None:
                start, ppid, cpu, cmdline = info
                row = self.seen.setdefault((pid, start), {"pid": int(pid), "cmdline": cmdline})
                row.update(ppid=ppid, cpu_s=cpu)
                if cmdline and not row["cmdline"]:
                    row["cmdline"] = cmdline

    def run(self) -> None:
        while not self.stop.wait(self.interval_s):
            self.sample()


def kind(cmdline: str, ppid_kind: str | None) -> str:
    """The group a process of the suite's tree counts in."""
    if "tests.zygote" in cmdline:
        return "zygote and the service processes it forks"
    if "multiprocessing.spawn" in cmdline or "multiprocessing.resource_tracker" in cmdline:
        return "multiprocessing spawn (runners, parallel evaluations, episode generation)"
    if "chrom" in cmdline or "playwright" in cmdline:
        return "browser (chromium, playwright's driver)"
    if "exec(eval(sys.s" in cmdline or "execnet" in cmdline:
        return "xdist workers (the tests' own code)"
    if m := re.search(r"(?:services\.cli|bin/feudalnav) (\S+)", cmdline):
        return f"services.cli {m.group(1)}"
    if ppid_kind is not None and ppid_kind.startswith("multiprocessing"):
        return ppid_kind
    return "other"


def group(sampler: Sampler, root_pid: int) -> dict[str, dict[str, float]]:
    """CPU seconds and process counts per kind, over the processes descended from ``root_pid``."""
    by_pid = {row["pid"]: row for key, row in sampler.seen.items() if key not in sampler.before}
    kinds: dict[int, str] = {}

    def descends(pid: int) -> bool:
        hops = 0
        while pid not in (0, 1) and hops < 64:
            if pid == root_pid:
                return True
            row = by_pid.get(pid)
            if row is None:
                return False
            pid, hops = row["ppid"], hops + 1
        return False

    out: dict[str, dict[str, float]] = defaultdict(lambda: {"cpu_s": 0.0, "processes": 0})
    for pid in sorted(by_pid):  # parents before children, mostly: a child of a spawned process inherits its kind
        row = by_pid[pid]
        if pid == root_pid:
            k = "pytest controller"
        elif descends(pid) or sys.executable in row["cmdline"]:  # the zygote's children are reparented to init
            k = kind(row["cmdline"], kinds.get(row["ppid"]))
        else:
            continue
        kinds[pid] = k
        out[k]["cpu_s"] += row["cpu_s"]
        out[k]["processes"] += 1
    return {k: {"cpu_s": round(v["cpu_s"], 1), "processes": int(v["processes"])}
            for k, v in sorted(out.items(), key=lambda kv: -kv[1]["cpu_s"])}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("pytest_args", nargs="*", help="pytest arguments after `--` (default: the Makefile's)")
    options = parser.parse_args()
    args = options.pytest_args or MAKE_PYTEST
    sampler = Sampler()
    sampler.start()
    all0, idle0 = all_and_idle_jiffies()
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "pytest", *args], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    out, _ = proc.communicate()
    wall = time.perf_counter() - t0
    all1, idle1 = all_and_idle_jiffies()
    sampler.stop.set()
    sampler.join()
    groups = group(sampler, proc.pid)
    sampled = sum(g["cpu_s"] for g in groups.values())
    busy = ((all1 - all0) - (idle1 - idle0)) / HZ
    lines = out.strip().splitlines()
    found = PYTEST_SUMMARY.search(lines[-1]) if lines else None
    payload = {"machine": machine_info(), "pytest_args": args, "returncode": proc.returncode, "wall_s": round(wall, 1),
               "passed": int(found.group(2)) if found else None, "failed": int(found.group(1) or 0) if found else None,
               "machine_busy_cpu_s": round(busy, 1), "sampled_cpu_s": round(sampled, 1),
               "sampled_share_of_busy": round(sampled / busy, 3) if busy else None, "by_kind": groups}
    print(f"pytest {' '.join(args)}: rc {proc.returncode}, {wall:.0f} s wall, machine busy {busy:.0f} CPU s, sampled {sampled:.0f}")
    for k, g in groups.items():
        print(f"  {g['cpu_s']:7.1f} s  {g['processes']:4d} processes  {k}")
    if proc.returncode != 0:
        print("\n".join(lines[-30:]))
    print("recorded", record("test_cpu", payload))


if __name__ == "__main__":
    main()

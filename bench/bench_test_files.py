"""Where the test suite's CPU goes: each test file run alone, its wall time and the machine's CPU seconds meanwhile.

`make test` keeps both cores busy (bench/bench_test_workers.py), so its wall time follows the suite's CPU, and the
CPU a file costs is not what `pytest --durations` shows (a test waiting on a service takes wall time, not CPU; the
services a test starts run in processes pytest does not see). Each file runs alone here, in one pytest process
without xdist, and the machine's busy jiffies from /proc/stat over its run are its CPU, whichever process spent
them. Nothing else should run meanwhile (the figures include any other load). Linux only.

    python bench/bench_test_files.py [--files tests/test_a.py ...] [--top 25]

Records bench/results/test_files.json (every file, largest CPU first).
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

from benchlib import all_and_idle_jiffies, machine_info, record  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
HZ = os.sysconf("SC_CLK_TCK")


def run_file(path: str) -> dict[str, Any]:
    all0, idle0 = all_and_idle_jiffies()
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:xdist", "-p", "no:cacheprovider", path],
                          cwd=ROOT, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    all1, idle1 = all_and_idle_jiffies()
    cpu_s = ((all1 - all0) - (idle1 - idle0)) / HZ  # /proc/stat's first line sums every CPU's jiffies
    summary = next((line for line in reversed(proc.stdout.splitlines()) if re.search(r"\d+ (passed|failed|skipped)", line)), "")
    return {"file": path, "wall_s": round(wall, 2), "cpu_s": round(cpu_s, 2),
            "returncode": proc.returncode, "summary": summary.strip("= ")}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--files", nargs="*", help="test files (default: every tests/test_*.py)")
    parser.add_argument("--top", type=int, default=25, help="how many to print")
    options = parser.parse_args()
    files = options.files or sorted(str(p.relative_to(ROOT)) for p in (ROOT / "tests").glob("test_*.py"))
    rows = []
    t0 = time.perf_counter()
    for i, path in enumerate(files, 1):
        row = run_file(path)
        rows.append(row)
        print(f"[{i}/{len(files)}] {row['cpu_s']:7.1f} s CPU {row['wall_s']:7.1f} s wall  {path}  {row['summary']}", flush=True)
    rows.sort(key=lambda r: -r["cpu_s"])
    total_cpu = sum(r["cpu_s"] for r in rows)
    total_wall = sum(r["wall_s"] for r in rows)
    print(f"\nall files: {total_cpu:.0f} s CPU, {total_wall:.0f} s wall one after another "
          f"({time.perf_counter() - t0:.0f} s with pytest's start per file)")
    for row in rows[: options.top]:
        print(f"{row['cpu_s']:7.1f} s CPU ({100 * row['cpu_s'] / total_cpu:4.1f} %) {row['wall_s']:7.1f} s wall  {row['file']}")
    failed = [r["file"] for r in rows if r["returncode"] not in (0, 5)]
    if failed:
        print(f"files that did not pass alone: {failed}")
    print(record("test_files", {"machine": machine_info(("pytest",)), "total_cpu_s": round(total_cpu, 1),
                                "total_wall_s": round(total_wall, 1), "files": rows}))


if __name__ == "__main__":
    main()

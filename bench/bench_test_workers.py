"""The test suite at one, one and a half or two xdist workers a usable core, side by side: wall time and how busy the
cores were.

Each turn runs `pytest -q -n N --dist loadfile --no-loadscope-reorder` (the README's test command's pytest part) and
reads /proc/stat before and after: the busy fraction is 1 - (idle + iowait) / all jiffies over the run. This
is what chose `make test`'s `-n auto`: one and a half workers a usable core (tests/conftest.py). Linux only; nothing else should run meanwhile.

Run: python bench/bench_test_workers.py [--per-core 1 1.5 2] [--turns 1]
Records bench/results/test_workers.json; the runs of the records before it are kept in its `earlier` list.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

from benchlib import RESULTS_DIR, cpu_times, idle_fraction, machine_info, record  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def run_suite(workers: int) -> dict[str, Any]:
    """One run of the suite at `workers` xdist workers: wall seconds, busy fraction, pytest's summary line."""
    before, t0 = cpu_times(), time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-n", str(workers), "--dist", "loadfile",
                           "--no-loadscope-reorder", "-p", "no:cacheprovider", "-rfE"], cwd=ROOT, capture_output=True, text=True)
    wall, idle = time.perf_counter() - t0, idle_fraction(before, cpu_times())
    summary = next((line for line in reversed(proc.stdout.splitlines()) if re.search(r"\d+ (passed|failed)", line)), "")
    failed = [line.split()[1] for line in proc.stdout.splitlines() if line.startswith(("FAILED ", "ERROR "))]
    return {"workers": workers, "wall_s": round(wall, 1), "busy": None if idle is None else round(1 - idle, 3),
            "returncode": proc.returncode, "summary": summary.strip("= "), "failed": failed}


def earlier_records() -> list[dict[str, Any]]:
    """The runs of the record this run replaces, and those it kept, newest first: a new run adds to the record."""
    path = RESULTS_DIR / "test_workers.json"
    if not path.is_file():
        return []
    last = json.loads(path.read_text())
    kept = {k: last[k] for k in ("when", "machine", "usable_cores", "runs") if k in last}
    return [kept, *last.get("earlier", [])]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--per-core", type=float, nargs="+", default=[1, 2],
                    help="xdist workers a usable core (rounded to a whole number of workers), one run each")
    ap.add_argument("--turns", type=int, default=1, help="rounds over --per-core, interleaved")
    args = ap.parse_args(argv)
    if not Path("/proc/stat").is_file():
        ap.error("needs /proc/stat (Linux)")
    cores = len(os.sched_getaffinity(0))
    runs = []
    for turn in range(args.turns):
        for k in args.per_core:
            r = {"turn": turn, "per_core": k, **run_suite(max(1, round(k * cores)))}
            print(f"turn {turn}: {r['workers']} workers ({k:g} a core): {r['wall_s']:.0f} s, cores {100 * r['busy']:.0f} % "
                  f"busy; {r['summary']}" + "".join(f"\n  failed: {t}" for t in r["failed"]), flush=True)
            runs.append(r)
    path = record("test_workers", {"machine": machine_info(("pytest", "pytest-xdist")), "usable_cores": cores, "runs": runs,
                                   "earlier": earlier_records()})
    print(f"recorded {path}")
    return 0 if all(r["returncode"] == 0 for r in runs) else 1


if __name__ == "__main__":
    raise SystemExit(main())

"""`make test` from a clean clone as a fresh machine runs it, for one or more commits side by side.

Each turn clones this repository, checks out each commit in turn (alternating which goes first, as this VM's speed
drifts within minutes) and times `make test` there: set-up (venv, packages, bytecode), import contracts, the test
modules' rewrite cache, then the suite. Every run has caches of its own that start empty (uv's: UV_CACHE_DIR; the
suite's ONNX exports: FEUDALNAV_ONNX_CACHE), as on a machine that never ran it; pip's wheels come from the registry
or the machine's local wheel folder as in CI, and chromium is what the machine has. Per run: wall seconds of the
whole command, pytest's own seconds from its summary line, the seconds before pytest started, the tests passed and
the machine's busy fraction meanwhile.

    python bench/bench_clean_clone.py --commits BEFORE AFTER [--turns 1] [--name clean_clone]

Records bench/results/<name>.json (clean_clone.json by default). Nothing else should run meanwhile.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

from benchlib import PYTEST_SUMMARY, cpu_times, idle_fraction, machine_info, record  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def resolve(commit: str) -> str:
    done = subprocess.run(["git", "rev-parse", "--verify", f"{commit}^{{commit}}"], cwd=ROOT, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"--commits: {commit!r} is not a commit of this repository")
    return done.stdout.strip()


def one(commit: str, workdir: Path) -> dict[str, Any]:
    clone = workdir / f"clone-{commit[:10]}"
    subprocess.run(["git", "clone", "-q", str(ROOT), str(clone)], check=True)
    subprocess.run(["git", "checkout", "-q", commit], cwd=clone, check=True)
    env = {**os.environ, "UV_CACHE_DIR": str(workdir / f"uv-{commit[:10]}"),
           "FEUDALNAV_ONNX_CACHE": str(workdir / f"onnx-{commit[:10]}")}
    before, t0 = cpu_times(), time.perf_counter()
    proc = subprocess.run(["make", "test"], cwd=clone, env=env, capture_output=True, text=True)
    wall, idle = time.perf_counter() - t0, idle_fraction(before, cpu_times())
    found = PYTEST_SUMMARY.search(proc.stdout.splitlines()[-1] if proc.stdout.strip() else "")
    pytest_s = float(found.group(3)) if found else None
    return {
        "commit": commit, "returncode": proc.returncode, "wall_s": round(wall, 1), "pytest_s": pytest_s,
        "before_pytest_s": round(wall - pytest_s, 1) if pytest_s is not None else None,
        "passed": int(found.group(2)) if found else None, "failed": int(found.group(1) or 0) if found else None,
        "busy": None if idle is None else round(1 - idle, 3),
        "tail": proc.stdout[-8000:] if proc.returncode != 0 else "",  # a failure's report, before its clone goes
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--commits", nargs="+", required=True, help="commits (or refs) of this repository to time")
    parser.add_argument("--turns", type=int, default=1)
    parser.add_argument("--name", default="clean_clone", help="the record's name under bench/results/")
    options = parser.parse_args()
    if options.turns < 1:
        parser.error("--turns must be >= 1")
    if not re.fullmatch(r"[A-Za-z0-9_.-]+", options.name) or options.name.startswith("."):
        parser.error(f"--name {options.name!r}: letters, digits, '_', '-' and '.' only (a file name under bench/results/)")
    commits = [resolve(c) for c in options.commits]
    runs: list[dict[str, Any]] = []
    for turn in range(options.turns):
        order = commits if turn % 2 == 0 else commits[::-1]
        for commit in order:
            with tempfile.TemporaryDirectory(prefix="feudalnav-clean-") as tmp:
                run = {"turn": turn, **one(commit, Path(tmp))}
            runs.append(run)
            print(f"turn {turn} {commit[:10]}: {run['wall_s']:.0f} s (pytest {run['pytest_s']} s, before it "
                  f"{run['before_pytest_s']} s), {run['passed']} passed, {run['failed']} failed, busy {run['busy']}", flush=True)
    path = record(options.name, {"machine": machine_info(("numpy",)), "commits": commits, "runs": runs})
    print(f"-> {path}")


if __name__ == "__main__":
    main()

"""Run every benchmark script in bench/ (each prints its table and records bench/results/<name>.json)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from services.signals import parent_death_preexec


# the arguments the README's figures were recorded with
# bench_int8.py times the committed ranges' graphs; --calibrate would rewrite the committed ranges
ARGS = {"bench_service.py": ["--feudalnav"], "bench_int8.py": ["--time"]}


def main() -> int:
    here = Path(__file__).resolve().parent
    failed = []
    for script in sorted(here.glob("bench_*.py")):
        print(f"== {script.name}", flush=True)
        # each bench stops if this one is killed (and takes what it started with it: services.signals)
        if subprocess.run([sys.executable, str(script), *ARGS.get(script.name, [])], cwd=here.parent,
                          preexec_fn=parent_death_preexec()).returncode != 0:
            failed.append(script.name)
    if failed:
        print(f"failed: {', '.join(failed)}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())

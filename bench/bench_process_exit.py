"""What a `feudalnav` process's exit costs, with and without services.cli.run's collect-and-freeze before it.

Each round runs the same command both ways, interleaved (this VM's speed drifts within minutes):
- `python -m services.cli ARGS` (what the console script and the service's processes run: main(), then
  gc.collect() and gc.freeze() before the interpreter's exit), and
- `python -c "... sys.exit(services.cli.main(ARGS))"` (main() alone: the interpreter's own exit).
Per way: the wall time of the whole command, and the time from its last line of output to its exit (the
child prints a monotonic clock reading on stderr as it leaves main; CLOCK_MONOTONIC is shared by the processes
of one machine). Commands: `agents --json` (imports torch, for the FeudalNav and BC agents' options) and
`map --house test_000` (the sim side: pybullet, no torch; its house is made once, in a temporary folder, before
the rounds).

    python bench/bench_process_exit.py [--rounds 5]

Records bench/results/process_exit.json.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from benchlib import machine_info, record  # noqa: E402

def commands(tmp: Path) -> dict[str, list[str]]:
    return {"agents --json": ["agents", "--json"],
            "map --house test_000": ["map", "--house", "test_000", "--data-dir", str(tmp), "--out", str(tmp / "map.png")]}
# both ways print the clock as main() returns, then leave as their way does; the first through services.cli.run itself
WAYS = {
    "run (collect + freeze)": "import sys, time\nfrom services import cli\nsys.argv = ['feudalnav', *ARGS]\noriginal = cli.main\n"
                              "def timed(argv=None):\n"
                              "    code = original(argv)\n"
                              "    print(repr(time.monotonic()), file=sys.stderr, flush=True)\n"
                              "    return code\n"
                              "cli.main = timed\nsys.exit(cli.run())",
    "main alone": "import sys, time\nfrom services import cli\ncode = cli.main(ARGS)\n"
                  "print(repr(time.monotonic()), file=sys.stderr, flush=True)\nsys.exit(code)",
}


def one(way: str, args: list[str]) -> dict[str, float]:
    code = WAYS[way].replace("ARGS", json.dumps(args))
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    end = time.monotonic()
    left_main = float(proc.stderr.strip().splitlines()[-1])
    return {"wall_s": end - t0, "exit_s": end - left_main}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=5)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-exit-") as tmp:
        cmds = commands(Path(tmp))
        samples: dict[str, dict[str, list[dict[str, float]]]] = {c: {w: [] for w in WAYS} for c in cmds}
        for argv in cmds.values():  # untimed: the house is generated at the first map
            one("main alone", argv)
        for _ in range(args.rounds):
            for name, argv in cmds.items():
                for way in WAYS:
                    samples[name][way].append(one(way, argv))
    summary: dict[str, Any] = {}
    for name in cmds:
        summary[name] = {}
        for way in WAYS:
            rows = samples[name][way]
            summary[name][way] = {k: round(statistics.median(r[k] for r in rows), 3) for k in ("wall_s", "exit_s")}
        print(f"{name}: " + "; ".join(f"{way}: wall {v['wall_s']:.2f} s, exit {v['exit_s']:.2f} s" for way, v in summary[name].items()))
    path = record("process_exit", {"machine": machine_info(("torch",)), "rounds": args.rounds, "summary": summary,
                                   "samples": samples})
    print(f"recorded {path}")


if __name__ == "__main__":
    main()

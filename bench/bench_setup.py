"""`make setup` from a clean clone with uv against pip, side by side: the set-up part of a fresh machine's `make test`.

Each turn clones this repository's HEAD into a temporary folder and runs `make setup INSTALLER=uv` and
`make setup INSTALLER=pip` there (alternating which goes first, as this VM's speed drifts within minutes), each
with an empty uv cache of its own (UV_CACHE_DIR in the temporary folder: a fresh machine has none; pip's wheels come
from the registry or the machine's local wheel folder as in CI). Per run: wall seconds of the whole target (venv,
packages, bytecode), the installer that did the work (the uv way falls back to pip where uv cannot be used) and the
packages installed, which must be the same both ways (the installers themselves apart).

    python bench/bench_setup.py [--turns 2]

Records bench/results/setup.json. Nothing else should run meanwhile.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

from benchlib import machine_info, record  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
INSTALLERS = frozenset({"pip", "uv"})


def packages(venv: Path) -> dict[str, str]:
    """name -> version of what the venv holds (pip's view, the same whichever installer put it there)."""
    out = subprocess.run([str(venv / "bin" / "python"), "-m", "pip", "list", "--format=freeze"], check=True,
                         capture_output=True, text=True).stdout
    pairs = (line.split("==", 1) for line in out.splitlines() if "==" in line)
    return {name.lower(): version for name, version in pairs}


def one(installer: str, workdir: Path) -> dict[str, Any]:
    clone = workdir / f"clone-{installer}"
    subprocess.run(["git", "clone", "-q", str(ROOT), str(clone)], check=True)
    env = {**os.environ, "UV_CACHE_DIR": str(workdir / f"uv-cache-{installer}")}
    t0 = time.perf_counter()
    proc = subprocess.run(["make", "setup", f"INSTALLER={installer}"], cwd=clone, env=env, capture_output=True,
                          text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"make setup INSTALLER={installer} failed ({proc.returncode}):\n{proc.stderr[-4000:]}")
    used = "uv" if "uv_install: installed with uv" in proc.stderr else "pip"
    return {"installer": installer, "used": used, "wall_s": round(wall, 1), "packages": packages(clone / ".venv")}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--turns", type=int, default=2)
    options = parser.parse_args()
    runs: list[dict[str, Any]] = []
    for turn in range(options.turns):
        order = ("uv", "pip") if turn % 2 == 0 else ("pip", "uv")
        for installer in order:
            with tempfile.TemporaryDirectory(prefix="bench-setup-") as tmp:
                run = {"turn": turn, **one(installer, Path(tmp))}
            print(f"turn {turn} {installer:>3} (used {run['used']}): {run['wall_s']:.1f} s", flush=True)
            runs.append(run)
    # the installers themselves differ by design (uv, and the newest pip, are in the uv way's venv)
    def project(run: dict[str, Any]) -> dict[str, str]:
        return {k: v for k, v in run["packages"].items() if k not in INSTALLERS}

    same = all(project(run) == project(runs[0]) for run in runs)
    walls = {name: [r["wall_s"] for r in runs if r["installer"] == name] for name in ("uv", "pip")}
    ratio = sum(walls["uv"]) / sum(walls["pip"])
    print(f"uv / pip wall: {ratio:.2f} (uv {walls['uv']}, pip {walls['pip']}); same packages: {same}")
    for run in runs[1:]:
        first, this = project(runs[0]), project(run)
        diff = {k: (first.get(k), this.get(k)) for k in first.keys() | this.keys() if first.get(k) != this.get(k)}
        if diff:
            print(f"  {run['installer']} turn {run['turn']} differs from the first run: {diff}")
    payload = {"machine": machine_info(("pip", "uv")), "runs": [{k: v for k, v in r.items() if k != "packages"} for r in runs],
               "uv_over_pip_wall": round(ratio, 3), "same_packages": same, "packages": project(runs[0]),
               "installers": {r["installer"]: {k: r["packages"].get(k) for k in sorted(INSTALLERS)} for r in runs}}
    print(record("setup", payload))


if __name__ == "__main__":
    main()

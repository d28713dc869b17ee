"""What every benchmark records beside its figures: the machine it ran on, and where results go."""

from __future__ import annotations

import json
import os
import platform
import re
import time
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

RESULTS_DIR = Path(__file__).resolve().parent / "results"
# pytest's last line: "[N failed, ]M passed[, ...] in S.SSs" (groups: failed, passed, seconds)
PYTEST_SUMMARY = re.compile(r"(?:(\d+) failed, )?(\d+) passed.* in ([\d.]+)s")


def _package_version(name: str) -> str | None:
    try:
        return version(name)
    except PackageNotFoundError:
        return None


def machine_info(packages: tuple[str, ...] = ("numpy",), **extra: Any) -> dict[str, Any]:
    """CPU model, core counts, load, Python and the versions of the named packages."""
    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    info: dict[str, Any] = {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "cores_usable": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        "load_average_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        "python": platform.python_version(),
        "platform": platform.platform(),
    }
    info.update({name: _package_version(name) for name in packages})
    info.update(extra)
    return info


def record(name: str, payload: dict[str, Any], results_dir: Path = RESULTS_DIR) -> Path:
    """Write bench/results/<name>.json with a timestamp; returns its path."""
    results_dir.mkdir(parents=True, exist_ok=True)
    path = results_dir / f"{name}.json"
    body = {"benchmark": name, "when": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), **payload}
    path.write_text(json.dumps(body, indent=1) + "\n")
    return path


def cpu_times() -> tuple[float, float, float] | None:
    """(total, steal, idle + iowait) jiffies of all CPUs since boot, from /proc/stat; None where there is none."""
    try:
        fields = Path("/proc/stat").read_text().splitlines()[0].split()[1:]
    except (OSError, IndexError):
        return None
    values = [float(v) for v in fields[:8]]
    return sum(values), values[7] if len(values) > 7 else 0.0, values[3] + (values[4] if len(values) > 4 else 0.0)


def all_and_idle_jiffies() -> tuple[float, float]:
    """(all, idle + iowait) jiffies of the machine since boot, for benches that only run on Linux."""
    times = cpu_times()
    if times is None:
        raise SystemExit("this bench reads /proc/stat: Linux only")
    return times[0], times[2]


def idle_fraction(before: tuple[float, ...] | None, after: tuple[float, ...] | None) -> float | None:
    """Share of the machine's CPU time left idle between two cpu_times() readings."""
    if before is None or after is None or after[0] <= before[0]:
        return None
    return (after[2] - before[2]) / (after[0] - before[0])


def steal_fraction(before: tuple[float, ...] | None, after: tuple[float, ...] | None) -> float | None:
    """Share of CPU time the hypervisor gave to other guests between two cpu_times() readings: a VM's figures
    taken while this is high say more about the neighbours than about the code."""
    if before is None or after is None or after[0] <= before[0]:
        return None
    return (after[1] - before[1]) / (after[0] - before[0])

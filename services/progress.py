"""`feudalnav submit --wait`'s progress: one bar (episodes finished / total, success so far, ETA), not a line a poll.

On a terminal the bar is redrawn in place (carriage return) and ends with a newline when the job ends. Into a
file or a pipe (a CI log, `make demo | tee`), a line is written only when the job's state changes or another tenth
of its episodes finished, so a job of any size writes at most a dozen lines.
"""

from __future__ import annotations

import math
import shutil
from collections.abc import Mapping
from typing import Any, TextIO

from services.states import JOB_TERMINAL, TASK_TERMINAL

BAR_WIDTH = 24


def overall_success(results: Mapping[str, Any]) -> float | None:
    """Success (%) over the stored episodes of a results JSON (the difficulty cells weighted by their episodes)."""
    cells = [c for c in results.get("table", []) if c.get("difficulty") != "average" and c.get("episodes")]
    n = sum(int(c["episodes"]) for c in cells)
    return sum(float(c["success"]) * int(c["episodes"]) for c in cells) / n if n else None


def eta_text(seconds: float | None) -> str:
    if seconds is None or not math.isfinite(seconds):
        return "ETA -"
    seconds = max(0.0, seconds)
    if seconds < 90:
        return f"ETA {seconds:.0f} s"
    if seconds < 5400:
        return f"ETA {seconds / 60:.0f} min"
    return f"ETA {seconds / 3600:.1f} h"


def progress_text(job: Mapping[str, Any], success: float | None, width: int = BAR_WIDTH) -> str:
    """`job 3 [#####-----]  12/600 (2 failed) · success 25.0 % · ETA 14 min · running`."""
    counts = job.get("counts") or {}
    total = int(job.get("total") or 0)
    finished = sum(int(counts.get(k, 0)) for k in TASK_TERMINAL)
    filled = int(round(width * finished / total)) if total else width
    failed = int(counts.get("failed", 0))
    parts = [f"job {job.get('id')} [{'#' * filled}{'-' * (width - filled)}] {finished:>{len(str(total))}}/{total}"
             + (f" ({failed} failed)" if failed else "")]
    parts.append("success -" if success is None else f"success {success:.1f} %")
    parts.append(eta_text(job.get("eta_s")) if job.get("state") not in JOB_TERMINAL else "")
    parts.append(str(job.get("state")))
    return " · ".join(p for p in parts if p)


class ProgressBar:
    """Shows a job's progress on `stream`; `update` with each polled job, `close` once it ended."""

    def __init__(self, stream: TextIO, tty: bool | None = None) -> None:
        self.stream = stream
        self.tty = stream.isatty() if tty is None else tty
        self._last_text = ""
        self._last_key: tuple[str, int] | None = None
        self._drawn = 0

    def update(self, job: Mapping[str, Any], success: float | None) -> None:
        text = progress_text(job, success)
        if self.tty:
            if text != self._last_text:
                columns = shutil.get_terminal_size((100, 20)).columns
                line = text[: columns - 1]
                self.stream.write("\r" + line + " " * max(0, self._drawn - len(line)))
                self.stream.flush()
                self._drawn = len(line)
        else:
            counts = job.get("counts") or {}
            total = int(job.get("total") or 0)
            finished = sum(int(counts.get(k, 0)) for k in TASK_TERMINAL)
            key = (str(job.get("state")), (10 * finished) // total if total else 10)
            if key != self._last_key:
                self.stream.write(text + "\n")
                self.stream.flush()
                self._last_key = key
        self._last_text = text

    def close(self) -> None:
        if self.tty and self._drawn:
            self.stream.write("\n")
            self.stream.flush()
            self._drawn = 0

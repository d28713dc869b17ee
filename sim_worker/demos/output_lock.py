"""A lock file that keeps one run per output folder, and survives its owner's death (the pid it holds is checked)."""

from __future__ import annotations

import os
from pathlib import Path


class OutputLock:
    """One run per output folder: the lock file (e.g. <out>/.lock) holds the owner's pid; a dead owner's lock is
    taken over. Used as `with OutputLock(path):`; a live owner's lock is a ValueError naming it."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)

    def __enter__(self) -> "OutputLock":
        for _ in range(2):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
            except FileExistsError:
                try:
                    pid = int(self.path.read_text().strip() or "0")
                except (OSError, ValueError):
                    pid = 0
                if pid and _alive(pid):
                    raise ValueError(f"{self.path.parent} is being written by another run (pid {pid}); "
                                     f"wait for it, or delete {self.path} if that process is gone") from None
                self.path.unlink(missing_ok=True)  # stale: its owner died
                continue
            with os.fdopen(fd, "w") as fh:
                fh.write(str(os.getpid()))
            return self
        raise ValueError(f"could not take the lock {self.path}")

    def __exit__(self, *exc: object) -> None:
        self.path.unlink(missing_ok=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True

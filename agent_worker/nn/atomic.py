"""Files of the export cache written whole or not at all: another process may load them at any moment."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path


@contextlib.contextmanager
def written_atomically(path: Path, doing: str, way_around: str) -> Iterator[Path]:
    """A temporary path to write ``path``'s content to, moved into place when the block ends; a failure removes it
    and raises a RuntimeError that says what was being done (``doing``) and which backend runs without the file."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        yield tmp
        os.replace(tmp, path)
    except Exception as err:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise RuntimeError(f"{doing} ({path}) failed: {type(err).__name__}: {err}; {way_around} runs without it") from err

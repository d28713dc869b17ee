"""Where the committed weights are, and the digest of what an agent loads from a checkpoint folder (what an agent
worker announces for its default weights, so that results of different weights are never ranked as one).

Light on purpose: the agent worker computes the digests when it starts, before any network is imported."""

from __future__ import annotations

import hashlib
from functools import lru_cache
from collections.abc import Sequence
from pathlib import Path

WEIGHTS_DIR = Path(__file__).resolve().parents[1] / "weights"  # the weights an agent loads without a checkpoint
BC_WEIGHTS, BC_CONFIG = "bc.pt", "bc.json"
BC_FILES = (BC_WEIGHTS, BC_CONFIG)


def folder_of(checkpoint: str | Path | None) -> Path:
    return Path(checkpoint).expanduser().resolve() if checkpoint else WEIGHTS_DIR


def digest_of(files: Sequence[Path]) -> str | None:
    """sha256 (16 hex) over the names and bytes of `files`; None when one is missing (or there are none).
    Remembered per process while the files keep their size and mtime: the agent worker's announcement and the
    ONNX export cache's key both ask for it at start."""
    if not files or not all(f.is_file() for f in files):
        return None
    return _digest(tuple((str(f), f.stat().st_size, f.stat().st_mtime_ns) for f in files))


@lru_cache(maxsize=32)
def _digest(stamped: tuple[tuple[str, int, int], ...]) -> str:
    h = hashlib.sha256()
    for name, _, _ in stamped:
        f = Path(name)
        h.update(f.name.encode() + b"\0" + f.read_bytes())
    return h.hexdigest()[:16]


def feudalnav_files(checkpoint: str | Path | None = None) -> list[Path]:
    """What FeudalNav loads: the folder's weights and configs, BC's files aside."""
    folder = folder_of(checkpoint)
    return sorted(p for p in folder.glob("*") if p.suffix in (".pt", ".json") and p.name not in BC_FILES)


def bc_files(checkpoint: str | Path | None = None) -> list[Path]:
    folder = folder_of(checkpoint)
    return [folder / name for name in BC_FILES]


def feudalnav_digest(checkpoint: str | None = None) -> str | None:
    return digest_of(feudalnav_files(checkpoint))


def bc_digest(checkpoint: str | None = None) -> str | None:
    return digest_of(bc_files(checkpoint))

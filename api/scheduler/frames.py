"""What a result carries for the episode page beside its metrics: the landmark graph's nodes and the first-person
frames the job asked to keep (its keep_frames option), checked as reported and stored under the job's byte cap.

Frames are stored as the JPEG the sim worker sent (episode_frames, one row per frame). A job stores at most
``frames_max_bytes_per_job`` bytes of them (ApiSettings; DEFAULT_MAX_BYTES when the settings lack it); a frame that
would go past the cap keeps its row (step, waypoint) without its image, so that the page can say it was dropped.
"""

from __future__ import annotations

import base64
import binascii
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from services.db.models import EpisodeFrame
from services.messages import MAX_KEEP_FRAMES

DEFAULT_MAX_BYTES = 16 << 20
MAX_FRAME_BYTES = 256 << 10  # one frame's JPEG: the sim worker sends ~5 kB at 160 px wide
MAX_FRAME_SIDE = 1024
MAX_LANDMARKS = 4096
JPEG_MAGIC = b"\xff\xd8"


@dataclass(frozen=True)
class ReportedFrame:
    step: int
    width: int
    height: int
    waypoint: list[float] | None
    jpeg: bytes


def _int(value: Any, what: str, low: int, high: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or value != int(value) or not low <= value <= high:
        raise ValueError(f"{what}: must be an integer in {low}..{high}, got {value!r}")
    return int(value)


def parse_landmarks(nodes: Sequence[Any] | None, steps: int) -> list[list[float]] | None:
    """[node_id, step, x_m, y_m] rows, checked; None stays None (no landmark graph). ValueError names the row."""
    if nodes is None:
        return None
    if not isinstance(nodes, (list, tuple)) or len(nodes) > MAX_LANDMARKS:
        raise ValueError(f"landmarks: must be a list of at most {MAX_LANDMARKS} [node_id, step, x_m, y_m] rows")
    out = []
    for k, row in enumerate(nodes):
        if not isinstance(row, (list, tuple)) or len(row) != 4:
            raise ValueError(f"landmarks[{k}]: must be [node_id, step, x_m, y_m], got {row!r}")
        node, step = _int(row[0], f"landmarks[{k}].node_id", 0, MAX_LANDMARKS), _int(row[1], f"landmarks[{k}].step", 0, max(steps, 0))
        xy = row[2:]
        if any(isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) for v in xy):
            raise ValueError(f"landmarks[{k}]: x_m and y_m must be finite numbers, got {xy!r}")
        out.append([node, step, float(xy[0]), float(xy[1])])
    return out


def parse_frames(frames: Sequence[Any] | None, steps: int) -> list[ReportedFrame]:
    """The reported frames (ResultReport.frames), checked and decoded; ValueError names the one at fault."""
    if not frames:
        return []
    if not isinstance(frames, (list, tuple)) or len(frames) > MAX_KEEP_FRAMES:
        raise ValueError(f"frames: must be a list of at most {MAX_KEEP_FRAMES} frames")
    out = []
    for k, f in enumerate(frames):
        if not isinstance(f, Mapping) or set(f) != {"step", "w", "h", "jpeg", "waypoint"}:
            raise ValueError(f"frames[{k}]: must be an object with step, w, h, jpeg, waypoint")
        step = _int(f["step"], f"frames[{k}].step", 0, max(steps, 0))
        w, h = _int(f["w"], f"frames[{k}].w", 1, MAX_FRAME_SIDE), _int(f["h"], f"frames[{k}].h", 1, MAX_FRAME_SIDE)
        try:
            jpeg = base64.b64decode(f["jpeg"], validate=True) if isinstance(f["jpeg"], str) else b""
        except (binascii.Error, ValueError):
            jpeg = b""
        if not jpeg.startswith(JPEG_MAGIC) or len(jpeg) > MAX_FRAME_BYTES:
            raise ValueError(f"frames[{k}].jpeg: must be a base64 JPEG of at most {MAX_FRAME_BYTES} bytes")
        wp = f["waypoint"]
        if wp is not None and (not isinstance(wp, (list, tuple)) or len(wp) != 2 or any(
                isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 <= v <= 1.0 for v in wp)):
            raise ValueError(f"frames[{k}].waypoint: must be null or [x, y] within 0..1, got {wp!r}")
        out.append(ReportedFrame(step, w, h, None if wp is None else [float(wp[0]), float(wp[1])], jpeg))
    return out


def job_frame_bytes(s: Session, job_id: int) -> int:
    return int(s.scalar(select(func.coalesce(func.sum(EpisodeFrame.n_bytes), 0)).where(EpisodeFrame.job_id == job_id)) or 0)


def store_frames(s: Session, job_id: int, task_id: int, frames: Sequence[ReportedFrame], max_bytes: int) -> int:
    """Add the episode's frames, their images while the job's total stays within `max_bytes`; returns how many
    were dropped (stored without their image)."""
    used, dropped = job_frame_bytes(s, job_id) if frames else 0, 0
    for i, f in enumerate(sorted(frames, key=lambda f: f.step)):
        keep = used + len(f.jpeg) <= max_bytes
        used += len(f.jpeg) if keep else 0
        dropped += 0 if keep else 1
        s.add(EpisodeFrame(job_id=job_id, task_id=task_id, position=i, step=f.step, width=f.width, height=f.height,
                           waypoint=f.waypoint, jpeg=f.jpeg if keep else None, n_bytes=len(f.jpeg) if keep else 0))
    return dropped

"""What a result carries beside its metrics for the episode page: first-person frames and the landmark graph's nodes.

Frames (the job option ``keep_frames`` = N, 0 = none): `FrameKeeper.after_act` sees every observation the agent
acted on, with the waypoint the agent reported for it (FeudalNav's, after goal matching; None for agents without
one). It keeps a downscaled copy (FRAME_WIDTH pixels wide) of every s-th one, starting with s = 1 and doubling s
(dropping every other kept frame) whenever 2N are held, so memory stays bounded whatever the episode's length;
the last observation is kept too. `report()` picks N of them evenly spaced over the episode, the last one
included, and encodes them as JPEG (JPEG_QUALITY), base64 for the ResultReport (their sizes and cost: docs/service.md).
Agents that ignore images (random, oracle) are not rendered for, and keep no frames.

Landmark nodes: the step replies of an agent worker bring each node of the agent's landmark graph with the step
that made it (RemoteAgent.landmark_steps); `landmark_nodes` places each at the world pose the robot had at that
step (the trajectory's row of that step, from which the step's observation was taken), which is where the
dead-reckoned graph meant it, without the drift.
"""

from __future__ import annotations

import base64
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from services.agents import capabilities
from services.messages import MAX_KEEP_FRAMES
from services.nav_types import Observation

FRAME_WIDTH = 160
JPEG_QUALITY = 80


@dataclass(frozen=True)
class KeptFrame:
    step: int
    rgb: np.ndarray  # downscaled, uint8 HWC
    waypoint: tuple[float, float] | None  # (x, y) in 0..1 of the image


def downscale(rgb: np.ndarray, width: int = FRAME_WIDTH) -> np.ndarray:
    h, w = rgb.shape[:2]
    if w <= width:
        return np.ascontiguousarray(rgb)
    return cv2.resize(rgb, (width, max(1, round(h * width / w))), interpolation=cv2.INTER_AREA)


def jpeg_bytes(rgb: np.ndarray, quality: int = JPEG_QUALITY) -> bytes:
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR),
                           [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError(f"could not JPEG-encode an image of shape {rgb.shape}")
    return buf.tobytes()


def _waypoint(agent: Any) -> tuple[float, float] | None:
    wp = agent.last_waypoint if capabilities(agent).waypoint else None
    if wp is None:
        return None
    try:
        x, y = float(wp[0]), float(wp[1])
    except (TypeError, ValueError, IndexError):
        return None
    return (min(max(x, 0.0), 1.0), min(max(y, 0.0), 1.0)) if np.isfinite(x) and np.isfinite(y) else None


class FrameKeeper:
    """`after_act` for sim_worker.evaluation.loop.run_episode: keeps up to `keep` frames of the episode, evenly spaced."""

    def __init__(self, keep: int, agent: Any, width: int = FRAME_WIDTH) -> None:
        if not 1 <= keep <= MAX_KEEP_FRAMES:
            raise ValueError(f"keep_frames must be in 1..{MAX_KEEP_FRAMES}, got {keep}")
        self.keep, self.agent, self.width = keep, agent, width
        self.stride = 1
        self.frames: list[KeptFrame] = []  # the frames of the steps that are multiples of `stride`
        self.latest: KeptFrame | None = None

    def after_act(self, step: int, observation: Observation | None) -> None:
        if observation is None:
            return
        frame = KeptFrame(step, downscale(observation.rgb, self.width), _waypoint(self.agent))
        self.latest = frame
        if step % self.stride == 0:
            self.frames.append(frame)
            if len(self.frames) >= 2 * self.keep:
                self.stride *= 2
                self.frames = [f for f in self.frames if f.step % self.stride == 0]

    def chosen(self) -> list[KeptFrame]:
        """`keep` of the frames held (all of them when fewer), evenly spaced, the first and the last included."""
        held = list(self.frames)
        if self.latest is not None and (not held or held[-1].step != self.latest.step):
            held.append(self.latest)
        if len(held) <= self.keep:
            return held
        if self.keep == 1:
            return [held[-1]]
        picks = sorted({round(i * (len(held) - 1) / (self.keep - 1)) for i in range(self.keep)})
        return [held[i] for i in picks]

    def report(self) -> list[dict[str, Any]]:
        """The frames as ResultReport.frames entries."""
        out = []
        for f in self.chosen():
            h, w = f.rgb.shape[:2]
            out.append({"step": f.step, "w": int(w), "h": int(h),
                        "jpeg": base64.b64encode(jpeg_bytes(f.rgb)).decode("ascii"),
                        "waypoint": None if f.waypoint is None else [round(f.waypoint[0], 4), round(f.waypoint[1], 4)]})
        return out


def landmark_nodes(agent: Any, trajectory: Sequence[Sequence[float]]) -> list[list[float]] | None:
    """[node_id, step, x_m, y_m] per landmark node, at the world pose of the step that made it; None: the agent has
    no landmark graph (or made no node). `trajectory`: the run's rows [x, y, yaw, action, collided], row k the pose of step k."""
    if not capabilities(agent).landmarks:
        return None
    made = {int(node): int(step) for node, step in agent.landmark_steps().items()}
    if not made or not trajectory:
        return None
    out = []
    for node_id, step in sorted(made.items()):
        row = trajectory[min(max(int(step), 0), len(trajectory) - 1)]
        out.append([int(node_id), int(step), round(float(row[0]), 3), round(float(row[1]), 3)])
    return out

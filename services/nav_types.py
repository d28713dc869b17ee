"""Types that cross the sim/agent boundary: actions, observations, poses.

Both rooms build on these; neither ever imports the other.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum

import numpy as np

FORWARD_STEP_M = 0.25
TURN_STEP_DEG = 15.0
MAX_EPISODE_STEPS = 500
SUCCESS_DISTANCE_M = 1.0
DEPTH_MAX_M = 10.0
# the camera (NRNS / habitat defaults): its height above the floor and horizontal field of view
CAMERA_HEIGHT_M = 1.25
HFOV_DEG = 120.0


def tan_half_fov(hfov_deg: float = HFOV_DEG) -> float:
    """tan of half a pinhole camera's horizontal field of view: its image's half-width per metre of depth."""
    return math.tan(math.radians(hfov_deg) / 2.0)


def focal_px(width: float, hfov_deg: float = HFOV_DEG) -> float:
    """The focal length in pixels of a pinhole camera ``width`` pixels wide (square pixels: also the vertical one)."""
    return (width / 2.0) / tan_half_fov(hfov_deg)


class Action(IntEnum):
    """The NRNS action space; values are stable on the wire and in stored results."""

    STOP = 0
    MOVE_FORWARD = 1
    TURN_LEFT = 2
    TURN_RIGHT = 3

    @classmethod
    def parse(cls, value: "str | int | Action") -> "Action":
        if isinstance(value, Action):
            return value
        if isinstance(value, str):
            try:
                return cls[value.upper()]
            except KeyError:
                raise ValueError(
                    f"unknown action {value!r}: expected one of {[a.name.lower() for a in cls]}"
                ) from None
        try:
            return cls(int(value))
        except ValueError:
            raise ValueError(f"unknown action code {value!r}: expected 0..{len(cls) - 1}") from None


@dataclass(frozen=True)
class Pose:
    """Agent pose on the floor plane: x, y in metres (world frame), yaw in radians (0 = +x, CCW)."""

    x: float
    y: float
    yaw: float

    def heading(self) -> tuple[float, float]:
        return math.cos(self.yaw), math.sin(self.yaw)

    def distance_to(self, other: "Pose | tuple[float, float]") -> float:
        ox, oy = (other.x, other.y) if isinstance(other, Pose) else other
        return math.hypot(self.x - ox, self.y - oy)


@dataclass
class Observation:
    """One RGB-D frame: rgb uint8 (H, W, 3), depth float32 metres (H, W), clipped to DEPTH_MAX_M."""

    rgb: np.ndarray
    depth: np.ndarray

    def __post_init__(self) -> None:
        if self.rgb.ndim != 3 or self.rgb.shape[2] != 3 or self.rgb.dtype != np.uint8:
            raise ValueError(f"rgb must be uint8 (H, W, 3), got {self.rgb.dtype} {self.rgb.shape}")
        if self.depth.shape != self.rgb.shape[:2] or self.depth.dtype != np.float32:
            raise ValueError(
                f"depth must be float32 (H, W) matching rgb {self.rgb.shape[:2]}, "
                f"got {self.depth.dtype} {self.depth.shape}"
            )

    @property
    def height(self) -> int:
        return int(self.rgb.shape[0])

    @property
    def width(self) -> int:
        return int(self.rgb.shape[1])

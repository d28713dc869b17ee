"""Pinhole model of the agent's camera: world points <-> pixels, matching sim_worker.world.render exactly.

The renderer looks horizontally (pitch 0) from CAMERA_HEIGHT_M along the pose's yaw with a horizontal FOV of
HFOV_DEG and square pixels (its vertical FOV is derived from the aspect). Pixel coordinates are continuous:
x to the right and y down from the image's top-left corner, so the image spans [0, W] x [0, H], pixel (row i,
column j) covers [j, j+1) x [i, i+1), and the optical axis meets the image at (W/2, H/2). Depth is planar: the
distance along the optical axis (what the renderer's depth image holds), not the length of the ray.

Camera frame: X right, Y down, Z forward (OpenCV's). World frame: x, y on the floor, z up, yaw CCW from +x.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from services.nav_types import Pose
from services.nav_types import CAMERA_HEIGHT_M, HFOV_DEG, focal_px

# Points closer than this along the optical axis count as behind the camera (the renderer's near plane is 0.05).
_MIN_DEPTH_M = 1e-3


@dataclass(frozen=True)
class Projection:
    """Pixels (N,) u (x, right) and v (y, down), planar depth (N,) metres, and whether each point is in front."""

    u: np.ndarray
    v: np.ndarray
    depth: np.ndarray
    in_front: np.ndarray

    def in_image(self, width: int, height: int, margin: float = 0.0) -> np.ndarray:
        """In front of the camera and inside the image, at least `margin` pixels from each border."""
        return (
            self.in_front
            & (self.u >= margin) & (self.u <= width - margin)
            & (self.v >= margin) & (self.v <= height - margin)
        )


@dataclass(frozen=True)
class PinholeCamera:
    """The agent camera at one resolution; defaults are the renderer's height and horizontal FOV."""

    width: int
    height: int
    hfov_deg: float = HFOV_DEG
    height_m: float = CAMERA_HEIGHT_M

    def __post_init__(self) -> None:
        if self.width < 2 or self.height < 2:
            raise ValueError(f"camera resolution must be at least 2x2, got {self.width}x{self.height}")
        if not (0.0 < self.hfov_deg < 180.0):
            raise ValueError(f"hfov_deg must be in (0, 180), got {self.hfov_deg}")

    @property
    def fx(self) -> float:
        """Focal length in pixels (square pixels, so also fy)."""
        return focal_px(self.width, self.hfov_deg)

    @property
    def fy(self) -> float:
        return self.fx

    @property
    def cx(self) -> float:
        return self.width / 2.0

    @property
    def cy(self) -> float:
        return self.height / 2.0

    @property
    def vfov_deg(self) -> float:
        return math.degrees(2.0 * math.atan(self.cy / self.fy))

    def intrinsics(self) -> dict[str, float]:
        """The parameters as a JSON-friendly dict (what demonstrations record next to their images)."""
        return {
            "width": self.width, "height": self.height, "hfov_deg": self.hfov_deg,
            "vfov_deg": round(self.vfov_deg, 6), "height_m": self.height_m, "pitch_deg": 0.0,
            "fx": round(self.fx, 6), "fy": round(self.fy, 6), "cx": self.cx, "cy": self.cy,
        }

    # --- world -> camera -> pixels -------------------------------------------------------------------------
    def world_to_camera(self, pose: Pose, points: np.ndarray) -> np.ndarray:
        """(N, 3) world points [x, y, z] -> (N, 3) camera coordinates [X right, Y down, Z forward]."""
        p = np.asarray(points, dtype=float).reshape(-1, 3)
        c, s = math.cos(pose.yaw), math.sin(pose.yaw)
        dx, dy, dz = p[:, 0] - pose.x, p[:, 1] - pose.y, p[:, 2] - self.height_m
        forward = dx * c + dy * s
        right = dx * s - dy * c  # the right-hand side of heading (c, s) is (s, -c)
        return np.stack([right, -dz, forward], axis=1)

    def project(self, pose: Pose, points: np.ndarray) -> Projection:
        """Pixels of (N, 3) world points seen from `pose`; points behind the camera get NaN pixels."""
        cam = self.world_to_camera(pose, points)
        z = cam[:, 2]
        front = z > _MIN_DEPTH_M
        safe = np.where(front, z, np.nan)
        u = self.cx + self.fx * cam[:, 0] / safe
        v = self.cy + self.fy * cam[:, 1] / safe
        return Projection(u=u, v=v, depth=z, in_front=front)

    def project_point(self, pose: Pose, xyz: tuple[float, float, float]) -> tuple[float, float, float] | None:
        """(u, v, depth) of one world point, or None when it is behind the camera."""
        pr = self.project(pose, np.asarray([xyz], dtype=float))
        if not bool(pr.in_front[0]):
            return None
        return float(pr.u[0]), float(pr.v[0]), float(pr.depth[0])

    # --- pixels -> world -----------------------------------------------------------------------------------
    def backproject(self, pose: Pose, u: float, v: float, depth: float) -> tuple[float, float, float]:
        """World point seen at pixel (u, v) with planar depth `depth` metres."""
        X = (u - self.cx) / self.fx * depth
        Y = (v - self.cy) / self.fy * depth
        c, s = math.cos(pose.yaw), math.sin(pose.yaw)
        # invert world_to_camera: forward = depth along (c, s), right = X along (s, -c), up = -Y
        return pose.x + depth * c + X * s, pose.y + depth * s - X * c, self.height_m - Y

    def floor_point(self, pose: Pose, u: float, v: float, floor_z: float = 0.0) -> tuple[float, float] | None:
        """World (x, y) where the ray through pixel (u, v) meets the floor; None at or above the horizon."""
        drop = self.height_m - floor_z
        ray_down = (v - self.cy) / self.fy  # metres down per metre forward
        if ray_down <= 0 or drop <= 0:
            return None
        x, y, _ = self.backproject(pose, u, v, drop / ray_down)
        return x, y

    def pixel_bearing(self, u: float) -> float:
        """Horizontal angle (radians, CCW positive like yaw, i.e. left of the optical axis) of pixel column u."""
        return math.atan2(self.cx - u, self.fx)

    def bearing_to_u(self, bearing: float) -> float:
        """Pixel column of a horizontal angle (radians, positive = left); only meaningful within the FOV."""
        return self.cx - self.fx * math.tan(bearing)

    def horizon_v(self) -> float:
        """Image row of the horizon (points at camera height, any distance): the image centre, pitch 0."""
        return self.cy

    def distance_for_row(self, v: float, point_height_m: float = 0.0) -> float:
        """Planar distance at which a point `point_height_m` above the floor projects to row v (inf at/above)."""
        below = (v - self.cy) / self.fy
        drop = self.height_m - point_height_m
        if below <= 0 or drop <= 0:
            return math.inf
        return drop / below

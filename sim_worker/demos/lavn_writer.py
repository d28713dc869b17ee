"""Writes one demonstration in the LAVN layout (REFERENCE.md section 3), plus our own extras.

    <root>/Virtual/Sim/traj_<house>_<k>/
        worker_graph.json
        rgb_XXXXX.jpg        RGB, JPEG quality 95
        depth_XXXXX.png      depth, 16-bit PNG in millimetres (lossless; the node's depth_path)
        depth_v2_XXXXX.jpg   depth as LAVN's depth/10*255 uint8, JPEG (lossy; for tools that expect it)

XXXXX is the node index, zero-padded to 5 digits. Paths in the JSON are file names relative to the folder.
docs/demonstrations.md describes every key and convention.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from services.episodes import pose_to_habitat
from services.nav_types import DEPTH_MAX_M, Action, Pose

GRAPH_FILE = "worker_graph.json"
JPEG_QUALITY = 95
ACTION_STRINGS = {  # habitat's action names, as the LAVN tools record them
    Action.MOVE_FORWARD: "move_forward",
    Action.TURN_LEFT: "turn_left",
    Action.TURN_RIGHT: "turn_right",
    Action.STOP: "stop",
}


def rgb_name(i: int) -> str:
    return f"rgb_{i:05d}.jpg"


def depth_name(i: int) -> str:
    return f"depth_{i:05d}.png"


def depth_v2_name(i: int) -> str:
    return f"depth_v2_{i:05d}.jpg"


def depth_to_mm(depth: np.ndarray) -> np.ndarray:
    """float metres (H, W) -> uint16 millimetres, rounded; 0..DEPTH_MAX_M fits (10000 mm)."""
    d = np.clip(np.nan_to_num(np.asarray(depth, dtype=np.float64), nan=0.0, posinf=DEPTH_MAX_M), 0.0, DEPTH_MAX_M)
    return np.round(d * 1000.0).astype(np.uint16)


def mm_to_depth(mm: np.ndarray) -> np.ndarray:
    """uint16 millimetres -> float32 metres, exactly as a reader of depth_XXXXX.png decodes them."""
    return np.asarray(mm).astype(np.float32) / np.float32(1000.0)


def depth_to_v2(depth: np.ndarray) -> np.ndarray:
    """LAVN's depth_v2 encoding: depth / 10 * 255 as uint8 (truncated, like numpy's astype)."""
    d = np.clip(np.asarray(depth, dtype=np.float64), 0.0, DEPTH_MAX_M)
    return (d / DEPTH_MAX_M * 255.0).astype(np.uint8)


def habitat_heading(yaw: float) -> float:
    """Our yaw (CCW from +x, z up) -> the angle of habitat's rotation about +y (0 = looking along -z),
    wrapped to [-pi, pi): the angle of the quaternion services.episodes.pose_to_habitat returns."""
    a = yaw - math.pi / 2
    return (a + math.pi) % (2 * math.pi) - math.pi


def _r(v: float, nd: int = 6) -> float:
    out = round(float(v), nd)
    return 0.0 if out == 0 else out  # no "-0.0" in the files


def _encode(ext: str, image: np.ndarray, params: list[int]) -> bytes:
    ok, buf = cv2.imencode(ext, image, params)
    if not ok:
        raise RuntimeError(f"OpenCV could not encode a {image.dtype} {image.shape} image as {ext}")
    return buf.tobytes()


@dataclass
class NodeRecord:
    """What one node holds besides its images; see docs/demonstrations.md."""

    pose: Pose
    click: tuple[int, int]
    reason: str
    action: Action
    det_action: Action | None
    target: tuple[float, float]
    aim_point: tuple[float, float, float] | None
    collided: bool = False
    extras: dict[str, Any] = field(default_factory=dict)


class LavnTrajectoryWriter:
    """Writes images as nodes arrive and worker_graph.json at `finish`; the folder should be a temporary one."""

    def __init__(self, folder: Path, width: int, height: int) -> None:
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.width, self.height = width, height
        self.nodes: list[dict[str, Any]] = []
        self.actions: list[str] = []
        self.poses: list[Pose] = []

    def add(self, rgb: np.ndarray, depth_mm: np.ndarray, rec: NodeRecord) -> int:
        """Write node i's images and remember its record; returns i."""
        i = len(self.nodes)
        if rgb.shape[:2] != (self.height, self.width) or depth_mm.shape != (self.height, self.width):
            raise ValueError(f"node {i}: images must be {self.width}x{self.height}, got rgb {rgb.shape}, depth {depth_mm.shape}")
        if depth_mm.dtype != np.uint16:
            raise ValueError(f"node {i}: depth must be uint16 millimetres, got {depth_mm.dtype}")
        x, y = rec.click
        if not (0 <= x < self.width and 0 <= y < self.height):
            raise ValueError(f"node {i}: click point {rec.click} lies outside the {self.width}x{self.height} image")
        (self.folder / rgb_name(i)).write_bytes(
            _encode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY]))
        (self.folder / depth_name(i)).write_bytes(_encode(".png", depth_mm, [cv2.IMWRITE_PNG_COMPRESSION, 3]))
        v2 = depth_to_v2(mm_to_depth(depth_mm))
        (self.folder / depth_v2_name(i)).write_bytes(_encode(".jpg", v2, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY]))
        position, rotation = pose_to_habitat(rec.pose)
        node: dict[str, Any] = {
            "img_path": rgb_name(i),
            "depth_path": depth_name(i),
            "depth_v2_path": depth_v2_name(i),
            "location": [_r(v) for v in position],
            "orientation": _r(habitat_heading(rec.pose.yaw)),
            "rotation": [_r(v) for v in rotation],
            "click_point": [int(x), int(y)],
            "reason": rec.reason,
            "action": ACTION_STRINGS[rec.action],
            "det_action": None if rec.det_action is None else ACTION_STRINGS[rec.det_action],
            "pose": [_r(rec.pose.x), _r(rec.pose.y), _r(rec.pose.yaw)],
            "target": [_r(rec.target[0]), _r(rec.target[1])],
            "aim_point": None if rec.aim_point is None else [_r(v) for v in rec.aim_point],
            "collided": bool(rec.collided),
        }
        node.update(rec.extras)
        self.nodes.append(node)
        self.actions.append(ACTION_STRINGS[rec.action])
        self.poses.append(rec.pose)
        return i

    def set_collided(self, i: int, collided: bool) -> None:
        self.nodes[i]["collided"] = bool(collided)

    def finish(self, env_name: str, final_pose: Pose, landmarks: list[tuple[tuple[int, int], int]],
               extras: dict[str, Any]) -> Path:
        """Write worker_graph.json (deterministic bytes: fixed key order, rounded floats); returns its path."""
        if not self.nodes:
            raise ValueError(f"{self.folder}: a trajectory needs at least one node")
        graph: dict[str, Any] = {f"node{i}": n for i, n in enumerate(self.nodes)}
        start, _ = pose_to_habitat(self.poses[0])
        goal, _ = pose_to_habitat(final_pose)
        graph.update(
            edges=[[i, i + 1] for i in range(len(self.nodes) - 1)],
            start_location=[_r(v) for v in start],
            goal_location=[_r(v) for v in goal],
            landmarks=[[[int(px[0]), int(px[1])], int(k)] for px, k in landmarks],
            actions=list(self.actions),
            env_name=env_name,
            sim=extras,
        )
        path = self.folder / GRAPH_FILE
        tmp = path.with_name(GRAPH_FILE + ".tmp")
        tmp.write_text(json.dumps(graph, indent=1, allow_nan=False) + "\n")
        tmp.replace(path)
        return path

"""Synthetic demonstrations in the LAVN layout, for tests and for smoke-testing training without the simulator.

Each environment is a large random texture (gradient plus shapes); the view is the patch of it a little ahead
of the agent along its heading. Consecutive views are shifted copies of each other, so keypoints match between
them and matches fall off with distance and with heading change, as in real walk-throughs.
Depth is a smooth per-environment field, so the worker has something to read. Not a stand-in for real data.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from services.nav_types import DEPTH_MAX_M, FORWARD_STEP_M, TURN_STEP_DEG, Action

PX_PER_M = 40.0  # texture pixels per metre


@dataclass(frozen=True)
class SyntheticSpec:
    n_envs: int = 3
    trajs_per_env: int = 2
    frames_per_traj: int = 40
    width: int = 160
    height: int = 120
    world_m: float = 20.0  # side of the square world
    seed: int = 0
    lossless_depth: bool = True  # depth_XXXXX.png in mm; else depth_v2_<i>.jpg


def _texture(rng: np.random.Generator, side: int) -> np.ndarray:
    yy, xx = np.mgrid[0:side, 0:side].astype(np.float32) / side
    base = np.stack([120 + 80 * xx, 120 + 80 * yy, 160 - 60 * (xx + yy) / 2], axis=-1)
    img = np.ascontiguousarray(base.astype(np.uint8))
    for _ in range(int(side * side / 900)):
        c = tuple(int(v) for v in rng.integers(0, 256, 3))
        x, y = (int(v) for v in rng.integers(0, side, 2))
        kind = rng.integers(3)
        if kind == 0:
            cv2.circle(img, (x, y), int(rng.integers(3, 14)), c, -1)
        elif kind == 1:
            w, h = (int(v) for v in rng.integers(4, 24, 2))
            cv2.rectangle(img, (x, y), (x + w, y + h), c, -1)
        else:
            x2, y2 = (int(v) for v in rng.integers(-25, 25, 2))
            cv2.line(img, (x, y), (x + x2, y + y2), c, int(rng.integers(1, 4)))
    return img


def _depth_field(rng: np.random.Generator, side: int) -> np.ndarray:
    small = rng.uniform(0.4, 6.0, size=(8, 8)).astype(np.float32)
    return cv2.resize(small, (side, side), interpolation=cv2.INTER_CUBIC).clip(0.2, DEPTH_MAX_M)


LOOK_AHEAD_M = 2.0  # the view shows the floor this far ahead of the agent


def _view(img: np.ndarray, x_m: float, y_m: float, yaw: float, w: int, h: int, interp: int) -> np.ndarray:
    """The patch of the world centred LOOK_AHEAD_M ahead of the agent (no image rotation).

    Like a forward-facing camera, what is seen depends on the heading as much as on the position: a 15 deg turn
    slides the view by about a quarter of its width, a 90 deg turn shows a different place.
    """
    cx = (x_m + LOOK_AHEAD_M * math.cos(yaw)) * PX_PER_M
    cy = (y_m + LOOK_AHEAD_M * math.sin(yaw)) * PX_PER_M
    m = np.float32([[1, 0, w / 2 - cx], [0, 1, h / 2 - cy]])
    return cv2.warpAffine(img, m, (w, h), flags=interp, borderMode=cv2.BORDER_REFLECT)


def _click_for(action: Action, rng: np.random.Generator, w: int, h: int) -> tuple[float, float]:
    # consistent with the Det rule: turns click off-centre, forward clicks near the centre, above 0.6 H
    if action == Action.TURN_LEFT:
        x = rng.uniform(0.0, 0.35) * w
    elif action == Action.TURN_RIGHT:
        x = rng.uniform(0.65, 1.0) * w
    else:
        x = rng.uniform(0.42, 0.58) * w
    y = rng.uniform(0.2, 0.55) * h
    return float(x), float(y)


def write_synthetic_lavn(root: Path, spec: SyntheticSpec = SyntheticSpec()) -> list[Path]:
    """Write ``root/traj_<env>_<k>/`` folders; returns them. Deterministic from spec.seed."""
    root = Path(root)
    rng = np.random.default_rng(spec.seed)
    side = int(spec.world_m * PX_PER_M)
    out: list[Path] = []
    margin = 2.5
    for e in range(spec.n_envs):
        env = f"Synth{e:02d}"
        tex = _texture(rng, side)
        depth_f = _depth_field(rng, side)
        for k in range(spec.trajs_per_env):
            folder = root / f"traj_{env}_{k}"
            folder.mkdir(parents=True, exist_ok=True)
            x, y = (float(v) for v in rng.uniform(margin, spec.world_m - margin, 2))
            yaw = float(rng.uniform(0, 2 * math.pi))
            graph: dict[str, object] = {}
            actions: list[str] = []
            start = [x, 0.0, y]
            for i in range(spec.frames_per_traj):
                rgb = _view(tex, x, y, yaw, spec.width, spec.height, cv2.INTER_LINEAR)
                depth = _view(depth_f, x, y, yaw, spec.width, spec.height, cv2.INTER_LINEAR)
                # rows nearer the bottom are nearer the camera, as on a real floor
                ramp = np.linspace(1.0, 0.35, spec.height, dtype=np.float32)[:, None]
                depth = (depth * ramp).clip(0.1, DEPTH_MAX_M)
                cv2.imwrite(str(folder / f"rgb_{i:05d}.jpg"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                            [cv2.IMWRITE_JPEG_QUALITY, 92])
                if spec.lossless_depth:
                    dname = f"depth_{i:05d}.png"
                    cv2.imwrite(str(folder / dname), (depth * 1000).astype(np.uint16))
                else:
                    dname = f"depth_v2_{i}.jpg"
                    cv2.imwrite(str(folder / dname), (depth / DEPTH_MAX_M * 255).astype(np.uint8))
                # wander: mostly forward, turns in runs, turn back from the world edge
                near_edge = not (margin < x < spec.world_m - margin and margin < y < spec.world_m - margin)
                r = rng.random()
                if near_edge:
                    action = Action.TURN_LEFT
                elif r < 0.65:
                    action = Action.MOVE_FORWARD
                elif r < 0.83:
                    action = Action.TURN_LEFT
                else:
                    action = Action.TURN_RIGHT
                click = _click_for(action, rng, spec.width, spec.height)
                graph[f"node{i}"] = {
                    "img_path": f"rgb_{i:05d}.jpg",
                    "depth_path": dname,
                    "location": [x, 0.0, y],
                    "orientation": yaw,
                    "click_point": list(click),
                    "reason": "synthetic",
                }
                actions.append(action.name.lower() if i % 2 else str(int(action)))
                if action == Action.MOVE_FORWARD:
                    x += FORWARD_STEP_M * math.cos(yaw)
                    y += FORWARD_STEP_M * math.sin(yaw)
                elif action == Action.TURN_LEFT:
                    yaw += math.radians(TURN_STEP_DEG)
                else:
                    yaw -= math.radians(TURN_STEP_DEG)
            # LAVN stores ints or strings; keep both forms to exercise the reader
            graph["actions"] = [int(a) if a.isdigit() else a for a in actions]
            graph["edges"] = [[i, i + 1] for i in range(spec.frames_per_traj - 1)]
            graph["start_location"] = start
            graph["goal_location"] = [x, 0.0, y]
            graph["landmarks"] = [[[spec.width / 2, spec.height / 2], 0]]
            graph["env_name"] = env
            (folder / "worker_graph.json").write_text(json.dumps(graph))
            out.append(folder)
    return out

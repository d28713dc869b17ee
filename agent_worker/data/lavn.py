"""Reader of the LAVN demonstration layout (REFERENCE.md section 3) and a torch Dataset over its frames.

Layout: ``<root>/**/traj_<SCENE>/worker_graph.json`` next to ``rgb_XXXXX.jpg`` and one of the depth encodings:
``depth_XXXXX.png`` (16-bit millimetres, lossless), ``depth_v2_<i>.jpg`` or ``depth_XXXXX.jpg`` (depth/10*255 as
uint8). Each ``nodeN`` holds img_path, depth_path, location [x, y, z], orientation, click_point [x, y] (pixels),
reason; the top level holds edges, start_location, goal_location, landmarks, actions (one per node), env_name.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from agent_worker.nn.inputs import resize_depth, resize_rgb, rgbd_tensor_array
from services.nav_types import DEPTH_MAX_M, Action

GRAPH_FILE = "worker_graph.json"
GEODESICS_FILE = "geodesics.npz"  # optional, written by the sim side (sim_worker/demos/geodesics.py)
_NODE_KEY = re.compile(r"^node(\d+)$")


class LavnFormatError(ValueError):
    """A LAVN file is malformed; the message names the file and the field."""


@dataclass(frozen=True)
class Frame:
    """One executed action of a demonstration; images are loaded on demand."""

    index: int
    rgb_path: Path
    depth_path: Path | None
    location: tuple[float, float, float]
    yaw: float  # radians
    click_point: tuple[float, float] | None  # pixels in the original image, x right, y down
    action: Action
    reason: str

    def load_rgb(self) -> np.ndarray:
        """uint8 (H, W, 3) RGB."""
        return load_rgb(self.rgb_path)

    def load_depth(self) -> np.ndarray:
        """float32 (H, W) metres."""
        if self.depth_path is None:
            raise LavnFormatError(f"frame {self.index} ({self.rgb_path.parent / GRAPH_FILE}): no depth image")
        return load_depth(self.depth_path)


@dataclass(frozen=True)
class Trajectory:
    path: Path  # the traj_<SCENE> folder
    env_name: str
    frames: list[Frame]
    start_location: tuple[float, float, float] | None
    goal_location: tuple[float, float, float] | None
    landmarks: list[dict[str, Any]] = field(default_factory=list)
    # true geodesic distances between kept views, when the sim side wrote GEODESICS_FILE: node index -> row
    geodesic_index: dict[int, int] | None = None
    geodesic_m: np.ndarray | None = None

    def geodesic(self, i: int, j: int) -> float | None:
        """Geodesic distance (m) between nodes i and j, or None when this trajectory has none for them."""
        if self.geodesic_index is None or self.geodesic_m is None:
            return None
        a, b = self.geodesic_index.get(i), self.geodesic_index.get(j)
        return None if a is None or b is None else float(self.geodesic_m[a, b])

    @property
    def name(self) -> str:
        return self.path.name

    def locations(self) -> np.ndarray:
        return np.asarray([f.location for f in self.frames], dtype=np.float64)


def load_rgb(path: Path) -> np.ndarray:
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise LavnFormatError(f"{path}: cannot read the RGB image")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def load_depth(path: Path) -> np.ndarray:
    """Metres from either encoding: 16-bit PNG in millimetres, or an 8-bit image of depth/10*255."""
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise LavnFormatError(f"{path}: cannot read the depth image")
    if raw.ndim == 3:
        raw = raw[..., 0]
    if raw.dtype == np.uint16:
        depth = raw.astype(np.float32) / 1000.0
    elif raw.dtype == np.uint8:
        depth = raw.astype(np.float32) * (DEPTH_MAX_M / 255.0)
    else:
        raise LavnFormatError(f"{path}: unsupported depth dtype {raw.dtype} (expected uint8 or uint16)")
    return np.clip(depth, 0.0, DEPTH_MAX_M).astype(np.float32)


def _err(graph: Path, where: str, msg: str) -> LavnFormatError:
    return LavnFormatError(f"{graph}: {where}: {msg}")


def _vec(graph: Path, where: str, value: Any, n: int) -> tuple[float, ...]:
    if not isinstance(value, (list, tuple)) or len(value) != n:
        raise _err(graph, where, f"expected a list of {n} numbers, got {value!r}")
    try:
        out = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        raise _err(graph, where, f"expected numbers, got {value!r}") from None
    if not all(math.isfinite(v) for v in out):
        raise _err(graph, where, f"non-finite value in {value!r}")
    return out


def _yaw(graph: Path, where: str, value: Any) -> float:
    """Radians; a quaternion [x, y, z, w] (habitat, y up) is reduced to its rotation about the vertical."""
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return float(value)
    if isinstance(value, (list, tuple)) and len(value) == 1:
        return _yaw(graph, where, value[0])
    if isinstance(value, (list, tuple)) and len(value) == 4:
        x, y, z, w = _vec(graph, where, value, 4)
        return math.atan2(2.0 * (w * y + x * z), 1.0 - 2.0 * (y * y + x * x))
    raise _err(graph, where, f"expected radians or a quaternion [x, y, z, w], got {value!r}")


def _resolve(folder: Path, graph: Path, where: str, value: Any) -> Path:
    if not isinstance(value, str) or not value:
        raise _err(graph, where, f"expected a file name, got {value!r}")
    candidate = folder / Path(value).name  # recorded paths are often absolute on the author's machine
    if not candidate.is_file():
        raise _err(graph, where, f"file {candidate} does not exist")
    return candidate


def _depth_for(folder: Path, graph: Path, node: dict[str, Any], key: str, i: int) -> Path | None:
    """Prefer lossless depth (16-bit PNG) over the lossy encodings, whatever the node names."""
    stem_idx = None
    img = node.get("img_path")
    if isinstance(img, str):
        m = re.search(r"(\d+)", Path(img).stem)
        stem_idx = m.group(1) if m else None
    candidates: list[Path] = []
    if stem_idx is not None:
        candidates.append(folder / f"depth_{stem_idx}.png")
    dp = node.get("depth_path")
    if isinstance(dp, str) and dp:
        candidates.append(folder / Path(dp).name)
    v2 = node.get("depth_v2_path")
    if isinstance(v2, str) and v2:
        candidates.append(folder / Path(v2).name)
    candidates.append(folder / f"depth_v2_{i}.jpg")
    if stem_idx is not None:
        candidates.append(folder / f"depth_{stem_idx}.jpg")
    for c in candidates:
        if c.is_file():
            return c
    if dp is not None:
        raise _err(graph, f"{key}.depth_path", f"none of {[str(c) for c in candidates]} exists")
    return None


def read_trajectory(folder: Path) -> Trajectory:
    """Parse and validate one ``traj_<SCENE>`` folder."""
    folder = Path(folder)
    graph = folder / GRAPH_FILE
    if not graph.is_file():
        raise LavnFormatError(f"{graph}: missing")
    try:
        data = json.loads(graph.read_text())
    except json.JSONDecodeError as err:
        raise LavnFormatError(f"{graph}: invalid JSON: {err}") from None
    if not isinstance(data, dict):
        raise _err(graph, "top level", "expected an object")
    nodes = sorted(((int(m.group(1)), k) for k in data if (m := _NODE_KEY.match(k))), key=lambda t: t[0])
    if not nodes:
        raise _err(graph, "nodeN", "no node entries")
    actions = data.get("actions")
    if not isinstance(actions, list):
        raise _err(graph, "actions", f"expected a list, got {type(actions).__name__}")
    if len(actions) < len(nodes):
        raise _err(graph, "actions", f"{len(actions)} actions for {len(nodes)} nodes (one per node expected)")
    env = data.get("env_name")
    if not isinstance(env, str) or not env:
        env = folder.name.removeprefix("traj_")
        env = re.sub(r"_\d+$", "", env) or folder.name
    frames: list[Frame] = []
    for i, (n, key) in enumerate(nodes):
        node = data[key]
        if not isinstance(node, dict):
            raise _err(graph, key, "expected an object")
        for required in ("img_path", "location"):
            if required not in node:
                raise _err(graph, f"{key}.{required}", "missing")
        rgb = _resolve(folder, graph, f"{key}.img_path", node["img_path"])
        depth = _depth_for(folder, graph, node, key, n)
        loc = _vec(graph, f"{key}.location", node["location"], 3)
        yaw = _yaw(graph, f"{key}.orientation", node.get("orientation", 0.0))
        click_raw = node.get("click_point")
        click = None if click_raw is None else _vec(graph, f"{key}.click_point", click_raw, 2)
        try:
            action = Action.parse(actions[i])
        except ValueError as err:
            raise _err(graph, f"actions[{i}]", str(err)) from None
        frames.append(
            Frame(i, rgb, depth, (loc[0], loc[1], loc[2]), yaw,
                  None if click is None else (click[0], click[1]), action, str(node.get("reason", "")))
        )

    def _opt_loc(name: str) -> tuple[float, float, float] | None:
        v = data.get(name)
        if v is None:
            return None
        t = _vec(graph, name, v, 3)
        return (t[0], t[1], t[2])

    landmarks_raw = data.get("landmarks", []) or []
    if not isinstance(landmarks_raw, list):
        raise _err(graph, "landmarks", "expected a list of [[x, y], node_idx]")
    landmarks = []
    for j, lm in enumerate(landmarks_raw):
        if not (isinstance(lm, (list, tuple)) and len(lm) == 2):
            raise _err(graph, f"landmarks[{j}]", f"expected [[x, y], node_idx], got {lm!r}")
        xy = _vec(graph, f"landmarks[{j}][0]", lm[0], 2)
        landmarks.append({"point": xy, "node": int(lm[1])})
    index, dist = _read_geodesics(folder / GEODESICS_FILE, len(frames))
    return Trajectory(folder, env, frames, _opt_loc("start_location"), _opt_loc("goal_location"), landmarks,
                      index, dist)


def _read_geodesics(path: Path, n_frames: int) -> tuple[dict[int, int] | None, np.ndarray | None]:
    """The optional sidecar of sim_worker.demos.geodesics: frames (node indices) and dist_m (frames x frames)."""
    if not path.is_file():
        return None, None
    try:
        with np.load(path) as z:
            frames, dist = z["frames"].astype(np.int64), z["dist_m"].astype(np.float32)
    except (OSError, KeyError, ValueError) as err:
        raise LavnFormatError(f"{path}: not a geodesics file ({err})") from None
    if dist.shape != (len(frames), len(frames)) or (len(frames) and (frames.min() < 0 or frames.max() >= n_frames)):
        raise LavnFormatError(f"{path}: frames/dist_m do not fit the trajectory's {n_frames} nodes")
    return {int(f): k for k, f in enumerate(frames)}, dist


def find_trajectories(root: Path) -> list[Path]:
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"demonstrations folder {root} does not exist")
    # hidden folders hold unfinished work (the sim writer's .partial/): never train on them
    found = sorted(p.parent for p in root.rglob(GRAPH_FILE)
                   if not any(part.startswith(".") for part in p.relative_to(root).parts))
    if not found:
        raise FileNotFoundError(f"no {GRAPH_FILE} under {root} (expected <root>/**/traj_<SCENE>/{GRAPH_FILE})")
    return found


def read_demonstrations(root: Path) -> list[Trajectory]:
    return [read_trajectory(p) for p in find_trajectories(root)]


def split_envs(trajectories: Sequence[Trajectory], val_fraction: float = 0.2) -> tuple[list[str], list[str]]:
    """Deterministic train/val split by environment (held-out houses for validation)."""
    envs = sorted({t.env_name for t in trajectories})
    if len(envs) < 2:
        return envs, []
    n_val = max(1, round(len(envs) * val_fraction))
    # a fixed stride rather than the tail so that val envs are spread over the sorted names
    val = envs[:: max(1, len(envs) // n_val)][:n_val]
    return [e for e in envs if e not in val], val


@dataclass(frozen=True)
class FrameRef:
    traj: int
    frame: int


class FrameCache:
    """Frames decoded once at the training resolution size = (W, H), kept compact.

    rgb uint8 (N, 3, H, W), depth float16 metres (N, H, W), original image sizes (N, 2) as (W, H).
    """

    def __init__(self, rgb: np.ndarray, depth: np.ndarray, image_sizes: np.ndarray, refs: Sequence[FrameRef]) -> None:
        self.rgb, self.depth, self.image_sizes, self.refs = rgb, depth, image_sizes, list(refs)

    @classmethod
    def decode(cls, trajectories: Sequence[Trajectory], refs: Sequence[FrameRef], size: tuple[int, int],
               progress: bool = False) -> "FrameCache":
        from tqdm import tqdm

        w, h = size
        rgb = np.zeros((len(refs), 3, h, w), dtype=np.uint8)
        depth = np.zeros((len(refs), h, w), dtype=np.float16)
        sizes = np.zeros((len(refs), 2), dtype=np.float32)
        for k, ref in enumerate(tqdm(refs, desc="decode frames", disable=not progress, leave=False)):
            fr = trajectories[ref.traj].frames[ref.frame]
            im = fr.load_rgb()
            sizes[k] = (im.shape[1], im.shape[0])
            rgb[k] = resize_rgb(im, size).transpose(2, 0, 1)
            depth[k] = resize_depth(fr.load_depth(), size)
        return cls(rgb, depth, sizes, refs)

    def save(self, path: Path) -> None:
        np.savez(path, rgb=self.rgb, depth=self.depth, image_sizes=self.image_sizes,
                 refs=np.asarray([(r.traj, r.frame) for r in self.refs], dtype=np.int64).reshape(-1, 2))

    @classmethod
    def load(cls, path: Path) -> "FrameCache":
        z = np.load(path)
        return cls(z["rgb"], z["depth"], z["image_sizes"], [FrameRef(int(a), int(b)) for a, b in z["refs"]])

    def rgbd(self, idx: np.ndarray | Sequence[int]) -> np.ndarray:
        """(B, 4, H, W) float32: RGB in [0, 1], depth / DEPTH_MAX_M."""
        i = np.asarray(idx)
        r = self.rgb[i].astype(np.float32) / 255.0
        d = self.depth[i].astype(np.float32)[:, None] / DEPTH_MAX_M
        return np.concatenate([r, d], axis=1)

    def __len__(self) -> int:
        return len(self.refs)


class LavnFrameDataset:
    """torch Dataset over frames: dict with rgbd (4, H, W) float32, click (2,) normalised, action, location."""

    def __init__(self, trajectories: Sequence[Trajectory], size: tuple[int, int]) -> None:
        self.trajectories = list(trajectories)
        self.size = size
        self.refs = [FrameRef(i, j) for i, t in enumerate(self.trajectories) for j in range(len(t.frames))]

    def __len__(self) -> int:
        return len(self.refs)

    def __getitem__(self, k: int) -> dict[str, Any]:
        import torch

        ref = self.refs[k]
        fr = self.trajectories[ref.traj].frames[ref.frame]
        rgb = fr.load_rgb()
        arr = rgbd_tensor_array(rgb, fr.load_depth(), self.size)
        h, w = rgb.shape[:2]
        click = (0.5, 0.5) if fr.click_point is None else (fr.click_point[0] / w, fr.click_point[1] / h)
        return {
            "rgbd": torch.from_numpy(arr),
            "click": torch.tensor(click, dtype=torch.float32),
            "has_click": fr.click_point is not None,
            "action": int(fr.action),
            "location": torch.tensor(fr.location, dtype=torch.float32),
        }

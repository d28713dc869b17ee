"""Simulated point-click demonstrations in the TRAIN houses, written in the LAVN layout.

`plan_trajectories` spreads N trajectories over the houses (trajectory j goes to house j mod H, sorted by
name) and gives each a frame budget; `run_demos` makes the ones not yet on disk, in one or more processes,
within an optional time budget, and keeps `<out>/manifest.json` up to date. Each trajectory is written in
`<out>/.partial/` and renamed into `<out>/Virtual/Sim/` when complete, so a folder there is always whole; a
complete one is never redone. Everything follows from the seed: the same seed gives the same clicks,
actions and image bytes (TinyRenderer is deterministic), whichever process or run makes a trajectory.

The teleoperator is in sim_worker/demos/teleop.py (its Det rule in services/det_rule.py, its paths in sim_worker/demos/paths.py), the
file layout in sim_worker/demos/lavn_writer.py, the one-run-per-folder lock in sim_worker/demos/output_lock.py; see
docs/demonstrations.md.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import multiprocessing
import os
import shutil
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from services.nav_types import MAX_EPISODE_STEPS, Pose
from sim_worker.world.camera_model import PinholeCamera
from sim_worker.demos.teleop import REASONS, TELEOP_VERSION, Teleoperator, TeleopConfig
from sim_worker.demos.lavn_writer import GRAPH_FILE, LavnTrajectoryWriter, NodeRecord, mm_to_depth, depth_to_mm
from sim_worker.world.env import HouseEnv
from sim_worker.house.schema import House
from sim_worker.world.navgrid import NavGrid
from sim_worker.demos.output_lock import OutputLock

log = logging.getLogger(__name__)

FORMAT_NAME = "feudalnav-demos"
FORMAT_VERSION = 1
DATASET_DIR = Path("Virtual") / "Sim"  # LAVN: Virtual/{Gibson,Matterport}/traj_<SCENE>
PARTIAL_DIR = ".partial"
MANIFEST = "manifest.json"
LOCK = ".lock"
PAPER_TRAJECTORIES = 117  # LAVN: 117 trajectories, 36,834 frames (REFERENCE.md section 2)
PAPER_FRAMES = 36834
# demonstrations are recorded at 160x120, above the evaluation default (render.DEFAULT_RESOLUTION, 120x90): the
# networks see 128x96 either way, and the OpenCV matcher finds more keypoints in the larger training images.
# Pinned here so that the committed weights' dataset stays reproducible whatever the evaluation default.
DEMO_RESOLUTION = (160, 120)
MIN_FRAMES = 40  # the shortest budget a trajectory gets when the total is below N x cap


@dataclass(frozen=True)
class Preset:
    trajectories: int
    max_frames: int
    total_frames: int | None  # None: every trajectory runs to max_frames


PRESETS: dict[str, Preset] = {
    "tiny": Preset(trajectories=4, max_frames=60, total_frames=None),
    "full": Preset(trajectories=PAPER_TRAJECTORIES, max_frames=MAX_EPISODE_STEPS, total_frames=PAPER_FRAMES),
}


@dataclass(frozen=True)
class TrajectorySpec:
    name: str  # traj_<house>_<k>
    house: str
    index: int  # k: this house's k-th trajectory
    seed: int
    frames: int


@dataclass(frozen=True)
class DemoConfig:
    """Everything that decides the bytes of a trajectory besides its spec."""

    width: int
    height: int
    seed: int = 0
    teleop: TeleopConfig = field(default_factory=TeleopConfig)
    renderer: str = "tiny"
    render_probe: str = ""  # renderer_probe(): what this code renders; run_demos fills it in

    def fingerprint(self) -> str:
        """A hash of the settings and of the code's behaviour (teleoperator version, renderer output):
        trajectories made otherwise are never mixed into the same folder."""
        payload = {"format": FORMAT_VERSION, "width": self.width, "height": self.height, "seed": self.seed,
                   "renderer": self.renderer, "teleop": asdict(self.teleop), "teleop_version": TELEOP_VERSION,
                   "render_probe": self.render_probe}
        return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:16]


@dataclass(frozen=True)
class TrajectoryResult:
    spec: TrajectorySpec
    status: str  # "done", "skipped" (already on disk) or "timeout" (not finished within the budget)
    frames: int = 0
    seconds: float = 0.0
    collisions: int = 0
    reasons: dict[str, int] = field(default_factory=dict)


@dataclass
class DemoReport:
    out: Path
    planned: int
    done: list[TrajectoryResult] = field(default_factory=list)
    skipped: list[TrajectoryResult] = field(default_factory=list)
    unfinished: list[TrajectorySpec] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def frames_made(self) -> int:
        return sum(r.frames for r in self.done)

    @property
    def frames_per_second(self) -> float:
        return self.frames_made / self.seconds if self.seconds > 0 else 0.0

    @property
    def complete(self) -> bool:
        return not self.unfinished

    def summary(self) -> str:
        total = self.frames_made + sum(r.frames for r in self.skipped)
        line = (f"{len(self.done)} trajectories made ({self.frames_made} frames in {self.seconds:.1f} s, "
                f"{self.frames_per_second:.1f} frames/s), {len(self.skipped)} already there; "
                f"{len(self.done) + len(self.skipped)}/{self.planned} complete, {total} frames, in {self.out}")
        if self.unfinished:
            line += f"; {len(self.unfinished)} left for a later run (time budget)"
        return line


def renderer_probe(renderer: str = "tiny", texture_dir: Path | None = None) -> str:
    """Hash of a tiny fixed scene rendered at 32x24: it changes exactly when the renderer's output does
    (a new texture version, lighting, meshing), which a resumed run must not mix with older images."""
    from sim_worker.house.schema import HouseObject, Material, Room, Wall
    from sim_worker.world.render import HouseRenderer

    mats = {"floor": Material(kind="wood", color=[0.6, 0.4, 0.2], seed=1),
            "wall": Material(kind="wallpaper", color=[0.8, 0.8, 0.7], accent=[0.3, 0.3, 0.5], seed=2),
            "box": Material(kind="fabric", color=[0.2, 0.3, 0.6], seed=3)}
    walls = [Wall(start=a, end=b, material="wall") for a, b in
             (([0, 0], [4, 0]), ([4, 0], [4, 3]), ([4, 3], [0, 3]), ([0, 3], [0, 0]))]
    house = House(name="render_probe", materials=mats, walls=walls,
                  rooms=[Room(name="r", min=[0, 0], max=[4, 3], floor="floor", ceiling="wall")],
                  objects=[HouseObject(position=[2.8, 1.9, 0.0], size=[0.8, 0.6, 0.9], yaw=0.3, material="box")])
    with HouseRenderer(house, 32, 24, renderer=renderer, texture_dir=texture_dir) as r:
        obs = r.render(Pose(0.7, 1.2, 0.35))
    return hashlib.sha256(obs.rgb.tobytes() + depth_to_mm(obs.depth).tobytes()).hexdigest()[:12]


# --- planning ----------------------------------------------------------------------------------------------
def trajectory_seed(base_seed: int, house: str, index: int) -> int:
    """Stable across processes and Python versions (never `hash()`)."""
    digest = hashlib.sha256(f"demos:{int(base_seed)}:{house}:{int(index)}".encode()).digest()
    return int.from_bytes(digest[:8], "little") >> 1


def frame_budgets(n: int, max_frames: int, total_frames: int | None, seed: int) -> list[int]:
    """Per-trajectory frame counts. Without a total, all run to the cap. With one (LAVN: 36,834 frames over
    117 trajectories, most at the 500 cap), just over half run to the cap and the rest share what is left,
    at least MIN_FRAMES each; the sum is exactly `total_frames`."""
    if n < 1 or max_frames < 1:
        raise ValueError(f"need at least one trajectory and one frame, got {n} trajectories, {max_frames} frames")
    if total_frames is None or total_frames >= n * max_frames:
        return [max_frames] * n
    floor = min(MIN_FRAMES, max_frames)
    if total_frames < n * floor:
        raise ValueError(f"--total-frames {total_frames} is below {floor} frames for each of {n} trajectories")
    rng = np.random.default_rng(trajectory_seed(seed, "__budgets__", n))
    n_full = min(n // 2 + 1, (total_frames - n * floor) // max(max_frames - floor, 1)) if max_frames > floor else n
    n_full = max(0, min(n_full, n))
    budgets = np.full(n, floor, dtype=np.int64)
    full = rng.permutation(n)[:n_full]
    budgets[full] = max_frames
    rest = np.setdiff1d(np.arange(n), full)
    spare = total_frames - int(budgets.sum())
    while spare > 0 and len(rest):  # share the spare frames at random proportions, never above the cap
        room = max_frames - 1 - budgets[rest]
        open_ = rest[room > 0]
        if not len(open_):
            break
        share = rng.dirichlet(np.full(len(open_), 2.0))
        add = np.minimum(np.floor(share * spare).astype(np.int64), max_frames - 1 - budgets[open_])
        if add.sum() == 0:
            add[int(np.argmax(max_frames - 1 - budgets[open_]))] = 1
        budgets[open_] += add
        spare -= int(add.sum())
    if spare > 0:  # everything below the cap is full: top up the longest ones
        for k in np.argsort(-budgets):
            take = min(spare, max_frames - int(budgets[k]))
            budgets[k] += take
            spare -= take
    return [int(b) for b in budgets]


def plan_trajectories(house_names: Sequence[str], n_trajectories: int, max_frames: int,
                      total_frames: int | None = None, seed: int = 0) -> list[TrajectorySpec]:
    """Trajectory j goes to house j mod H of the sorted names; it is that house's (j // H)-th trajectory."""
    names = sorted(set(house_names))
    if not names:
        raise ValueError("no houses to make demonstrations in")
    budgets = frame_budgets(n_trajectories, max_frames, total_frames, seed)
    specs = []
    for j in range(n_trajectories):
        house, k = names[j % len(names)], j // len(names)
        specs.append(TrajectorySpec(f"traj_{house}_{k}", house, k, trajectory_seed(seed, house, k), budgets[j]))
    return specs


# --- one trajectory ----------------------------------------------------------------------------------------
def _start_pose(grid: NavGrid, rng: np.random.Generator) -> Pose:
    """A uniform free point, preferring ones with 0.25 m of clearance (not wedged against furniture)."""
    from scipy import ndimage

    clearance = ndimage.distance_transform_edt(grid.free) * grid.cell
    xy = grid.sample_free(rng)
    for _ in range(50):
        i, j = grid.world_to_cell(*xy)
        if clearance[i, j] >= 0.25:
            break
        xy = grid.sample_free(rng)
    return Pose(float(xy[0]), float(xy[1]), float(rng.uniform(-math.pi, math.pi)))


def generate_trajectory(env: HouseEnv, spec: TrajectorySpec, cfg: DemoConfig, folder: Path,
                        deadline: float | None = None, on_frame: Callable[[], None] | None = None) -> TrajectoryResult:
    """Run the teleoperator in `env` (a HouseEnv of spec.house) for spec.frames frames, writing into `folder`.

    Returns status "timeout" (folder left incomplete, without worker_graph.json) when `deadline`
    (time.time()) passes first.
    """
    t0 = time.perf_counter()
    rng = np.random.default_rng(spec.seed)
    camera = PinholeCamera(cfg.width, cfg.height)
    pose = _start_pose(env.grid, rng)
    env.reset(pose)
    teleop = Teleoperator(env.house, env.grid, camera, rng, cfg.teleop)
    writer = LavnTrajectoryWriter(folder, cfg.width, cfg.height)
    landmarks: list[tuple[tuple[int, int], int]] = []
    landmark_info: list[dict[str, Any]] = []
    reasons: Counter[str] = Counter()
    collisions = 0
    path_m = 0.0
    for i in range(spec.frames):
        if deadline is not None and time.time() > deadline:
            return TrajectoryResult(spec, "timeout", i, time.perf_counter() - t0)
        obs = env.observe()
        depth_mm = depth_to_mm(obs.depth)
        # decide on the depth exactly as stored, so the Det rule replays identically from the files
        d = teleop.decide(env.pose, mm_to_depth(depth_mm))
        k = writer.add(obs.rgb, depth_mm, NodeRecord(env.pose, d.click, d.reason, d.action, d.det_action,
                                                     d.target, d.aim_point))
        if d.landmark is not None:
            landmarks.append((d.click, k))
            landmark_info.append({"node": k, "kind": d.landmark.kind, "name": d.landmark.name,
                                  "world_xy": [round(v, 4) for v in d.landmark.world_xy]})
        out = env.step(d.action)
        writer.set_collided(k, out.collided)
        collisions += int(out.collided)
        path_m += out.moved
        reasons[d.reason] += 1
        if on_frame is not None:
            on_frame()
    camera_params = camera.intrinsics()
    extras = {
        "format": FORMAT_NAME, "version": FORMAT_VERSION,
        "house": spec.house, "split": env.house.split, "trajectory": spec.name, "index": spec.index,
        "seed": spec.seed, "base_seed": cfg.seed, "frames": spec.frames, "config": cfg.fingerprint(),
        "resolution": [cfg.width, cfg.height], "renderer": cfg.renderer, "render_probe": cfg.render_probe,
        "teleop_version": TELEOP_VERSION, "camera": camera_params,
        "depth": {"png": "uint16 millimetres, planar (along the optical axis)", "v2": "uint8 depth/10*255",
                  "max_m": 10.0},
        "coordinates": {
            "location": "habitat [x, y_up, z] = [x, 0, -y] of the world pose (services.episodes.pose_to_habitat)",
            "orientation": "radians about habitat +y, 0 = looking along -z: yaw - pi/2 wrapped to [-pi, pi)",
            "rotation": "habitat quaternion [x, y, z, w] of the same heading",
            "pose": "world [x, y, yaw]: metres, z up, yaw radians CCW from +x",
            "click_point": "[x, y] integer pixels of the node's own image, x right, y down",
        },
        "image": "the observation the click was made on (before the node's action)",
        "teleop": asdict(cfg.teleop),
        "targets": [[round(x, 4), round(y, 4), kind] for x, y, kind in teleop.targets],
        "landmark_info": landmark_info,
        "stats": {"collisions": collisions, "path_length_m": round(path_m, 3),
                  "reasons": {r: reasons.get(r, 0) for r in REASONS}},
    }
    writer.finish(spec.house, env.pose, landmarks, extras)
    return TrajectoryResult(spec, "done", spec.frames, time.perf_counter() - t0, collisions, dict(reasons))


# --- many trajectories -------------------------------------------------------------------------------------
def dataset_dir(out: Path) -> Path:
    return Path(out) / DATASET_DIR


def _existing(folder: Path, spec: TrajectorySpec, cfg: DemoConfig) -> bool:
    """True when `folder` holds this trajectory, complete; raises when it holds one made otherwise."""
    graph = folder / GRAPH_FILE
    if not graph.is_file():
        return False
    try:
        meta = json.loads(graph.read_text()).get("sim", {})
    except (OSError, json.JSONDecodeError) as err:
        raise ValueError(f"{graph}: unreadable ({err}); remove the folder to have it made again") from None
    if meta.get("config") != cfg.fingerprint() or meta.get("frames") != spec.frames or meta.get("seed") != spec.seed:
        raise ValueError(
            f"{folder} was made with other settings or code (config {meta.get('config')}, {meta.get('frames')} frames, "
            f"seed {meta.get('seed')}; this run: config {cfg.fingerprint()}, {spec.frames} frames, seed {spec.seed}): "
            "use another --out, or delete that folder")
    return True


_WORKER_ENV: dict[str, Any] = {}


def _worker_env(house: House, cfg: DemoConfig, texture_dir: Path | None) -> HouseEnv:
    """One HouseEnv per process, kept while consecutive trajectories share its house."""
    from sim_worker.world.render import HouseRenderer

    env = _WORKER_ENV.get("env")
    if env is not None and env.house.name == house.name:
        return env
    if env is not None:
        env.close()
    camera = HouseRenderer(house, width=cfg.width, height=cfg.height, renderer=cfg.renderer, texture_dir=texture_dir)
    env = HouseEnv(house, camera=camera)
    _WORKER_ENV["env"] = env
    return env


def _make_one(task: tuple[TrajectorySpec, House, DemoConfig, str, float | None, str | None]) -> TrajectoryResult:
    spec, house, cfg, out, deadline, texture_dir = task
    if deadline is not None and time.time() > deadline:
        return TrajectoryResult(spec, "timeout")
    out_path = Path(out)
    final = dataset_dir(out_path) / spec.name
    tmp = out_path / PARTIAL_DIR / f"{spec.name}.{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    env = _worker_env(house, cfg, Path(texture_dir) if texture_dir else None)
    try:
        result = generate_trajectory(env, spec, cfg, tmp, deadline)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if result.status != "done":
        shutil.rmtree(tmp, ignore_errors=True)
        return result
    final.parent.mkdir(parents=True, exist_ok=True)
    if final.exists():  # an incomplete leftover (no worker_graph.json): complete ones were skipped earlier
        shutil.rmtree(final)
    os.replace(tmp, final)
    return result


def write_manifest(out: Path, specs: Sequence[TrajectorySpec], cfg: DemoConfig) -> Path:
    """<out>/manifest.json: every planned trajectory with its house, seed, frames and whether it is complete.

    Deterministic bytes (no timings): the same plan and state give the same file.
    """
    out = Path(out)
    rows, complete, frames = [], 0, 0
    for s in specs:
        done = (dataset_dir(out) / s.name / GRAPH_FILE).is_file()
        complete += done
        frames += s.frames if done else 0
        rows.append({"name": s.name, "path": str(DATASET_DIR / s.name), "house": s.house, "index": s.index,
                     "seed": s.seed, "frames": s.frames, "complete": done})
    data = {
        "format": FORMAT_NAME, "version": FORMAT_VERSION, "layout": "LAVN (REFERENCE.md section 3)",
        "split": "train", "seed": cfg.seed, "config": cfg.fingerprint(), "resolution": [cfg.width, cfg.height],
        "renderer": cfg.renderer, "render_probe": cfg.render_probe, "teleop_version": TELEOP_VERSION,
        "teleop": asdict(cfg.teleop),
        "planned": len(specs), "complete": complete, "frames_complete": frames,
        "frames_planned": sum(s.frames for s in specs), "houses": sorted({s.house for s in specs}),
        "trajectories": rows,
    }
    path = out / MANIFEST
    tmp = path.with_name(MANIFEST + ".tmp")
    out.mkdir(parents=True, exist_ok=True)
    tmp.write_text(json.dumps(data, indent=1) + "\n")
    tmp.replace(path)
    return path


def check_train_houses(houses: Sequence[House]) -> None:
    """Demonstrations are training data: any house not of the train split is refused, by name."""
    wrong = sorted(f"{h.name} ({h.split})" for h in houses if h.split != "train")
    if wrong:
        raise ValueError(f"demonstrations are made only in train houses; refusing {', '.join(wrong)}")


def run_demos(
    out: Path, houses: Sequence[House], specs: Sequence[TrajectorySpec], cfg: DemoConfig, *,
    processes: int = 1, max_seconds: float | None = None, progress: bool = True, texture_dir: Path | None = None,
) -> DemoReport:
    """Make every planned trajectory not yet complete under `out`; stop starting (and abandon) trajectories
    once `max_seconds` have passed. Safe to rerun: finished trajectories are skipped. One run per folder."""
    check_train_houses(houses)
    by_name = {h.name: h for h in houses}
    missing = sorted({s.house for s in specs} - set(by_name))
    if missing:
        raise ValueError(f"the plan names houses that were not given: {', '.join(missing)}")
    if processes < 1:
        raise ValueError(f"processes must be >= 1, got {processes}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if not cfg.render_probe:
        cfg = replace(cfg, render_probe=renderer_probe(cfg.renderer, texture_dir))
    with OutputLock(out / LOCK):
        return _run_locked(out, by_name, specs, cfg, processes, max_seconds, progress, texture_dir)


def _run_locked(out: Path, by_name: dict[str, House], specs: Sequence[TrajectorySpec], cfg: DemoConfig,
                processes: int, max_seconds: float | None, progress: bool, texture_dir: Path | None) -> DemoReport:
    from tqdm import tqdm

    t0 = time.perf_counter()
    deadline = None if max_seconds is None else time.time() + float(max_seconds)
    shutil.rmtree(out / PARTIAL_DIR, ignore_errors=True)  # leftovers of an interrupted run
    report = DemoReport(out=out, planned=len(specs))
    todo: list[TrajectorySpec] = []
    for s in specs:
        if _existing(dataset_dir(out) / s.name, s, cfg):
            report.skipped.append(TrajectoryResult(s, "skipped", s.frames))
        else:
            todo.append(s)
    write_manifest(out, specs, cfg)
    todo.sort(key=lambda s: (s.house, s.index))  # consecutive tasks share a house (one env per process)
    tasks = [(s, by_name[s.house], cfg, str(out), deadline, None if texture_dir is None else str(texture_dir))
             for s in todo]
    bar = tqdm(total=sum(s.frames for s in todo), unit="frame", desc="demos", disable=not progress, smoothing=0.05)
    try:
        if processes == 1 or len(tasks) <= 1:
            _collect((_make_one(t) for t in tasks), report, bar, out, specs, cfg, t0)
        else:
            ctx = multiprocessing.get_context("spawn")  # pybullet clients must not be forked
            with ctx.Pool(min(processes, len(tasks))) as pool:
                _collect(pool.imap_unordered(_make_one, tasks), report, bar, out, specs, cfg, t0)
    finally:
        bar.close()
        env = _WORKER_ENV.pop("env", None)
        if env is not None:
            env.close()
        shutil.rmtree(out / PARTIAL_DIR, ignore_errors=True)
        write_manifest(out, specs, cfg)
    report.seconds = time.perf_counter() - t0
    return report


def _collect(results: Any, report: DemoReport, bar: Any, out: Path, specs: Sequence[TrajectorySpec],
             cfg: DemoConfig, t0: float) -> None:
    for r in results:
        if r.status == "done":
            report.done.append(r)
            bar.update(r.frames)
            write_manifest(out, specs, cfg)
        else:
            report.unfinished.append(r.spec)
        fps = report.frames_made / max(time.perf_counter() - t0, 1e-9)
        bar.set_postfix(traj=f"{len(report.done)}/{len(specs) - len(report.skipped)}", fps=f"{fps:.0f}")

"""A house as an environment: the navigable grid (motion, collisions, geodesics) plus the camera.

Motion and collisions are decided on the inflated navigation grid, not by pybullet physics: that makes
every step deterministic and cheap, and guarantees the agent never ends up inside an obstacle. pybullet is
used only to render what the camera sees from the current pose, and the renderer is built at the first
observation: agents that take no images never pay for it.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from services.nav_types import Action, Observation, Pose
from sim_worker.world.geodesic import distance_field, geodesic_at
from sim_worker.house.schema import House, load_house
from sim_worker.world.motion import MoveOutcome, apply_action
from sim_worker.world.navgrid import NavGrid
from sim_worker.world.render import DEFAULT_RESOLUTION, HouseRenderer, check_camera


class Camera(Protocol):
    def render(self, pose: Pose) -> Observation: ...

    def close(self) -> None: ...


@dataclass(frozen=True)
class StepOutcome:
    pose: Pose
    collided: bool
    moved: float  # metres actually travelled by this action


class HouseEnv:
    """One house, one camera, one agent pose. Not thread-safe: use one per thread."""

    def __init__(
        self,
        house: House,
        *,
        width: int | None = None,
        height: int | None = None,
        renderer: str = "tiny",
        grid: NavGrid | None = None,
        camera: Camera | None = None,
    ) -> None:
        w, h = DEFAULT_RESOLUTION
        self.house = house
        self.grid = grid if grid is not None else NavGrid.from_house(house)
        self._camera_spec = (width or w, height or h, renderer)
        if camera is None:
            check_camera(*self._camera_spec)  # a bad resolution is refused here, not at the first observation
        self._camera: Camera | None = camera
        self._closed = False
        self._pose: Pose | None = None
        self._fields: dict[tuple[float, float], np.ndarray] = {}

    @property
    def camera(self) -> Camera:
        """The camera, built at the first observation: an episode of an agent that takes no images (oracle, random)
        never loads the house's meshes and textures into a renderer."""
        if self._camera is None:
            if self._closed:
                raise RuntimeError(f"the environment of house {self.house.name!r} is closed")
            width, height, renderer = self._camera_spec
            self._camera = HouseRenderer(self.house, width=width, height=height, renderer=renderer)
        return self._camera

    @property
    def pose(self) -> Pose:
        if self._pose is None:
            raise RuntimeError("HouseEnv.reset(pose) must be called before the agent acts")
        return self._pose

    def reset(self, pose: Pose) -> None:
        if not self.grid.is_free(pose.x, pose.y):
            raise ValueError(f"start pose {pose} is not on the navigable floor of house {self.house.name!r}")
        self._pose = pose

    def step(self, action: Action) -> StepOutcome:
        out: MoveOutcome = apply_action(self.grid, self.pose, action)
        self._pose = out.pose
        return StepOutcome(out.pose, out.collided, out.moved)

    def observe(self, pose: Pose | None = None) -> Observation:
        return self.camera.render(self.pose if pose is None else pose)

    def field_to(self, xy: tuple[float, float]) -> np.ndarray:
        """Geodesic distance field to a point, cached (an episode asks for its goal's field repeatedly)."""
        key = (round(float(xy[0]), 4), round(float(xy[1]), 4))
        if key not in self._fields:
            if len(self._fields) > 8:
                self._fields.pop(next(iter(self._fields)))
            self._fields[key] = distance_field(self.grid, key)
        return self._fields[key]

    def geodesic_to(self, xy: tuple[float, float], pose: Pose | None = None) -> float:
        """Geodesic distance (m) from the pose (default: the agent's) to xy, never below the straight line."""
        p = self.pose if pose is None else pose
        return geodesic_at(self.grid, self.field_to(xy), xy, (p.x, p.y))

    def close(self) -> None:
        self._closed = True
        if self._camera is not None:
            self._camera.close()

    def __enter__(self) -> "HouseEnv":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def house_file(houses_dir: Path, scene_id: str) -> Path:
    """The file of a house by scene id: <houses_dir>/<split>/<scene>.json (or directly in houses_dir)."""
    houses_dir = Path(houses_dir)
    matches = sorted(houses_dir.glob(f"*/{scene_id}.json")) + sorted(houses_dir.glob(f"{scene_id}.json"))
    if not matches:
        raise FileNotFoundError(f"no house file for scene {scene_id!r} under {houses_dir}")
    return matches[0]


class EnvCache:
    """Keeps the most recently used house environments of one thread (a house's grid, and its renderer once observed)."""

    def __init__(
        self, houses_dir: Path, width: int | None = None, height: int | None = None,
        renderer: str = "tiny", capacity: int = 2,
    ) -> None:
        self.houses_dir = Path(houses_dir)
        self.width, self.height, self.renderer = width, height, renderer
        self.capacity = max(1, capacity)
        self._envs: dict[str, HouseEnv] = {}

    def env(self, scene_id: str) -> HouseEnv:
        if scene_id in self._envs:
            self._envs[scene_id] = self._envs.pop(scene_id)  # most recent last
            return self._envs[scene_id]
        while len(self._envs) >= self.capacity:
            oldest = next(iter(self._envs))
            self._envs.pop(oldest).close()
        env = HouseEnv(load_house(house_file(self.houses_dir, scene_id)), width=self.width, height=self.height, renderer=self.renderer)
        self._envs[scene_id] = env
        return env

    def close(self) -> None:
        for env in self._envs.values():
            env.close()
        self._envs.clear()


EnvKey = tuple[int | None, int | None, str]  # camera width, height (None: the renderer's default), scene id


class EnvPool:
    """House environments shared by the episode threads of one runner process (the tiny renderer's pybullet clients
    have no thread affinity): a thread takes one for its episode and gives it back after, so that no other thread
    uses it meanwhile, and the next episode of that house, on any thread, finds it built.

    With an EnvCache per thread, every thread built every house it ran (a build costs tens of renders:
    bench/bench_env_pool.py), and a thread that the slot governor added started with none. The pool
    keeps at most `per_slot` x `slots` environments (in use and idle; the least recently used idle ones go first),
    what the per-thread caches held at most; `slots` follows the governor. Not for the EGL renderer, whose GL
    context belongs to the thread that made it.
    """

    def __init__(self, build: Callable[[int | None, int | None, str], HouseEnv], slots: int = 1, per_slot: int = 2) -> None:
        self._build = build
        self.slots, self.per_slot = max(1, slots), max(1, per_slot)
        self._lock = threading.Lock()
        self._idle: list[tuple[EnvKey, HouseEnv]] = []  # least recently used first
        self._in_use: dict[int, EnvKey] = {}  # id(env) -> its key
        self.built = 0

    @classmethod
    def of_houses(cls, houses_dir: Path, renderer: str = "tiny", slots: int = 1) -> "EnvPool":
        def build(width: int | None, height: int | None, scene_id: str) -> HouseEnv:
            return HouseEnv(load_house(house_file(houses_dir, scene_id)), width=width, height=height, renderer=renderer)

        return cls(build, slots)

    def take(self, width: int | None, height: int | None, scene_id: str) -> HouseEnv:
        key = (width, height, scene_id)
        with self._lock:
            for i in range(len(self._idle) - 1, -1, -1):
                if self._idle[i][0] == key:
                    env = self._idle.pop(i)[1]
                    self._in_use[id(env)] = key
                    return env
            self._trim(1)  # room for the one about to be built
        env = self._build(width, height, scene_id)  # outside the lock: other threads take and give meanwhile
        with self._lock:
            self._in_use[id(env)] = key
            self.built += 1
        return env

    def give_back(self, env: HouseEnv) -> None:
        with self._lock:
            key = self._in_use.pop(id(env), None)
            if key is None:
                raise ValueError("EnvPool.give_back: this environment was not taken from the pool (or given back twice)")
            self._idle.append((key, env))
            self._trim(0)

    def _trim(self, room: int) -> None:
        """Close least recently used idle environments while the pool holds more than its share (lock held)."""
        while self._idle and len(self._in_use) + len(self._idle) + room > self.per_slot * self.slots:
            self._idle.pop(0)[1].close()

    def sizes(self) -> tuple[int, int]:
        """(in use, idle)."""
        with self._lock:
            return len(self._in_use), len(self._idle)

    def close(self) -> None:
        with self._lock:
            for _, env in self._idle:
                env.close()
            self._idle.clear()

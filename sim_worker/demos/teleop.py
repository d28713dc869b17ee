"""A simulated point-click teleoperator, imitating how a person explores a house in the LAVN tools.

At every frame the operator looks at the current image and CLICKS a pixel; the action follows from the click
by the authors' deterministic rule (`det_moves`, REFERENCE.md section 2), except where the operator adds an
action of its own to avoid an obstacle (reason "avoid"). Where it clicks:

- It keeps a target somewhere in the house (an unvisited room's centre, a doorway, a far free point) and a
  "comfortable" geodesic path to it (fast marching with a speed that drops near obstacles, so the path runs
  through the middle of doorways and corridors, like a person walks).
- It clicks the farthest point along that path that is in line of sight (the straight segment is free on
  the navigation grid, and the rendered depth at the pixel is not nearer than the point), inside the field of
  view and far enough to project above the rule's 0.6 H "at my feet" line: corridor ends, doorways, the far
  side of a room. The clicked point is the spot CLICK_HEIGHT_M above that floor point: with the camera at 1.25 m
  and a 120 deg HFOV, a floor point projects below 0.6 H whenever it is nearer than ~4.8 m, which the rule
  reads as "do not move forward"; a person clicks the doorway or the far wall, not the floor under it.
- When no such point is visible (the path leaves the view), it clicks near the image border on the side of
  the path, so the rule turns it toward the target ("turn_to_target").
- Noise: Gaussian pixel jitter; now and then a hesitation (a glance to one side for a frame or two,
  "hesitate"); now and then a detour to another visible free point, preferably in another room ("detour").
  Reaching the target (within REACH_RADIUS_M, in sight) picks the next one ("goal").
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from services.nav_types import TURN_STEP_DEG, Action, Pose
from sim_worker.world.camera_model import PinholeCamera
from services.det_rule import DET_FORWARD_ROW, DET_OBSTACLE_DEPTH_M, DET_TURN_BAND, det_first, det_window_mean
from sim_worker.demos.paths import comfort_field, path_ahead, visible_prefix
from sim_worker.world.follower import descent_pointers
from sim_worker.house.schema import House
from sim_worker.world.motion import apply_action, wrap_angle
from sim_worker.world.navgrid import NavGrid

TELEOP_VERSION = 1  # bump when the operator's behaviour changes: demos made before are then not resumed into
REASONS = ("path", "detour", "avoid", "turn_to_target", "goal", "hesitate")
_TURN = math.radians(TURN_STEP_DEG)


# --- configuration and outputs -----------------------------------------------------------------------------
@dataclass(frozen=True)
class TeleopConfig:
    """How the simulated person clicks; every probability is per frame."""

    click_height_m: float = 1.0  # height above the floor point of the spot that is clicked (see module doc)
    jitter_frac: float = 0.02  # std of the pixel jitter, as a fraction of the image width
    hesitate_prob: float = 0.02
    hesitate_max_frames: int = 2
    detour_prob: float = 0.015
    detour_max_frames: int = 25
    detour_min_m: float = 1.5
    detour_max_m: float = 6.0
    reach_radius_m: float = 1.0  # target reached within this distance, in line of sight
    max_click_m: float = 8.0  # depth is clipped at 10 m; farther points are not clicked
    fov_margin_frac: float = 0.04  # clicks keep this fraction of W away from the left and right borders
    stuck_frames: int = 60  # no progress toward the target for this long: pick another one
    comfort_clearance_m: float = 0.35  # the path's speed is full only this far from obstacles
    p_room: float = 0.6  # next target: an unvisited room's centre, a doorway, or a far free point
    p_door: float = 0.2
    far_min_m: float = 4.0

    def __post_init__(self) -> None:
        for name in ("jitter_frac", "hesitate_prob", "detour_prob", "p_room", "p_door", "fov_margin_frac"):
            v = getattr(self, name)
            if not (0.0 <= v <= 1.0):
                raise ValueError(f"TeleopConfig.{name} must be within [0, 1], got {v}")
        if self.p_room + self.p_door > 1.0:
            raise ValueError(f"TeleopConfig.p_room + p_door must be <= 1, got {self.p_room + self.p_door}")
        if not (0.0 <= self.click_height_m < 1.25):
            raise ValueError(f"TeleopConfig.click_height_m must be within [0, camera height), got {self.click_height_m}")
        if self.reach_radius_m <= 0 or self.max_click_m <= self.reach_radius_m:
            raise ValueError("TeleopConfig needs 0 < reach_radius_m < max_click_m")


@dataclass(frozen=True)
class Landmark:
    """A node where the operator entered a room it had not been in, or passed through a doorway."""

    kind: str  # "room" or "door"
    name: str
    world_xy: tuple[float, float]


@dataclass(frozen=True)
class Decision:
    """One frame's click and action. `det_action` is what the rule gives for the click (None: no move)."""

    click: tuple[int, int]
    action: Action
    reason: str
    det_action: Action | None
    target: tuple[float, float]
    aim_point: tuple[float, float, float] | None  # the 3-D point clicked (before jitter), if any
    landmark: Landmark | None = None


@dataclass
class _Target:
    xy: tuple[float, float]
    kind: str
    field: np.ndarray
    pointers: np.ndarray
    best: float = math.inf
    best_frame: int = 0


@dataclass
class _State:
    frame: int = 0
    hesitate_left: int = 0
    hesitate_side: int = 1  # +1 left, -1 right
    detour: tuple[float, float] | None = None
    detour_until: int = 0
    avoid_side: int = 0  # 0: not avoiding; else the side being turned to (+1 left, -1 right)
    avoid_turns: int = 0
    visited_rooms: set[int] = field(default_factory=set)
    room: int | None = None
    near_door: set[int] = field(default_factory=set)
    targets: list[tuple[float, float, str]] = field(default_factory=list)


class Teleoperator:
    """The simulated person for one trajectory; `decide(pose, depth)` once per frame, in order."""

    def __init__(
        self, house: House, grid: NavGrid, camera: PinholeCamera, rng: np.random.Generator,
        config: TeleopConfig | None = None,
    ) -> None:
        self.house, self.grid, self.camera, self.rng = house, grid, camera, rng
        self.cfg = config or TeleopConfig()
        self._free_cells = np.argwhere(grid.free)
        if len(self._free_cells) == 0:
            raise ValueError(f"house {house.name!r} has no navigable cell")
        self._clearance = ndimage.distance_transform_edt(grid.free) * grid.cell
        # nearest free cell of every cell, to snap room centres and doorways onto the walkable floor
        _, nearest = ndimage.distance_transform_edt(~grid.free, return_indices=True)
        self._nearest_free = nearest
        self._room_points = [self._snap(((r.min[0] + r.max[0]) / 2, (r.min[1] + r.max[1]) / 2)) for r in house.rooms]
        self._door_points = [self._snap((d.position[0], d.position[1])) for d in house.doors]
        self.state = _State()
        self.target: _Target | None = None
        self._sigma_px = self.cfg.jitter_frac * camera.width
        self._d_min = camera.distance_for_row(DET_FORWARD_ROW * camera.height, self.cfg.click_height_m) * 1.05

    # --- public ------------------------------------------------------------------------------------------
    @property
    def targets(self) -> list[tuple[float, float, str]]:
        """Every target picked so far: (x, y, kind)."""
        return list(self.state.targets)

    def aim_at(self, xy: tuple[float, float], kind: str, fld: np.ndarray, pointers: np.ndarray, pose: Pose) -> None:
        """Make `xy` the target, with its comfortable field (paths.comfort_field) and descent pointers, progress
        counted from `pose`: for an operator that chooses its targets its own way (bench/dagger_waynet.py)."""
        self.target = _Target(xy=(float(xy[0]), float(xy[1])), kind=kind, field=fld, pointers=pointers,
                              best=self._field_at(fld, pose), best_frame=self.state.frame)
        self.state.targets.append((float(xy[0]), float(xy[1]), kind))

    def decide(self, pose: Pose, depth: np.ndarray) -> Decision:
        """The click on this frame (depth: metres, as stored) and the action it leads to."""
        st, cfg = self.state, self.cfg
        landmark = self._track_places(pose)
        reason_override: str | None = None
        if self.target is None:
            self._new_target(pose)
        elif self._reached(pose, self.target.xy):
            self._new_target(pose)
            reason_override = "goal"
        elif self._stuck(pose):
            self._new_target(pose)
        assert self.target is not None
        if st.detour is not None and (st.frame >= st.detour_until or self._reached(pose, st.detour)):
            st.detour = None

        click: tuple[float, float]
        aim: tuple[float, float, float] | None = None
        if reason_override is None and st.hesitate_left == 0 and st.detour is None and st.avoid_side == 0:
            if self.rng.random() < cfg.hesitate_prob:
                st.hesitate_left = int(self.rng.integers(1, cfg.hesitate_max_frames + 1))
                st.hesitate_side = 1 if self.rng.random() < 0.5 else -1
            elif self.rng.random() < cfg.detour_prob:
                st.detour = self._pick_detour(pose)
                st.detour_until = st.frame + cfg.detour_max_frames
        if st.hesitate_left > 0 and reason_override is None:
            st.hesitate_left -= 1
            click, reason = self._glance_click(st.hesitate_side), "hesitate"
        else:
            click, aim, reason = self._path_click(pose, depth)
            if reason_override is not None:
                reason = reason_override

        w, h = self.camera.width, self.camera.height
        px = (int(min(max(math.floor(click[0]), 0), w - 1)), int(min(max(math.floor(click[1]), 0), h - 1)))
        det = det_first(px, depth, w, h)
        target_xy = self.target.xy
        action = self._act(pose, det, px, depth)
        if action != det:
            reason = "avoid"
        st.frame += 1
        return Decision(px, action, reason, det, target_xy, aim, landmark)

    # --- clicks ------------------------------------------------------------------------------------------
    def _jitter(self, u: float, v: float) -> tuple[float, float]:
        """Human pixel noise; it may move a click sideways, but never below the 0.6 H line: every click here
        means "go there" (or "turn"), and noise must not turn it into "stay"."""
        w, h = self.camera.width, self.camera.height
        u = u + float(self.rng.normal(0.0, self._sigma_px))
        v = v + float(self.rng.normal(0.0, self._sigma_px))
        margin = self.cfg.fov_margin_frac * w * 0.5
        u = min(max(u, margin), w - margin)
        return u, min(max(v, 0.5), DET_FORWARD_ROW * h - 1.0)

    def _glance_click(self, side: int) -> tuple[float, float]:
        w = self.camera.width
        off = float(self.rng.uniform(0.2, 0.42)) * w
        return self._jitter(self.camera.cx - side * off, self.camera.cy)

    def _border_click(self, bearing: float) -> tuple[float, float]:
        w = self.camera.width
        x = self.cfg.fov_margin_frac * w + abs(float(self.rng.normal(0.0, self._sigma_px)))
        u = x if bearing > 0 else w - x
        return self._jitter(u, self.camera.cy)

    def _path_click(self, pose: Pose, depth: np.ndarray) -> tuple[tuple[float, float], tuple[float, float, float] | None, str]:
        """Click toward the detour point or along the path to the target; see the module docstring."""
        st, cam = self.state, self.camera
        if st.detour is not None:
            dx, dy = st.detour
            aim = (dx, dy, self.cfg.click_height_m)
            p = cam.project_point(pose, aim)
            if p is not None and self.grid.segment_is_free((pose.x, pose.y), st.detour) and self._in_fov(p[0]):
                u, v, _ = p
                return self._jitter(u, v), aim, "detour"
            st.detour = None  # lost sight of it: back to the target
        chain = self._chain(pose)
        visible = self._visible_prefix(pose, chain)
        if len(visible):
            pts = np.column_stack([visible, np.full(len(visible), self.cfg.click_height_m)])
            pr = cam.project(pose, pts)
            dist = np.hypot(visible[:, 0] - pose.x, visible[:, 1] - pose.y)
            ok = pr.in_front & (pr.depth >= self._d_min) & (dist <= self.cfg.max_click_m)
            ok &= np.abs(pr.u - cam.cx) <= cam.cx - self.cfg.fov_margin_frac * cam.width
            for k in np.flatnonzero(ok)[::-1][:8]:  # farthest first; a few tries if the renderer sees it occluded
                u, v, z = float(pr.u[k]), float(pr.v[k]), float(pr.depth[k])
                if self._depth_agrees(depth, u, v, z):
                    aim = (float(visible[k, 0]), float(visible[k, 1]), self.cfg.click_height_m)
                    return self._jitter(u, v), aim, "path"
        # Nothing far enough in view: steer by the path's direction about a metre ahead. When that is straight
        # ahead (the path bends soon after), a person still clicks "over there": just above the 0.6 H line,
        # so the click means "forward"; otherwise a click near the border turns toward the path.
        steer = self._steer_point(pose, chain, visible)
        bearing = self._bearing(pose, steer)
        half_band = math.atan2(DET_TURN_BAND * cam.width, cam.fx) * 0.8
        if abs(bearing) <= half_band:
            aim = (steer[0], steer[1], self.cfg.click_height_m)
            return self._jitter(cam.bearing_to_u(bearing), DET_FORWARD_ROW * cam.height - 2.0), aim, "path"
        return self._border_click(bearing), None, "turn_to_target"

    def _steer_point(self, pose: Pose, chain: np.ndarray, visible: np.ndarray, ahead_m: float = 1.0) -> tuple[float, float]:
        """Where the path heads: its farthest point in sight if that is at least 0.3 m away, else the path
        point about `ahead_m` from the agent (the target itself when the path is shorter)."""
        assert self.target is not None
        if len(visible) and math.dist((pose.x, pose.y), (float(visible[-1, 0]), float(visible[-1, 1]))) >= 0.3:
            return float(visible[-1, 0]), float(visible[-1, 1])
        if len(chain) == 0:
            return self.target.xy
        d = np.hypot(chain[:, 0] - pose.x, chain[:, 1] - pose.y)
        far = np.flatnonzero(d >= ahead_m)
        k = int(far[0]) if len(far) else len(chain) - 1
        return float(chain[k, 0]), float(chain[k, 1])

    def _in_fov(self, u: float) -> bool:
        margin = self.cfg.fov_margin_frac * self.camera.width
        return margin <= u <= self.camera.width - margin

    def _depth_agrees(self, depth: np.ndarray, u: float, v: float, planar: float) -> bool:
        """The renderer sees nothing clearly nearer than the point at its pixel (3x3 median)."""
        h, w = depth.shape[:2]
        sx, sy = w / self.camera.width, h / self.camera.height
        i, j = int(min(max(v * sy, 0), h - 1)), int(min(max(u * sx, 0), w - 1))
        patch = depth[max(i - 1, 0):i + 2, max(j - 1, 0):j + 2]
        seen = float(np.median(patch))
        return seen >= min(planar, 9.5) * 0.9 - 0.15

    @staticmethod
    def _bearing(pose: Pose, xy: tuple[float, float]) -> float:
        return wrap_angle(math.atan2(xy[1] - pose.y, xy[0] - pose.x) - pose.yaw)

    # --- actions -----------------------------------------------------------------------------------------
    def _forward_ok(self, pose: Pose) -> bool:
        return not apply_action(self.grid, pose, Action.MOVE_FORWARD).collided

    def _act(self, pose: Pose, det: Action | None, click: tuple[int, int], depth: np.ndarray) -> Action:
        """The rule's action, unless a person would add an avoidance move: when the rule gives no move (the
        depth window is blocked) or its forward move would touch the inflated obstacle, turn toward the freer
        side until a forward step is clear, then take that step before re-aiming at the click."""
        st = self.state
        if st.avoid_side != 0:
            if self._forward_ok(pose) and det_window_mean(depth) > DET_OBSTACLE_DEPTH_M:
                st.avoid_side, st.avoid_turns = 0, 0
                return Action.MOVE_FORWARD
            if st.avoid_turns < int(round(360 / TURN_STEP_DEG)):
                st.avoid_turns += 1
                return Action.TURN_LEFT if st.avoid_side > 0 else Action.TURN_RIGHT
            st.avoid_side, st.avoid_turns = 0, 0  # a full circle without a clear step: give up, re-plan
            self.target = None
        if det is not None and (det != Action.MOVE_FORWARD or self._forward_ok(pose)):
            return det
        st.avoid_side, st.avoid_turns = self._freer_side(pose, click), 1
        return Action.TURN_LEFT if st.avoid_side > 0 else Action.TURN_RIGHT

    def _freer_side(self, pose: Pose, click: tuple[int, int]) -> int:
        """+1 (left) or -1 (right): the side where fewer 15 deg turns give a collision-free forward step
        (ties: the longer free run ahead, then the click's side)."""
        click_side = 1 if click[0] < self.camera.cx else -1
        keys: dict[int, tuple[int, float, int]] = {}
        for side in (1, -1):
            for k in range(1, 13):
                p = Pose(pose.x, pose.y, wrap_angle(pose.yaw + side * k * _TURN))
                if self._forward_ok(p):
                    keys[side] = (k, -self._free_run(p), 0 if side == click_side else 1)
                    break
        if not keys:
            return click_side
        return min(keys, key=lambda side: keys[side])

    def _free_run(self, pose: Pose, max_m: float = 2.0) -> float:
        c, s = math.cos(pose.yaw), math.sin(pose.yaw)
        step = self.grid.cell
        d = 0.0
        while d < max_m and self.grid.is_free(pose.x + (d + step) * c, pose.y + (d + step) * s):
            d += step
        return d

    # --- targets -----------------------------------------------------------------------------------------
    def _snap(self, xy: tuple[float, float]) -> tuple[float, float]:
        i, j = self.grid.world_to_cell(*xy)
        ny, nx = self.grid.shape
        i, j = min(max(i, 0), ny - 1), min(max(j, 0), nx - 1)
        if self.grid.free[i, j]:
            return xy
        ni, nj = int(self._nearest_free[0][i, j]), int(self._nearest_free[1][i, j])
        return self.grid.cell_to_world(ni, nj)

    def _reached(self, pose: Pose, xy: tuple[float, float]) -> bool:
        return pose.distance_to(xy) <= self.cfg.reach_radius_m and self.grid.segment_is_free((pose.x, pose.y), xy)

    def _stuck(self, pose: Pose) -> bool:
        t = self.target
        assert t is not None
        value = self._field_at(t.field, pose)
        if value < t.best - 0.2:
            t.best, t.best_frame = value, self.state.frame
            return False
        return self.state.frame - t.best_frame > self.cfg.stuck_frames

    def _field_at(self, fld: np.ndarray, pose: Pose) -> float:
        i, j = self.grid.world_to_cell(pose.x, pose.y)
        return float(fld[i, j]) if self.grid.in_bounds(i, j) else math.inf

    def _room_of(self, xy: tuple[float, float]) -> int | None:
        for k, r in enumerate(self.house.rooms):
            if r.min[0] <= xy[0] <= r.max[0] and r.min[1] <= xy[1] <= r.max[1]:
                return k
        return None

    def _new_target(self, pose: Pose) -> None:
        cfg, rng = self.cfg, self.rng
        here = (pose.x, pose.y)
        from_here = comfort_field(self.grid, here, self._clearance, cfg.comfort_clearance_m)
        current_room = self._room_of(here)

        def reachable(xy: tuple[float, float], min_cost: float) -> bool:
            cost = self._field_at(from_here, Pose(xy[0], xy[1], 0.0))
            return math.isfinite(cost) and cost >= min_cost

        choice: tuple[tuple[float, float], str] | None = None
        r = rng.random()
        if r < cfg.p_room:
            rooms = [k for k in range(len(self.house.rooms))
                     if k != current_room and k not in self.state.visited_rooms and reachable(self._room_points[k], 1.0)]
            if not rooms:  # all seen: any other room
                rooms = [k for k in range(len(self.house.rooms)) if k != current_room and reachable(self._room_points[k], 1.0)]
            if rooms:
                cost = np.array([self._field_at(from_here, Pose(*self._room_points[k], 0.0)) for k in rooms])
                weight = 1.0 / (1.0 + cost)  # nearer unvisited rooms first, as people do, but not always
                k = rooms[int(rng.choice(len(rooms), p=weight / weight.sum()))]
                choice = (self._room_points[k], f"room:{self.house.rooms[k].name}")
        elif r < cfg.p_room + cfg.p_door:
            doors = [k for k in range(len(self._door_points)) if reachable(self._door_points[k], 2.0)]
            if doors:
                k = doors[int(rng.integers(len(doors)))]
                choice = (self._door_points[k], f"door:{k}")
        if choice is None:
            choice = (self._far_point(from_here), "far")
        xy, kind = choice
        fld = comfort_field(self.grid, xy, self._clearance, cfg.comfort_clearance_m)
        self.aim_at(xy, kind, fld, descent_pointers(fld), pose)

    def _far_point(self, from_here: np.ndarray) -> tuple[float, float]:
        """A random free point at least far_min_m (path cost) away, else the farthest of a few samples."""
        best, best_cost = None, -1.0
        for _ in range(24):
            xy = self.grid.sample_free(self.rng)
            cost = self._field_at(from_here, Pose(xy[0], xy[1], 0.0))
            if not math.isfinite(cost):
                continue
            if cost >= self.cfg.far_min_m:
                return self._snap(xy)
            if cost > best_cost:
                best, best_cost = xy, cost
        if best is None:
            i, j = self._free_cells[int(self.rng.integers(len(self._free_cells)))]
            return self.grid.cell_to_world(int(i), int(j))
        return self._snap(best)

    def _pick_detour(self, pose: Pose) -> tuple[float, float] | None:
        """A visible free point in view, 1.5-6 m away, preferably in another room (a look into a side room)."""
        cand: list[tuple[float, float]] = []
        other: list[tuple[float, float]] = []
        room = self._room_of((pose.x, pose.y))
        for _ in range(40):
            xy = self.grid.sample_free(self.rng)
            d = pose.distance_to(xy)
            if not (self.cfg.detour_min_m <= d <= self.cfg.detour_max_m):
                continue
            p = self.camera.project_point(pose, (xy[0], xy[1], self.cfg.click_height_m))
            if p is None or not self._in_fov(p[0]) or p[2] < self._d_min:
                continue
            if not self.grid.segment_is_free((pose.x, pose.y), xy):
                continue
            (other if self._room_of(xy) != room else cand).append(xy)
        pool = other or cand
        if not pool:
            return None
        xy = pool[int(self.rng.integers(len(pool)))]
        return float(xy[0]), float(xy[1])

    # --- path --------------------------------------------------------------------------------------------
    def _chain(self, pose: Pose) -> np.ndarray:
        """World points (N, 2) along the comfortable path from the agent toward the target, about max_click_m long."""
        t = self.target
        assert t is not None
        return path_ahead(self.grid, t.field, t.pointers, t.xy, pose, self.cfg.max_click_m * 1.5)

    def _visible_prefix(self, pose: Pose, chain: np.ndarray, near_m: float = 0.4) -> np.ndarray:
        return visible_prefix(self.grid, pose, chain, near_m)

    # --- places (landmarks) ------------------------------------------------------------------------------
    def _track_places(self, pose: Pose) -> Landmark | None:
        st = self.state
        here = (pose.x, pose.y)
        mark: Landmark | None = None
        for k, d in enumerate(self.house.doors):
            dist = math.dist(here, d.position)
            if dist <= 0.45 and k not in st.near_door:
                st.near_door.add(k)
                mark = Landmark("door", f"door:{k}", (float(d.position[0]), float(d.position[1])))
            elif dist > 1.0:
                st.near_door.discard(k)
        room = self._room_of(here)
        if room is not None and room != st.room:
            first_visit = room not in st.visited_rooms and st.room is not None
            st.visited_rooms.add(room)
            st.room = room
            if first_visit:
                r = self.house.rooms[room]
                mark = Landmark("room", r.name, here)
        return mark

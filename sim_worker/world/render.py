"""First-person RGB and metric depth from a house, with pybullet's renderers.

The house's static geometry is merged into one textured triangle mesh per (room, material): few draw calls,
texture coordinates in metres so that each texture repeats `Material.scale` times per metre instead of
stretching over a face, and decals ("picture", "books") mapped once onto each face. TinyRenderer's cost is
mostly pixels scanned per triangle, occluded or not, so rooms that cannot be seen are hidden before each
frame by 2D portal culling through the doorways (`visible_rooms`; exact: it changes no pixel).

Camera (NRNS / habitat defaults, REFERENCE.md section 1): 1.25 m above the floor, looking horizontally
along the pose's yaw, horizontal FOV 120 deg; pybullet takes the vertical FOV, computed from the aspect.
Depth is the z-buffer linearised to metres along the optical axis (habitat's convention), clipped to
DEPTH_MAX_M. The far plane lies beyond that clip so that far walls still show in RGB.

TinyRenderer (CPU, deterministic: the same house and pose give the same bits) is the default. EGL is
optional: its plugin calls exit() when it cannot start, so `probe_egl()` tries it in a subprocess first.

DEFAULT_RESOLUTION is 120x90: TinyRenderer's cost grows with the pixels scanned (floor, walls and ceiling fill
every one), and 120x90 is the largest 4:3 size that meets the per-step render target (bench/bench_render.py, its
figures in README "Measured"); FeudalNav's networks resize it to their own input size. Any size up to 640x480
can be asked for (goal images and README pictures included); demonstrations are recorded at 160x120
(sim_worker.demos.record.DEMO_RESOLUTION).
"""

from __future__ import annotations

import functools
import importlib.util
import math
import shutil
import subprocess
import sys
import tempfile
import textwrap
import threading
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pybullet

from services.nav_types import CAMERA_HEIGHT_M, DEPTH_MAX_M, HFOV_DEG, Observation, Pose
from sim_worker.house.schema import House, HouseObject, Material
from sim_worker.house.textures import default_texture_dir, texture_file

NEAR_M = 0.05
FAR_M = 30.0  # RGB keeps far geometry; depth is clipped at DEPTH_MAX_M
DEFAULT_RESOLUTION = (120, 90)  # (width, height); see the module docstring for the measurement
MAX_RESOLUTION = (640, 480)
RENDERERS = ("tiny", "egl")
DECAL_KINDS = ("picture", "books")
_EYE_NUDGE_M = ((3.1e-6, 1.7e-6), (-2.3e-5, 4.1e-5), (7.3e-4, -5.9e-4))  # see view_matrix
_UV_OFFSET = 64.0  # TinyRenderer wraps uv with modf, which misbehaves below 0: keep uvs positive
_LIGHT = dict(lightDirection=[0.45, 0.3, 1.0], lightColor=[1.0, 1.0, 1.0], lightAmbientCoeff=0.72,
              lightDiffuseCoeff=0.34, lightSpecularCoeff=0.0, shadow=0)
_BUILD_LOCK = threading.Lock()  # texture files are shared between renderers; build them one at a time


def vertical_fov_deg(width: int, height: int, hfov_deg: float = HFOV_DEG) -> float:
    """Vertical FOV giving `hfov_deg` horizontally at this aspect (square pixels)."""
    return math.degrees(2.0 * math.atan(math.tan(math.radians(hfov_deg) / 2.0) * height / width))


def linearize_depth(buffer: np.ndarray, near: float = NEAR_M, far: float = FAR_M) -> np.ndarray:
    """pybullet's non-linear depth buffer in [0, 1] -> metres along the optical axis."""
    d = np.asarray(buffer, dtype=np.float64)
    return (far * near / (far - (far - near) * d)).astype(np.float32)


# --- geometry -------------------------------------------------------------------------------------------------


@dataclass
class _Mesh:
    vertices: list[list[float]] = field(default_factory=list)
    normals: list[list[float]] = field(default_factory=list)
    uvs: list[list[float]] = field(default_factory=list)
    indices: list[int] = field(default_factory=list)

    def quad(self, corners: np.ndarray, normal: np.ndarray, uv: np.ndarray) -> None:
        """Corners (4, 3) counter-clockwise seen from the side the normal points to.

        Faces stay whole: tiles would put vertices on grid lines where a camera can stand exactly in their
        plane, which TinyRenderer's near-plane clipping turns into NaN depth, for little time saved.
        """
        base = len(self.vertices)
        self.vertices += corners.tolist()
        self.normals += [normal.tolist()] * 4
        self.uvs += (uv + _UV_OFFSET).tolist()
        self.indices += [base, base + 1, base + 2, base, base + 2, base + 3]

    @property
    def triangles(self) -> int:
        return len(self.indices) // 3


def _face_uv(corners: np.ndarray, normal: np.ndarray, material: Material) -> np.ndarray:
    """Texture coordinates of a quad: metres anchored to the world (tiled) or 0..1 (decals)."""
    if abs(normal[2]) > 0.5:  # horizontal face: world x, y
        u, v = corners[:, 0], corners[:, 1] * (1.0 if normal[2] > 0 else -1.0)
    else:  # vertical face: along the face to the viewer's right, and up
        t = np.array([-normal[1], normal[0], 0.0])
        u, v = corners @ t, corners[:, 2]
    if material.kind in DECAL_KINDS:
        u = (u - u.min()) / max(u.max() - u.min(), 1e-9)
        v = 1.0 - (v - v.min()) / max(v.max() - v.min(), 1e-9)  # image row 0 is the top of the face
        return np.stack([u, v], axis=1)
    return np.stack([u, v], axis=1) * material.scale


_BOX_FACES = {  # face name: (local normal, 4 corner signs CCW seen from outside)
    "front": ((1, 0, 0), [(1, -1, -1), (1, 1, -1), (1, 1, 1), (1, -1, 1)]),
    "back": ((-1, 0, 0), [(-1, 1, -1), (-1, -1, -1), (-1, -1, 1), (-1, 1, 1)]),
    "left": ((0, 1, 0), [(1, 1, -1), (-1, 1, -1), (-1, 1, 1), (1, 1, 1)]),
    "right": ((0, -1, 0), [(-1, -1, -1), (1, -1, -1), (1, -1, 1), (-1, -1, 1)]),
    "top": ((0, 0, 1), [(-1, -1, 1), (1, -1, 1), (1, 1, 1), (-1, 1, 1)]),
    "bottom": ((0, 0, -1), [(-1, 1, -1), (1, 1, -1), (1, -1, -1), (-1, -1, -1)]),
}


def _containing_rooms(house: House, x: float, y: float, eps: float = 1e-6) -> frozenset[int]:
    return frozenset(i for i, r in enumerate(house.rooms)
                     if r.min[0] - eps <= x <= r.max[0] + eps and r.min[1] - eps <= y <= r.max[1] + eps)


class _SceneMeshes:
    """Meshes of a whole house, one per (room group, material).

    A room group is the set of rooms that contain a piece's centre: one room for nearly everything, two
    for door frames on a shared wall line, none for anything outside every room (always drawn).
    """

    def __init__(self, house: House) -> None:
        self.house = house
        self.meshes: dict[tuple[frozenset[int], str], _Mesh] = {}
        self.group: frozenset[int] = frozenset()

    def _mesh(self, material: str) -> _Mesh:
        return self.meshes.setdefault((self.group, material), _Mesh())

    def _add(self, material: str, corners: np.ndarray, normal: np.ndarray) -> None:
        self._mesh(material).quad(corners, normal, _face_uv(corners, normal, self.house.materials[material]))

    def box(self, centre: tuple[float, float], z0: float, size: tuple[float, float, float], yaw: float, material: str,
            faces: dict[str, str], skip: set[str]) -> None:
        c, s = math.cos(yaw), math.sin(yaw)
        rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        half = np.array(size) / 2.0
        origin = np.array([centre[0], centre[1], z0 + half[2]])
        for name, (normal, signs) in _BOX_FACES.items():
            if name in skip:
                continue
            corners = (np.array(signs, float) * half) @ rot.T + origin
            self._add(faces.get(name, material), corners, rot @ np.array(normal, float))

    def cylinder(self, centre: tuple[float, float], z0: float, diameter: float, height: float, material: str,
                 sides: int = 12) -> None:
        r = diameter / 2.0
        a = np.linspace(0.0, 2 * np.pi, sides + 1)
        ring = np.stack([centre[0] + r * np.cos(a), centre[1] + r * np.sin(a)], axis=1)
        mat = self.house.materials[material]
        mesh = self._mesh(material)
        for k in range(sides):
            p0, p1 = ring[k], ring[k + 1]
            corners = np.array([[*p0, z0], [*p1, z0], [*p1, z0 + height], [*p0, z0 + height]])
            mid = (a[k] + a[k + 1]) / 2
            normal = np.array([math.cos(mid), math.sin(mid), 0.0])
            uv = np.stack([np.array([a[k], a[k + 1], a[k + 1], a[k]]) * r, corners[:, 2]], axis=1)
            mesh.quad(corners, normal, uv if mat.kind in DECAL_KINDS else uv * mat.scale)
        # top cap as a fan of quads (two ring points + centre twice), keeping one primitive type
        top = z0 + height
        for k in range(0, sides, 2):
            pts = [centre, ring[k], ring[k + 1], ring[k + 2]]
            corners = np.array([[p[0], p[1], top] for p in pts])
            self._add(material, corners, np.array([0.0, 0.0, 1.0]))

    def build(self) -> dict[tuple[frozenset[int], str], _Mesh]:
        h = self.house
        for i, r in enumerate(h.rooms):
            self.group = frozenset([i])
            x0, y0, x1, y1 = r.min[0], r.min[1], r.max[0], r.max[1]
            floor = np.array([[x0, y0, 0.0], [x1, y0, 0.0], [x1, y1, 0.0], [x0, y1, 0.0]])
            self._add(r.floor, floor, np.array([0.0, 0.0, 1.0]))
            ceil = np.array([[x0, y1, h.wall_height], [x1, y1, h.wall_height], [x1, y0, h.wall_height], [x0, y0, h.wall_height]])
            self._add(r.ceiling, ceil, np.array([0.0, 0.0, -1.0]))
        for w in h.walls:
            height = w.height if w.height is not None else h.wall_height
            skip = {"bottom"} | ({"top"} if height >= h.wall_height - 1e-6 else set())
            mid = ((w.start[0] + w.end[0]) / 2, (w.start[1] + w.end[1]) / 2)
            self.group = _containing_rooms(h, *mid)
            yaw = math.atan2(w.end[1] - w.start[1], w.end[0] - w.start[0])
            self.box(mid, 0.0, (w.length, w.thickness, height), yaw, w.material, {}, skip)
        for o in h.objects:
            self.object(o)
        return self.meshes

    def object(self, o: HouseObject) -> None:
        self.group = _containing_rooms(self.house, o.position[0], o.position[1])
        skip = {"bottom"} if o.position[2] <= 1e-3 else set()
        if o.position[2] + o.size[2] >= self.house.wall_height - 1e-6:
            skip.add("top")
        if o.kind == "cylinder":
            self.cylinder((o.position[0], o.position[1]), o.position[2], o.size[0], o.size[2], o.material)
        else:
            self.box((o.position[0], o.position[1]), o.position[2], tuple(o.size), o.yaw, o.material, o.faces_material, skip)


# --- portal culling -------------------------------------------------------------------------------------------

_PORTAL_MARGIN_M = 0.1  # doorway widened on both sides, so that culling stays conservative
_WEDGE_MARGIN_RAD = math.radians(4.0)
_NEAR_ROOM_M = 0.2  # a camera this close to a room counts as inside it (door gaps, shared wall lines)


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def doors_connect_rooms(house: House) -> bool:
    """Whether the rooms form one graph through `house.doors` (each naming its two rooms)."""
    index = {r.name: i for i, r in enumerate(house.rooms)}
    parent = list(range(len(house.rooms)))

    def find(i: int) -> int:
        while parent[i] != i:
            i = parent[i]
        return i

    for d in house.doors:
        ids = [index[n] for n in d.rooms if n in index]
        if len(ids) == 2:
            parent[find(ids[0])] = find(ids[1])
    return len({find(i) for i in range(len(house.rooms))}) == 1


def visible_rooms(house: House, pose: Pose, hfov_deg: float = HFOV_DEG) -> set[int] | None:
    """Indices of the rooms that can appear in the view, or None when every room must be drawn.

    2D portal culling: the camera's rooms, then rooms seen through doorways (`house.doors`, with their
    `rooms`) whose angular interval overlaps the view wedge, narrowed portal by portal. Conservative: a
    room it leaves out cannot contribute a pixel, provided every opening between rooms is listed in `doors`.
    """
    start = _containing_rooms(house, pose.x, pose.y, eps=_NEAR_ROOM_M)
    if not start:
        return None
    index = {r.name: i for i, r in enumerate(house.rooms)}
    doors_of: dict[int, list[tuple[int, int]]] = {}
    for k, d in enumerate(house.doors):
        ids = [index[n] for n in d.rooms if n in index]
        if len(ids) != 2:
            continue
        doors_of.setdefault(ids[0], []).append((k, ids[1]))
        doors_of.setdefault(ids[1], []).append((k, ids[0]))
    half = math.radians(hfov_deg) / 2 + _WEDGE_MARGIN_RAD
    seen = set(start)

    def door_interval(k: int) -> tuple[float, float] | None:
        d = house.doors[k]
        c, sn = math.cos(d.yaw), math.sin(d.yaw)
        h = d.width / 2 + _PORTAL_MARGIN_M
        ends = [(d.position[0] + c * h, d.position[1] + sn * h), (d.position[0] - c * h, d.position[1] - sn * h)]
        # a camera at the doorway itself sees through it in every direction
        ax, ay = ends[0][0] - pose.x, ends[0][1] - pose.y
        bx, by = ends[1][0] - pose.x, ends[1][1] - pose.y
        seg_len2 = (bx - ax) ** 2 + (by - ay) ** 2
        t = max(0.0, min(1.0, -(ax * (bx - ax) + ay * (by - ay)) / seg_len2))
        if math.hypot(ax + t * (bx - ax), ay + t * (by - ay)) < 0.3:
            return (-math.pi, math.pi)
        a = _wrap(math.atan2(ay, ax) - pose.yaw)
        b = _wrap(math.atan2(by, bx) - pose.yaw)
        lo, hi = min(a, b), max(a, b)
        return None if hi - lo > math.pi else (lo, hi)

    def visit(room: int, lo: float, hi: float, via: int | None, depth: int) -> None:
        if depth > 8:
            return
        for k, other in doors_of.get(room, []):
            if k == via:
                continue
            iv = door_interval(k)
            if iv is None:
                continue
            nlo, nhi = max(lo, iv[0]), min(hi, iv[1])
            if nlo < nhi:
                seen.add(other)
                visit(other, nlo, nhi, k, depth + 1)

    for room in start:
        visit(room, -half, half, None, 0)
    return seen


# --- EGL probe ---------------------------------------------------------------------------------------------------

_EGL_PROBE = textwrap.dedent(
    """
    import importlib.util, pybullet
    cid = pybullet.connect(pybullet.DIRECT)
    spec = importlib.util.find_spec("eglRenderer")
    if spec is None or spec.origin is None:
        raise SystemExit(3)
    if pybullet.loadPlugin(spec.origin, "_eglRendererPlugin", physicsClientId=cid) < 0:
        raise SystemExit(4)
    img = pybullet.getCameraImage(16, 16, renderer=pybullet.ER_BULLET_HARDWARE_OPENGL, physicsClientId=cid)
    assert img[0] == 16 and img[1] == 16
    print("egl-ok")
    """
)


@functools.cache
def probe_egl(timeout_s: float = 60.0) -> bool:
    """Whether pybullet's EGL renderer starts here, tried in a subprocess (the plugin exit()s on failure)."""
    try:
        res = subprocess.run([sys.executable, "-c", _EGL_PROBE], capture_output=True, text=True, timeout=timeout_s)
    except (OSError, subprocess.TimeoutExpired):
        return False
    return res.returncode == 0 and "egl-ok" in res.stdout


# --- the renderer -----------------------------------------------------------------------------------------------


def check_camera(width: int, height: int, renderer: str) -> None:
    """ValueError naming what is wrong with a camera's resolution or renderer name (before anything is built)."""
    if renderer not in RENDERERS:
        raise ValueError(f"renderer must be one of {list(RENDERERS)}, got {renderer!r}")
    if not (isinstance(width, int) and isinstance(height, int)) or not (
        8 <= width <= MAX_RESOLUTION[0] and 8 <= height <= MAX_RESOLUTION[1]
    ):
        raise ValueError(f"resolution must be integers within 8x8 .. {MAX_RESOLUTION[0]}x{MAX_RESOLUTION[1]}, got {width}x{height}")


class HouseRenderer:
    """A house built in its own pybullet DIRECT client; render(pose) gives one RGB-D Observation.

    Several renderers may live in one process (each has its own client id); use one per thread. With
    `culling` (TinyRenderer only) rooms hidden behind walls are not drawn; see `visible_rooms`. The client
    holds visual geometry only: pybullet draws collision-only bodies as white boxes in TinyRenderer, and
    motion and collisions are computed on the navigation grid anyway.
    """

    def __init__(
        self,
        house: House,
        width: int = DEFAULT_RESOLUTION[0],
        height: int = DEFAULT_RESOLUTION[1],
        renderer: str = "tiny",
        texture_dir: Path | None = None,
        culling: bool = True,
    ) -> None:
        check_camera(width, height, renderer)
        if renderer == "egl" and not probe_egl():
            raise RuntimeError("renderer 'egl' is not available here: pybullet's EGL plugin failed to start "
                               "(probe_egl() is False); use renderer='tiny'")
        self.house = house
        self.width, self.height = width, height
        self.renderer = renderer
        # zero alpha hides a body only in TinyRenderer; EGL draws everything. A house whose rooms the listed
        # doors do not connect has openings culling would not know of: draw it whole.
        self.culling = culling and renderer == "tiny" and doors_connect_rooms(house)
        self._texture_dir = Path(texture_dir) if texture_dir is not None else default_texture_dir()
        self._obj_dir: Path | None = None
        self._client = pybullet.connect(pybullet.DIRECT)
        if self._client < 0:
            raise RuntimeError("could not open a pybullet DIRECT client")
        try:
            if renderer == "egl":
                spec = importlib.util.find_spec("eglRenderer")
                if spec is None or spec.origin is None or pybullet.loadPlugin(
                        spec.origin, "_eglRendererPlugin", physicsClientId=self._client) < 0:
                    raise RuntimeError("renderer 'egl': the EGL plugin did not load in this process")
            self.triangles = self._build()
        except BaseException:
            self.close()
            raise
        aspect = width / height
        self._proj = pybullet.computeProjectionMatrixFOV(vertical_fov_deg(width, height), aspect, NEAR_M, FAR_M)
        self._flag = pybullet.ER_TINY_RENDERER if renderer == "tiny" else pybullet.ER_BULLET_HARDWARE_OPENGL

    @property
    def client_id(self) -> int:
        return self._client

    def _build(self) -> int:
        cid = self._client
        meshes = _SceneMeshes(self.house).build()
        with _BUILD_LOCK:
            files = {name: texture_file(self.house.materials[name], self._texture_dir) for _, name in meshes}
        textures: dict[str, int] = {}
        self._bodies: list[tuple[int, frozenset[int]]] = []
        triangles = 0
        # TinyRenderer depth-tests before shading: drawing what is usually in front first (furniture, then
        # walls, then floors and ceilings) saves shading pixels that get covered later
        h = self.house
        rank = {m: 1 for m in (w.material for w in h.walls)}
        rank.update({r.floor: 2 for r in h.rooms})
        rank.update({r.ceiling: 3 for r in h.rooms})
        for group, name in sorted(meshes, key=lambda k: (rank.get(k[1], 0), sorted(k[0]), k[1])):
            mesh = meshes[(group, name)]
            if self.renderer == "egl":
                # the EGL plugin cannot take meshes given as vertex lists (it crashes): hand it OBJ files
                vs = pybullet.createVisualShape(pybullet.GEOM_MESH, fileName=str(self._write_obj(mesh, len(self._bodies))),
                                                physicsClientId=cid)
            else:
                vs = pybullet.createVisualShape(pybullet.GEOM_MESH, vertices=mesh.vertices, indices=mesh.indices,
                                                uvs=mesh.uvs, normals=mesh.normals, physicsClientId=cid)
            if vs < 0:
                raise RuntimeError(f"pybullet refused the mesh of material {name!r} ({mesh.triangles} triangles)")
            body = pybullet.createMultiBody(baseMass=0, baseVisualShapeIndex=vs, physicsClientId=cid)
            if name not in textures:
                textures[name] = pybullet.loadTexture(str(files[name]), physicsClientId=cid)
                if textures[name] < 0:
                    raise RuntimeError(f"pybullet could not load texture {files[name]}")
            pybullet.changeVisualShape(body, -1, textureUniqueId=textures[name], rgbaColor=[1, 1, 1, 1], physicsClientId=cid)
            self._bodies.append((body, group))
            triangles += mesh.triangles
        self._shown = [True] * len(self._bodies)
        return triangles

    def _write_obj(self, mesh: _Mesh, k: int) -> Path:
        if self._obj_dir is None:
            self._obj_dir = Path(tempfile.mkdtemp(prefix="feudalnav-meshes-"))
        lines = [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in mesh.vertices]
        lines += [f"vt {u:.6f} {v:.6f}" for u, v in mesh.uvs]
        lines += [f"vn {x:.6f} {y:.6f} {z:.6f}" for x, y, z in mesh.normals]
        idx = mesh.indices
        lines += ["f " + " ".join(f"{i + 1}/{i + 1}/{i + 1}" for i in idx[t : t + 3]) for t in range(0, len(idx), 3)]
        path = self._obj_dir / f"mesh_{k:04d}.obj"
        path.write_text("\n".join(lines) + "\n")
        return path

    def _cull(self, pose: Pose) -> None:
        """Hide the bodies of rooms that cannot be seen (TinyRenderer skips zero-alpha bodies)."""
        rooms = visible_rooms(self.house, pose) if self.culling else None
        for k, (body, group) in enumerate(self._bodies):
            show = rooms is None or not group or not rooms.isdisjoint(group)
            if show != self._shown[k]:
                pybullet.changeVisualShape(body, -1, rgbaColor=[1, 1, 1, 1 if show else 0], physicsClientId=self._client)
                self._shown[k] = show

    def view_matrix(self, pose: Pose, nudge: int = 0) -> list[float]:
        # TinyRenderer's near-plane clipping yields NaN when a vertex lies exactly in the camera's plane,
        # which happens for axis-aligned views from round coordinates: shift the eye by a few micrometres
        x = pose.x + _EYE_NUDGE_M[nudge][0]
        y = pose.y + _EYE_NUDGE_M[nudge][1]
        eye = [x, y, CAMERA_HEIGHT_M]
        target = [x + math.cos(pose.yaw), y + math.sin(pose.yaw), CAMERA_HEIGHT_M]
        return list(pybullet.computeViewMatrix(eye, target, [0.0, 0.0, 1.0]))

    def render(self, pose: Pose) -> Observation:
        """RGB uint8 (H, W, 3) and depth float32 metres (H, W), clipped to DEPTH_MAX_M, seen from `pose`."""
        if self._client is None:
            raise RuntimeError("renderer is closed")
        if not all(math.isfinite(v) for v in (pose.x, pose.y, pose.yaw)):
            raise ValueError(f"pose must be finite, got {pose}")
        self._cull(pose)
        for nudge in range(len(_EYE_NUDGE_M)):
            _, _, rgba, depth, _ = pybullet.getCameraImage(
                self.width, self.height, self.view_matrix(pose, nudge), self._proj, renderer=self._flag,
                flags=pybullet.ER_NO_SEGMENTATION_MASK, physicsClientId=self._client, **_LIGHT)
            metres = np.minimum(linearize_depth(np.asarray(depth).reshape(self.height, self.width)), np.float32(DEPTH_MAX_M))
            if not np.isnan(metres).any():
                break
        else:
            raise RuntimeError(f"renderer produced NaN depth at {pose} (is the camera inside a wall?)")
        rgb = np.ascontiguousarray(np.asarray(rgba, dtype=np.uint8).reshape(self.height, self.width, 4)[:, :, :3])
        return Observation(rgb=rgb, depth=metres)

    def close(self) -> None:
        if self._client is not None:
            pybullet.disconnect(self._client)
            self._client = None  # type: ignore[assignment]
        if getattr(self, "_obj_dir", None) is not None:
            shutil.rmtree(self._obj_dir, ignore_errors=True)
            self._obj_dir = None

    def __enter__(self) -> "HouseRenderer":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:
            pass

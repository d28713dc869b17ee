"""First-person rendering: determinism, metric depth, camera intrinsics, culling, resolutions."""

from __future__ import annotations

import math
import threading
from pathlib import Path

import numpy as np
import pytest

from services.nav_types import DEPTH_MAX_M, Pose
from sim_worker.world import render as render_mod
from sim_worker.house.schema import House, HouseObject, Material, Room, Wall
from sim_worker.house.splits import house_for
from sim_worker.world.render import (
    CAMERA_HEIGHT_M,
    DEFAULT_RESOLUTION,
    HFOV_DEG,
    HouseRenderer,
    doors_connect_rooms,
    linearize_depth,
    probe_egl,
    vertical_fov_deg,
    visible_rooms,
)

WALL_T = 0.1


def _box_house(length: float, width: float, objects: list[HouseObject] | None = None) -> House:
    """One room [0, length] x [0, width] closed by walls centred on its edges."""
    mats = {
        "floor": Material(kind="wood", color=[0.6, 0.4, 0.2], seed=1),
        "ceiling": Material(kind="paint", color=[0.9, 0.9, 0.9], seed=2),
        "wall": Material(kind="wallpaper", color=[0.8, 0.8, 0.7], accent=[0.3, 0.3, 0.5], seed=3),
        "box": Material(kind="fabric", color=[0.2, 0.3, 0.6], seed=4),
    }
    corners = [(0, 0), (length, 0), (length, width), (0, width)]
    walls = [Wall(start=list(corners[k]), end=list(corners[(k + 1) % 4]), thickness=WALL_T, material="wall") for k in range(4)]
    room = Room(name="hall", min=[0, 0], max=[length, width], floor="floor", ceiling="ceiling")
    return House(name="box", wall_height=2.6, materials=mats, rooms=[room], walls=walls, objects=objects or [])


@pytest.fixture(scope="module")
def texdir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("textures")


def test_vertical_fov_from_aspect() -> None:
    v = vertical_fov_deg(640, 480)
    assert math.isclose(math.tan(math.radians(v) / 2), math.tan(math.radians(HFOV_DEG) / 2) * 0.75, rel_tol=1e-9)
    assert math.isclose(vertical_fov_deg(100, 100), HFOV_DEG)
    near, far = render_mod.NEAR_M, render_mod.FAR_M
    assert np.allclose(linearize_depth(np.array([0.0, 1.0])), [near, far])


def test_depth_is_metric_facing_a_wall(texdir: Path) -> None:
    house = _box_house(8.0, 4.0)
    with HouseRenderer(house, 160, 120, texture_dir=texdir) as r:
        for x, expected in ((2.0, 8.0 - WALL_T / 2 - 2.0), (6.0, 8.0 - WALL_T / 2 - 6.0), (7.2, 8.0 - WALL_T / 2 - 7.2)):
            obs = r.render(Pose(x, 2.0, 0.0))
            centre = obs.depth[59:61, 79:81]
            assert np.abs(centre - expected).max() < 0.02, (x, centre, expected)
            assert obs.depth.dtype == np.float32 and obs.rgb.dtype == np.uint8


def test_depth_clipped_at_10_m_while_rgb_still_sees_far_walls(texdir: Path) -> None:
    house = _box_house(20.0, 3.0)
    with HouseRenderer(house, 160, 120, texture_dir=texdir) as r:
        obs = r.render(Pose(1.0, 1.5, 0.0))
    assert obs.depth.max() == np.float32(DEPTH_MAX_M)
    assert np.all(obs.depth[55:65, 75:85] == np.float32(DEPTH_MAX_M))
    assert obs.depth.min() > 0.3
    far_patch = obs.rgb[55:65, 75:85].astype(int)
    assert far_patch.std() > 0 or far_patch.mean() < 250  # the far wall is drawn, not left as background


def test_back_projected_depth_lies_on_the_room(texdir: Path) -> None:
    """Every pixel of the middle row lands on a wall, every bottom pixel on the floor: FOV and depth agree."""
    length, width, x, y = 8.0, 4.0, 2.0, 2.0
    W, H = 320, 240
    with HouseRenderer(_box_house(length, width), W, H, texture_dir=texdir) as r:
        d = r.render(Pose(x, y, 0.0)).depth.astype(float)
    tan_h = math.tan(math.radians(HFOV_DEG) / 2)
    tan_v = math.tan(math.radians(vertical_fov_deg(W, H)) / 2)
    u = (np.arange(W) + 0.5) / W * 2 - 1
    v = 1 - (np.arange(H) + 0.5) / H * 2
    row = H // 2
    px = x + d[row]
    py = y - d[row] * u * tan_h  # image right is world -y when looking along +x
    on_wall = np.minimum.reduce([np.abs(px - (length - WALL_T / 2)), np.abs(py - WALL_T / 2), np.abs(py - (width - WALL_T / 2))])
    assert np.percentile(on_wall, 98) < 0.05, on_wall.max()
    bottom = d[-5:]
    z = CAMERA_HEIGHT_M + bottom * v[-5:, None] * tan_v
    assert np.abs(z).max() < 0.03
    top = d[:3]
    z_top = CAMERA_HEIGHT_M + top * v[:3, None] * tan_v
    assert np.abs(z_top - 2.6).max() < 0.03


def test_objects_show_in_depth(texdir: Path) -> None:
    box = HouseObject(name="crate", position=[4.0, 2.0, 0.0], size=[0.5, 0.8, 2.0], material="box")
    with HouseRenderer(_box_house(8.0, 4.0, [box]), 160, 120, texture_dir=texdir) as r:
        obs = r.render(Pose(2.0, 2.0, 0.0))
    assert abs(float(obs.depth[60, 80]) - (4.0 - 0.25 - 2.0)) < 0.02
    blue = obs.rgb[60, 80].astype(int)
    assert blue[2] > blue[0]  # the fabric's colour, not the wall's


def test_render_is_bit_exact(texdir: Path) -> None:
    house = house_for("test_000")
    room = house.rooms[0]
    pose = Pose((room.min[0] + room.max[0]) / 2, (room.min[1] + room.max[1]) / 2, 0.7)
    with HouseRenderer(house, texture_dir=texdir) as a, HouseRenderer(house, texture_dir=texdir) as b:
        assert a.client_id != b.client_id
        o1, o2, o3 = a.render(pose), a.render(pose), b.render(pose)
        a.render(Pose(pose.x, pose.y, 2.0))
        o4 = a.render(pose)
    for o in (o2, o3, o4):
        assert np.array_equal(o1.rgb, o.rgb) and np.array_equal(o1.depth, o.depth)
    assert o1.rgb.std() > 10  # textured, furnished: not a flat picture


def test_renderers_in_threads_match_sequential(texdir: Path) -> None:
    house = house_for("test_001")
    room = house.rooms[1]
    poses = [Pose((room.min[0] + room.max[0]) / 2, (room.min[1] + room.max[1]) / 2, 0.5 * k) for k in range(4)]
    with HouseRenderer(house, 96, 72, texture_dir=texdir) as r:
        expected = [r.render(p).rgb for p in poses]
    results: dict[int, list[np.ndarray]] = {}

    def work(k: int) -> None:
        with HouseRenderer(house, 96, 72, texture_dir=texdir) as r:
            results[k] = [r.render(p).rgb for p in poses]

    threads = [threading.Thread(target=work, args=(k,)) for k in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for k in range(2):
        assert all(np.array_equal(a, b) for a, b in zip(expected, results[k]))


def test_portal_culling_changes_no_pixel(texdir: Path) -> None:
    house = house_for("test_002")
    rng = np.random.default_rng(5)
    with HouseRenderer(house, 96, 72, texture_dir=texdir) as culled, HouseRenderer(house, 96, 72, texture_dir=texdir, culling=False) as full:
        hidden = 0
        for _ in range(16):
            room = house.rooms[int(rng.integers(len(house.rooms)))]
            pose = Pose(float(rng.uniform(room.min[0] + 0.2, room.max[0] - 0.2)), float(rng.uniform(room.min[1] + 0.2, room.max[1] - 0.2)),
                        float(rng.uniform(0, 2 * math.pi)))
            seen = visible_rooms(house, pose)
            assert seen is not None and len(seen) >= 1
            hidden += len(house.rooms) - len(seen)
            a, b = culled.render(pose), full.render(pose)
            assert np.array_equal(a.rgb, b.rgb) and np.array_equal(a.depth, b.depth), pose
        assert hidden > 16  # culling actually hides rooms
    outside = Pose(-50.0, -50.0, 0.0)
    assert visible_rooms(house, outside) is None
    assert culled.culling and not full.culling
    no_doors = house.model_copy(update={"doors": []})  # openings nobody listed: culling must switch itself off
    assert not doors_connect_rooms(no_doors)
    with HouseRenderer(no_doors, 32, 24, texture_dir=texdir) as r:
        assert not r.culling


@pytest.mark.parametrize("size", [DEFAULT_RESOLUTION, (320, 240), (200, 100), (640, 480)])
def test_resolutions(size: tuple[int, int], texdir: Path) -> None:
    w, h = size
    with HouseRenderer(_box_house(6.0, 4.0), w, h, texture_dir=texdir) as r:
        obs = r.render(Pose(1.0, 2.0, 0.3))
    assert obs.rgb.shape == (h, w, 3) and obs.depth.shape == (h, w)
    assert obs.rgb.dtype == np.uint8 and obs.depth.dtype == np.float32
    assert 0.0 < obs.depth.min() and obs.depth.max() <= DEPTH_MAX_M


def test_bad_arguments(texdir: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    house = _box_house(4.0, 4.0)
    with pytest.raises(ValueError, match="resolution"):
        HouseRenderer(house, 1280, 960, texture_dir=texdir)
    with pytest.raises(ValueError, match="renderer"):
        HouseRenderer(house, renderer="opengl", texture_dir=texdir)
    monkeypatch.setattr(render_mod, "probe_egl", lambda: False)
    with pytest.raises(RuntimeError, match="egl"):
        HouseRenderer(house, renderer="egl", texture_dir=texdir)
    r = HouseRenderer(house, 32, 24, texture_dir=texdir)
    with pytest.raises(ValueError, match="finite"):
        r.render(Pose(float("nan"), 1.0, 0.0))
    r.close()
    with pytest.raises(RuntimeError, match="closed"):
        r.render(Pose(1.0, 1.0, 0.0))


def test_probe_egl_answers_without_killing_us() -> None:
    assert isinstance(probe_egl(), bool)
    assert probe_egl() is probe_egl()  # cached


def test_camera_in_the_plane_of_vertices_gives_finite_depth(texdir: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A wall split at x = 4 (as at a doorway): a camera at x = 4 looking along +x has wall corners in its plane."""
    house = _box_house(8.0, 4.0)
    walls = [Wall(start=[0, 0], end=[4, 0], thickness=WALL_T, material="wall"),
             Wall(start=[4, 0], end=[8, 0], thickness=WALL_T, material="wall")] + list(house.walls[1:])
    split = house.model_copy(update={"walls": walls})
    pose = Pose(4.0, 2.0, 0.0)
    with HouseRenderer(split, 160, 120, texture_dir=texdir) as r:
        obs = r.render(pose)
        assert np.isfinite(obs.depth).all()
        assert abs(float(obs.depth[60, 80]) - (8.0 - WALL_T / 2 - 4.0)) < 0.02
        monkeypatch.setattr(render_mod, "_EYE_NUDGE_M", ((0.0, 0.0),))
        with pytest.raises(RuntimeError, match="NaN"):  # what the eye nudge protects against
            r.render(pose)

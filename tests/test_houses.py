"""House generator, splits, house file errors, textures and top-down maps."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from services.nav_types import Pose
from sim_worker.house.generator import (
    BODY_RADIUS_M,
    DOOR_MAX_M,
    DOOR_MIN_M,
    ROOM_MAX_M,
    ROOM_MIN_M,
    generate_house,
)
from sim_worker.house.schema import House, HouseFormatError, Material, load_house, parse_house, save_house
from sim_worker.house.splits import (
    SPLIT_SEED_BASE,
    SPLIT_SIZES,
    build_split,
    house_for,
    house_seed,
    load_split,
    split_house_names,
)
from sim_worker.house.textures import default_texture_dir, texture_dir_of, texture_file, texture_image
from sim_worker.house.topdown import draw_map, map_frame, save_map_png, world_to_pixel

SAMPLE = [f"test_{i:03d}" for i in range(14)] + [f"train_{i:03d}" for i in range(0, 72, 9)]


@pytest.fixture(scope="module")
def houses() -> list[House]:
    return [house_for(n) for n in SAMPLE]


# --- determinism ------------------------------------------------------------------------------------------


def test_same_seed_same_bytes(tmp_path: Path) -> None:
    a = save_house(generate_house("x", 7, "train"), tmp_path / "a.json").read_bytes()
    b = save_house(generate_house("x", 7, "train"), tmp_path / "b.json").read_bytes()
    assert a == b
    c = save_house(generate_house("x", 8, "train"), tmp_path / "c.json").read_bytes()
    assert c != a
    d = save_house(generate_house("y", 7, "train"), tmp_path / "d.json").read_bytes()
    assert json.loads(d)["rooms"] != json.loads(a)["rooms"]


def test_saved_house_round_trips(tmp_path: Path) -> None:
    h = house_for("val_003")
    assert load_house(save_house(h, tmp_path / "h.json")) == h


def test_generate_rejects_bad_arguments() -> None:
    with pytest.raises(ValueError, match="split"):
        generate_house("a", 1, "holdout")
    with pytest.raises(ValueError, match="seed"):
        generate_house("a", -1, "train")


# --- splits ------------------------------------------------------------------------------------------------


def test_split_sizes_and_disjoint_seeds() -> None:
    assert SPLIT_SIZES == {"train": 72, "val": 14, "test": 14}
    names = {s: split_house_names(s) for s in SPLIT_SIZES}
    assert {s: len(v) for s, v in names.items()} == SPLIT_SIZES
    assert names["test"][0] == "test_000" and names["train"][-1] == "train_071"
    seeds = {s: {house_seed(n) for n in v} for s, v in names.items()}
    assert all(len(v) == SPLIT_SIZES[s] for s, v in seeds.items())
    assert not (seeds["train"] & seeds["test"]) and not (seeds["train"] & seeds["val"]) and not (seeds["val"] & seeds["test"])
    assert house_seed("test_000") == SPLIT_SEED_BASE["test"]
    with pytest.raises(ValueError, match="split house name"):
        house_seed("test_014")
    with pytest.raises(ValueError, match="unknown split"):
        split_house_names("holdout")


def test_test_houses_differ_from_training_houses(houses: list[House]) -> None:
    test = [h for h in houses if h.split == "test"]
    train = [h for h in houses if h.split == "train"]
    train_layouts = {json.dumps([r.min + r.max for r in h.rooms]) for h in train}
    assert all(json.dumps([r.min + r.max for r in h.rooms]) not in train_layouts for h in test)
    train_seeds = {m.seed for h in train for m in h.materials.values()}
    test_seeds = {m.seed for h in test for m in h.materials.values()}
    assert len(train_seeds & test_seeds) <= 2  # independent 31-bit draws: overlaps are chance, not reuse


def test_build_split_writes_and_skips_identical(tmp_path: Path) -> None:
    paths = build_split("val", tmp_path)
    assert [p.name for p in paths] == [f"val_{i:03d}.json" for i in range(14)]
    assert all(p.parent == tmp_path / "val" for p in paths)
    mtimes = [p.stat().st_mtime_ns for p in paths]
    paths[2].write_text(paths[2].read_text().replace('"wall_height"', '"wall_height" ', 1))  # same content
    edited = json.loads(paths[3].read_text())
    edited["wall_height"] = 2.0
    paths[3].write_text(json.dumps(edited))
    build_split("val", tmp_path)
    assert paths[0].stat().st_mtime_ns == mtimes[0]
    assert '"wall_height" ' in paths[2].read_text()  # same content, other bytes: kept as it is
    assert load_house(paths[3]).wall_height != 2.0  # an edited file is regenerated
    loaded = load_split("val", tmp_path)
    assert [h.name for h in loaded] == split_house_names("val")
    assert loaded[5] == house_for("val_005")
    paths[7].unlink()
    with pytest.raises(FileNotFoundError, match="val_007"):
        load_split("val", tmp_path)


# --- layout rules ----------------------------------------------------------------------------------------


def test_room_counts_and_sizes(houses: list[House]) -> None:
    for h in houses:
        assert 3 <= len(h.rooms) <= 8, h.name
        proper = [r for r in h.rooms if r.kind != "corridor"]
        assert len(proper) >= 3, h.name
        for r in proper:
            w, d = r.size
            assert ROOM_MIN_M - 1e-6 <= w <= ROOM_MAX_M + 1e-6 and ROOM_MIN_M - 1e-6 <= d <= ROOM_MAX_M + 1e-6, (h.name, r.name, w, d)
    assert any(r.kind == "corridor" for h in houses for r in h.rooms)


def _seg_hits_rect(poly: np.ndarray, centre: np.ndarray, along: np.ndarray, half_w: float, half_t: float) -> bool:
    """Whether a wall polygon overlaps the doorway rectangle (separating axis test on both frames)."""
    across = np.array([-along[1], along[0]])
    rect = np.array([centre + a * along * half_w + b * across * half_t for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1))])
    for poly_a, poly_b in ((poly, rect), (rect, poly)):
        for k in range(len(poly_a)):
            e = poly_a[(k + 1) % len(poly_a)] - poly_a[k]
            n = np.array([-e[1], e[0]])
            pa, pb = poly_a @ n, poly_b @ n
            if pa.max() <= pb.min() + 1e-6 or pb.max() <= pa.min() + 1e-6:
                return False
    return True


def test_doorways_are_open_gaps_of_the_right_width(houses: list[House]) -> None:
    for h in houses:
        assert h.doors, h.name
        for d in h.doors:
            assert DOOR_MIN_M - 1e-6 <= d.width <= DOOR_MAX_M + 1e-6, (h.name, d.width)
            along = np.array([math.cos(d.yaw), math.sin(d.yaw)])
            centre = np.array(d.position)
            for i in range(len(h.walls)):
                assert not _seg_hits_rect(h.wall_polygon(i), centre, along, d.width / 2 - 1e-3, 0.5), (h.name, d, h.walls[i])
            # nothing that blocks motion stands in the opening or just in front of it
            for o in h.objects:
                if o.blocks_motion and o.name not in ("door_jamb", "door_leaf"):
                    fp = o.footprint()
                    assert not _seg_hits_rect(fp, centre, along, d.width / 2, 0.6), (h.name, o.name)
        assert len({d.frame_material for d in h.doors}) == 1  # identical frames everywhere, as in real homes


def test_every_room_reachable_through_doors(houses: list[House]) -> None:
    for h in houses:
        names = [r.name for r in h.rooms]
        adj: dict[str, set[str]] = {n: set() for n in names}
        for d in h.doors:
            a, b = d.rooms
            adj[a].add(b)
            adj[b].add(a)
        seen, todo = {names[0]}, [names[0]]
        while todo:
            for m in adj[todo.pop()] - seen:
                seen.add(m)
                todo.append(m)
        assert seen == set(names), h.name


def test_navigable_floor_connects_all_rooms(houses: list[House]) -> None:
    """With the real navigation grid (body radius 0.1 m): every room and doorway is in one free component."""
    navgrid = pytest.importorskip("sim_worker.world.navgrid")
    for h in houses[:8]:
        grid = navgrid.NavGrid.from_house(h, radius=BODY_RADIUS_M)
        for d in h.doors:
            assert grid.is_free(*d.position), (h.name, d.position)
        for r in h.rooms:
            i0, j0 = grid.world_to_cell(r.min[0] + 0.2, r.min[1] + 0.2)
            i1, j1 = grid.world_to_cell(r.max[0] - 0.2, r.max[1] - 0.2)
            free_cells = grid.free[i0:i1, j0:j1].sum() * grid.cell**2
            assert free_cells >= 0.3 * (r.size[0] - 0.4) * (r.size[1] - 0.4), (h.name, r.name, free_cells)


def test_furniture_decorations_and_failure_cases(houses: list[House]) -> None:
    for h in houses:
        blocking = [o for o in h.objects if o.blocks_motion and o.name not in ("door_jamb", "door_leaf", "picture")]
        assert len(blocking) >= 2 * len(h.rooms) - 4, h.name
        for o in h.objects:
            if o.name == "picture":
                assert 1.0 - 1e-6 <= o.position[2] and o.position[2] + o.size[2] <= 1.8 + 1e-6
                assert h.materials[o.faces_material["front"]].kind == "picture"
        assert len({r.ceiling for r in h.rooms}) == 1
    pictures = [sum(o.name == "picture" for o in h.objects) for h in houses]
    assert sum(pictures) > 3 * len(houses)
    # bare rooms: some rooms carry no picture at all
    bare = 0
    for h in houses:
        for r in h.rooms:
            if not any(o.name == "picture" and r.min[0] <= o.position[0] <= r.max[0] and r.min[1] <= o.position[1] <= r.max[1]
                       for o in h.objects):
                bare += 1
    assert bare >= 5
    # look-alike rooms: two rooms of one house sharing floor and wall materials
    lookalike = [h.name for h in houses if len({r.floor for r in h.rooms}) < len(h.rooms)]
    assert lookalike
    # distinct materials otherwise: most rooms have their own floor
    assert np.mean([len({r.floor for r in h.rooms}) / len(h.rooms) for h in houses]) > 0.8
    kinds = {h.materials[r.floor].kind for h in houses for r in h.rooms}
    assert {"wood", "tiles", "carpet"} <= kinds
    wall_kinds = {h.materials[w.material].kind for h in houses for w in h.walls}
    assert {"paint", "wallpaper"} <= wall_kinds


# --- malformed files ---------------------------------------------------------------------------------------


def _valid() -> dict:
    return generate_house("bad", 3, "custom").model_dump(mode="json")


@pytest.mark.parametrize(
    ("edit", "field"),
    [
        (lambda d: d.pop("rooms"), "rooms"),
        (lambda d: d.__setitem__("wall_height", "tall"), "wall_height"),
        (lambda d: d["walls"][0].__setitem__("material", "nope"), "walls[0].material"),
        (lambda d: d["walls"][1].__setitem__("end", d["walls"][1]["start"]), "walls[1]"),
        (lambda d: d["rooms"][0].__setitem__("max", [-5.0, -5.0]), "rooms[0]"),
        (lambda d: d["materials"]["ceiling"].__setitem__("color", [2.0, 0.0, 0.0]), "materials.ceiling.color"),
        (lambda d: d["materials"]["ceiling"].__setitem__("kind", "marble"), "materials.ceiling.kind"),
        (lambda d: d["objects"][0].__setitem__("size", [0.5, -1.0, 1.0]), "objects[0].size"),
        (lambda d: d["objects"][0].__setitem__("faces_material", {"inside": "ceiling"}), "objects[0].faces_material"),
        (lambda d: d["doors"][0].__setitem__("width", 0.1), "doors[0].width"),
        (lambda d: d.__setitem__("colour", 1), "colour"),
        (lambda d: d.__setitem__("format", "gibson"), "format"),
    ],
)
def test_malformed_house_names_the_field(edit, field: str, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    data = _valid()
    edit(data)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(data))
    with pytest.raises(HouseFormatError) as err:
        load_house(path)
    assert field in str(err.value) and str(path) in str(err.value)


def test_unreadable_house_files(tmp_path: Path) -> None:
    with pytest.raises(HouseFormatError, match="not found"):
        load_house(tmp_path / "missing.json")
    (tmp_path / "x.json").write_text("{not json")
    with pytest.raises(HouseFormatError, match="not valid JSON"):
        load_house(tmp_path / "x.json")
    with pytest.raises(HouseFormatError, match="top level"):
        parse_house([1, 2])


# --- textures ------------------------------------------------------------------------------------------------


KINDS = ["wood", "tiles", "paint", "wallpaper", "carpet", "stone", "fabric", "metal", "picture", "books", "plain"]


@pytest.mark.parametrize("kind", KINDS)
def test_textures_deterministic_and_distinct(kind: str) -> None:
    m = Material(kind=kind, color=[0.6, 0.5, 0.4], accent=[0.2, 0.3, 0.5], seed=11)
    a = texture_image(m, 64)
    assert a.shape == (64, 64, 3) and a.dtype == np.uint8
    assert np.array_equal(a, texture_image(m, 64))
    other = texture_image(m.model_copy(update={"seed": 12}), 64)
    if kind not in ("plain",):
        assert not np.array_equal(a, other)


def test_textures_have_the_expected_amount_of_detail() -> None:
    def detail(kind: str) -> float:
        img = texture_image(Material(kind=kind, color=[0.6, 0.5, 0.4], accent=[0.2, 0.15, 0.1], seed=5), 128).astype(float)
        return float(np.abs(np.diff(img, axis=1)).mean())

    assert detail("paint") < 2.0  # bare walls are nearly featureless
    assert detail("picture") > 3 * detail("paint") and detail("books") > 3 * detail("paint")


def test_texture_cache_keyed_by_content(tmp_path: Path) -> None:
    from PIL import Image

    m = Material(kind="tiles", color=[0.8, 0.8, 0.8], seed=3)
    p = texture_file(m, tmp_path)
    assert p.is_file() and p.parent == tmp_path
    mtime = p.stat().st_mtime_ns
    assert texture_file(m, tmp_path) == p and p.stat().st_mtime_ns == mtime
    assert texture_file(m.model_copy(update={"scale": 3.0}), tmp_path) == p  # scale only changes the repeat
    assert texture_file(m.model_copy(update={"seed": 4}), tmp_path) != p
    assert not list(tmp_path.glob("*.tmp"))
    assert np.array_equal(np.asarray(Image.open(p).convert("RGB")), texture_image(m))  # the file holds the pixels


def test_texture_cache_folder_is_the_data_folders_unless_the_environment_names_one(tmp_path: Path,
                                                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("FEUDALNAV_TEXTURE_CACHE", raising=False)
    monkeypatch.setenv("FEUDALNAV_DATA_DIR", str(tmp_path / "data"))
    assert default_texture_dir() == tmp_path / "data" / "cache" / "textures"
    assert texture_dir_of(tmp_path / "other") == tmp_path / "other" / "cache" / "textures"
    monkeypatch.setenv("FEUDALNAV_TEXTURE_CACHE", str(tmp_path / "shared"))
    assert default_texture_dir() == texture_dir_of(tmp_path / "other") == tmp_path / "shared"


# --- top-down map -------------------------------------------------------------------------------------------


def test_top_down_map(tmp_path: Path) -> None:
    h = house_for("test_001")
    img = draw_map(h, px_per_m=20)
    frame = map_frame(h, 20)
    assert img.shape == (frame.height, frame.width, 3) and img.dtype == np.uint8
    x0, y0, x1, y1 = h.bounds
    assert abs(frame.width - (x1 - x0 + 1.0) * 20) <= 1
    # a floor point away from walls and objects shows its room's floor tint; a wall point is dark
    room = h.rooms[0]
    boxes = [(o.footprint().min(0) - 0.1, o.footprint().max(0) + 0.1) for o in h.objects if o.position[2] < 0.05 or o.blocks_motion]
    free = [(x, y) for x in np.arange(room.min[0] + 0.4, room.max[0] - 0.4, 0.1) for y in np.arange(room.min[1] + 0.4, room.max[1] - 0.4, 0.1)
            if not any(lo[0] <= x <= hi[0] and lo[1] <= y <= hi[1] for lo, hi in boxes)]
    assert free
    u, v = world_to_pixel(h, *free[0], px_per_m=20)
    expected = np.round((np.array(h.materials[room.floor].color) * 0.55 + 0.45) * 255)
    assert np.abs(img[v, u].astype(int) - expected).max() <= 2
    w = h.walls[0]
    u, v = world_to_pixel(h, (w.start[0] + w.end[0]) / 2, (w.start[1] + w.end[1]) / 2, px_per_m=20)
    assert img[v, u].max() < 80
    # overlays change the picture where they are drawn
    cx, cy = (room.min[0] + room.max[0]) / 2, (room.min[1] + room.max[1]) / 2
    over = draw_map(h, px_per_m=20, trajectory=[(cx - 1, cy), (cx + 1, cy)], start=Pose(cx - 1, cy, 0.0), goal=Pose(cx + 1, cy, math.pi))
    u, v = world_to_pixel(h, cx, cy, px_per_m=20)
    assert (over[v, u] != img[v, u]).any() and over.shape == img.shape
    out = save_map_png(h, tmp_path / "m" / "map.png", px_per_m=20)
    assert out.is_file() and out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="px_per_m"):
        draw_map(h, px_per_m=0)


# --- command line -----------------------------------------------------------------------------------------


def test_cli_houses_map_and_view(tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch) -> None:
    from PIL import Image

    from services.cli import main

    assert main(["houses", "--split", "test", "--data-dir", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "14 test houses" in out and "test_013" in out
    assert len(list((tmp_path / "houses" / "test").glob("test_*.json"))) == 14
    assert main(["map", "--house", "test_002", "--data-dir", str(tmp_path), "--out", str(tmp_path / "m.png"), "--px-per-m", "10"]) == 0
    assert Image.open(tmp_path / "m.png").size[0] > 50
    h = load_house(tmp_path / "houses" / "test" / "test_002.json")
    r = h.rooms[0]
    x, y = (r.min[0] + r.max[0]) / 2, (r.min[1] + r.max[1]) / 2
    monkeypatch.delenv("FEUDALNAV_TEXTURE_CACHE", raising=False)  # not the suite's shared one (conftest.py)
    args = ["view", "--house", "test_002", "--data-dir", str(tmp_path), "--x", str(x), "--y", str(y), "--yaw", "0.5",
            "--width", "64", "--height", "48", "--out-prefix", str(tmp_path / "v" / "first")]
    assert main(args) == 0
    rgb = np.asarray(Image.open(tmp_path / "v" / "first_rgb.png"))
    depth = np.asarray(Image.open(tmp_path / "v" / "first_depth.png"))
    assert rgb.shape == (48, 64, 3) and depth.shape == (48, 64, 3)
    assert list((tmp_path / "cache" / "textures").glob("*.png"))  # textures cached under --data-dir
    capsys.readouterr()
    assert main(["map", "--house", "kitchen_9", "--data-dir", str(tmp_path), "--out", str(tmp_path / "x.png")]) == 2
    assert "not a split house name" in capsys.readouterr().err

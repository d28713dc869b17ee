"""Simulated point-click demonstrations: camera model, Det rule, planning, LAVN layout, determinism, resume."""

from __future__ import annotations

import argparse
import json
import math
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from services.episodes import pose_to_habitat
from services.nav_types import Action, Pose
from sim_worker.world.camera_model import PinholeCamera
from sim_worker.demos.record import (
    DATASET_DIR, MANIFEST, PARTIAL_DIR, DemoConfig, check_train_houses, frame_budgets, plan_trajectories, renderer_probe,
    run_demos,
)
from services.det_rule import det_first, det_moves
from sim_worker.demos.teleop import TeleopConfig
from sim_worker.demos.lavn_writer import GRAPH_FILE, depth_to_v2, habitat_heading, mm_to_depth
from sim_worker.house.generator import generate_house
from sim_worker.world.motion import apply_action
from sim_worker.world.navgrid import NavGrid
from tests.house_fixtures import empty_room, room_with_box

W, H = 160, 120
FRAMES = 40
ACTIONS = {"move_forward": Action.MOVE_FORWARD, "turn_left": Action.TURN_LEFT, "turn_right": Action.TURN_RIGHT}


# --- camera model ------------------------------------------------------------------------------------------
def test_camera_model_matches_the_renderer() -> None:
    from sim_worker.world.render import HouseRenderer

    cam = PinholeCamera(W, H)
    assert cam.fx == pytest.approx((W / 2) / math.tan(math.radians(60)))
    pose = Pose(2.0, 3.0, 0.0)
    with HouseRenderer(empty_room(8.0, 6.0), W, H) as r:
        depth = r.render(pose).depth
    for d in (1.0, 2.0, 3.0):  # floor points straight ahead: below the horizon, at the row where depth == d
        u, v, z = cam.project_point(pose, (2.0 + d, 3.0, 0.0))
        assert u == pytest.approx(W / 2) and z == pytest.approx(d)
        assert v > H / 2 + 1
        assert depth[int(v), int(u)] == pytest.approx(d, rel=0.05)
        fx, fy = cam.floor_point(pose, u, v)
        assert (fx, fy) == pytest.approx((2.0 + d, 3.0), abs=1e-9)
    assert cam.project_point(pose, (1.0, 3.0, 0.0)) is None  # behind
    # left of the optical axis (+y when facing +x) is the left of the image; round trip through backproject
    u, v, z = cam.project_point(pose, (4.0, 4.0, 1.0))
    assert u < W / 2 and v > H / 2
    assert cam.backproject(pose, u, v, z) == pytest.approx((4.0, 4.0, 1.0))
    assert cam.pixel_bearing(cam.bearing_to_u(0.3)) == pytest.approx(0.3)


def test_camera_model_sees_an_object_where_it_projects() -> None:
    from sim_worker.world.render import HouseRenderer

    cam = PinholeCamera(W, H)
    pose = Pose(1.0, 3.0, 0.0)  # the fixture's box stands at (3, 3), 0.8 m tall: straight ahead, 2 m away
    with HouseRenderer(room_with_box(), W, H) as r:
        depth = r.render(pose).depth
    u, v, _ = cam.project_point(pose, (2.6, 3.0, 0.4))
    assert depth[int(v), int(u)] < 2.0  # the box's near face, not the far wall (5 m)
    u, v, _ = cam.project_point(pose, (5.9, 3.0, 2.0))  # above the box: the far wall
    assert depth[int(v), int(u)] > 4.5


# --- the Det rule ------------------------------------------------------------------------------------------
def test_det_rule_follows_the_reference() -> None:
    open_view = np.full((H, W), 3.0, np.float32)
    assert det_first((W / 2, 0.5 * H), open_view, W, H) == Action.MOVE_FORWARD
    assert det_first((W / 2 - W / 10 - 1, 0.5 * H), open_view, W, H) == Action.TURN_LEFT
    assert det_first((W / 2 + W / 10 + 1, 0.5 * H), open_view, W, H) == Action.TURN_RIGHT
    assert det_moves((W - 1, 0.5 * H), open_view, W, H) == [Action.TURN_RIGHT, Action.MOVE_FORWARD]
    assert det_first((W / 2, 0.6 * H + 1), open_view, W, H) is None  # below 0.6 H: no forward
    blocked = open_view.copy()
    blocked[int(0.3 * H):, int(0.3 * W):int(0.6 * W)] = 0.39
    assert det_first((W / 2, 0.5 * H), blocked, W, H) is None
    assert det_first((10, 0.5 * H), blocked, W, H) == Action.TURN_LEFT


# --- planning ----------------------------------------------------------------------------------------------
def test_paper_size_plan() -> None:
    names = [f"h{i:02d}" for i in range(72)]
    specs = plan_trajectories(names, 117, 500, 36834, seed=0)
    assert len(specs) == 117 and sum(s.frames for s in specs) == 36834
    assert max(s.frames for s in specs) == 500 and min(s.frames for s in specs) >= 40
    assert sum(s.frames == 500 for s in specs) > 117 / 2  # most reach the cap, like LAVN
    per_house = {n: sum(s.house == n for s in specs) for n in names}
    assert set(per_house.values()) == {1, 2} and sum(per_house.values()) == 117
    assert len({s.name for s in specs}) == 117 and len({s.seed for s in specs}) == 117
    assert specs == plan_trajectories(list(reversed(names)), 117, 500, 36834, seed=0)  # order-free
    assert specs != plan_trajectories(names, 117, 500, 36834, seed=1)
    assert frame_budgets(4, 60, None, 0) == [60] * 4
    with pytest.raises(ValueError, match="below"):
        frame_budgets(10, 500, 100, 0)


# --- generated demonstrations ------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def houses() -> list:
    return [generate_house(f"train_demo_{i}", 500 + i, "train") for i in range(2)]


@pytest.fixture(scope="module")
def specs(houses: list) -> list:
    return plan_trajectories([h.name for h in houses], 3, FRAMES, seed=7)


@pytest.fixture(scope="module")
def cfg() -> DemoConfig:
    return DemoConfig(width=W, height=H, seed=7, render_probe=renderer_probe())


@pytest.fixture(scope="module")
def run_a(tmp_path_factory: pytest.TempPathFactory, houses: list, specs: list, cfg: DemoConfig) -> Path:
    out = tmp_path_factory.mktemp("demos_a")
    report = run_demos(out, houses, specs, cfg, processes=1, progress=False)
    assert report.complete and len(report.done) == 3 and report.frames_made == 3 * FRAMES
    return out


@pytest.fixture(scope="module")
def run_b(tmp_path_factory: pytest.TempPathFactory, houses: list, specs: list, cfg: DemoConfig) -> Path:
    out = tmp_path_factory.mktemp("demos_b")
    report = run_demos(out, houses, specs, cfg, processes=2, progress=False)  # other processes, other order
    assert report.complete and len(report.done) == 3
    return out


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_same_seed_same_bytes(run_a: Path, run_b: Path) -> None:
    a, b = _files(run_a), _files(run_b)
    assert a.keys() == b.keys()
    assert len([k for k in a if k.endswith(".jpg")]) == 2 * 3 * FRAMES
    different = [k for k in a if a[k] != b[k]]
    assert different == []


def test_another_seed_other_clicks(tmp_path: Path, houses: list, specs: list) -> None:
    one = specs[:1]
    other = plan_trajectories([h.name for h in houses], 1, 12, seed=8)
    run_demos(tmp_path / "x", houses, other, DemoConfig(W, H, seed=8), progress=False)
    g = json.loads((tmp_path / "x" / DATASET_DIR / other[0].name / GRAPH_FILE).read_text())
    assert other[0].seed != one[0].seed and g["sim"]["seed"] == other[0].seed


def _graphs(root: Path) -> list[tuple[Path, dict]]:
    folders = sorted((root / DATASET_DIR).iterdir())
    return [(f, json.loads((f / GRAPH_FILE).read_text())) for f in folders]


def test_lavn_layout(run_a: Path, specs: list) -> None:
    graphs = _graphs(run_a)
    assert [f.name for f, _ in graphs] == sorted(s.name for s in specs)
    for folder, g in graphs:
        nodes = sorted((k for k in g if k.startswith("node")), key=lambda k: int(k[4:]))
        assert nodes == [f"node{i}" for i in range(FRAMES)]
        for key in ("edges", "start_location", "goal_location", "landmarks", "actions", "env_name", "sim"):
            assert key in g, key
        assert g["env_name"] == g["sim"]["house"] and folder.name.startswith(f"traj_{g['env_name']}_")
        assert len(g["actions"]) == FRAMES and set(g["actions"]) <= set(ACTIONS)
        assert g["edges"] == [[i, i + 1] for i in range(FRAMES - 1)]
        assert g["start_location"] == g["node0"]["location"]
        assert g["sim"]["resolution"] == [W, H] and g["sim"]["camera"]["hfov_deg"] == 120.0
        for i, k in enumerate(nodes):
            n = g[k]
            for field in ("img_path", "depth_path", "location", "orientation", "click_point", "reason", "action", "pose"):
                assert field in n, (folder.name, k, field)
            assert n["action"] == g["actions"][i]
            assert n["reason"] in ("path", "detour", "avoid", "turn_to_target", "goal", "hesitate")
            x, y = n["click_point"]
            assert isinstance(x, int) and isinstance(y, int) and 0 <= x < W and 0 <= y < H
            pose = Pose(*n["pose"])
            pos, _ = pose_to_habitat(pose)
            assert n["location"] == pytest.approx(pos, abs=1e-5)
            assert n["orientation"] == pytest.approx(habitat_heading(pose.yaw), abs=1e-5)
            assert -math.pi <= n["orientation"] < math.pi
            rgb = cv2.imread(str(folder / n["img_path"]), cv2.IMREAD_UNCHANGED)
            assert rgb is not None and rgb.shape == (H, W, 3)
            mm = cv2.imread(str(folder / n["depth_path"]), cv2.IMREAD_UNCHANGED)
            assert mm is not None and mm.dtype == np.uint16 and mm.shape == (H, W) and mm.max() <= 10000
            v2 = cv2.imread(str(folder / n["depth_v2_path"]), cv2.IMREAD_UNCHANGED)
            assert v2.dtype == np.uint8 and v2.shape == (H, W)
            # the lossy v2 encoding agrees with the lossless depth up to JPEG error
            assert np.abs(v2.astype(float) - depth_to_v2(mm_to_depth(mm)).astype(float)).mean() < 3.0
        for (px, py), k in g["landmarks"]:
            assert 0 <= k < FRAMES and 0 <= px < W and 0 <= py < H
        assert len(g["landmarks"]) == len(g["sim"]["landmark_info"])


def test_the_agent_side_reader_loads_them(run_a: Path) -> None:
    lavn = pytest.importorskip("agent_worker.data.lavn")
    trajs = lavn.read_demonstrations(run_a)
    assert len(trajs) == 3
    for t in trajs:
        assert len(t.frames) == FRAMES and t.env_name.startswith("train_demo_")
        f = t.frames[3]
        assert f.depth_path is not None and f.depth_path.suffix == ".png"  # the lossless encoding is picked
        assert f.load_rgb().shape == (H, W, 3) and f.load_depth().shape == (H, W)


def test_actions_follow_the_click_by_the_det_rule(run_a: Path) -> None:
    total = avoid = 0
    for folder, g in _graphs(run_a):
        for i in range(FRAMES):
            n = g[f"node{i}"]
            depth = mm_to_depth(cv2.imread(str(folder / n["depth_path"]), cv2.IMREAD_UNCHANGED))
            det = det_first(tuple(n["click_point"]), depth, W, H)
            assert n["det_action"] == (None if det is None else det.name.lower())
            total += 1
            if n["reason"] == "avoid":
                avoid += 1
                assert ACTIONS[n["action"]] != det  # an avoidance move is one the rule would not make
            else:
                assert ACTIONS[n["action"]] == det, (folder.name, i, n)
    assert avoid <= 0.25 * total


def test_the_poses_replay_and_the_agent_does_not_collide(run_a: Path, houses: list) -> None:
    grids = {h.name: NavGrid.from_house(h) for h in houses}
    forward = moved = collisions = 0
    for folder, g in _graphs(run_a):
        grid = grids[g["env_name"]]
        poses = [Pose(*g[f"node{i}"]["pose"]) for i in range(FRAMES)]
        for i in range(FRAMES - 1):
            out = apply_action(grid, poses[i], ACTIONS[g["actions"][i]])
            assert (out.pose.x, out.pose.y, out.pose.yaw) == pytest.approx(
                (poses[i + 1].x, poses[i + 1].y, poses[i + 1].yaw), abs=1e-5)
            collisions += out.collided
            forward += g["actions"][i] == "move_forward"
            moved += out.moved > 0.2
        assert g["sim"]["split"] == "train"
    total = 3 * (FRAMES - 1)
    assert collisions <= 0.02 * total
    assert forward >= 0.3 * total and moved >= 0.25 * total  # it explores, not only turns


def test_manifest(run_a: Path, specs: list, cfg: DemoConfig) -> None:
    m = json.loads((run_a / MANIFEST).read_text())
    assert m["planned"] == m["complete"] == 3 and m["frames_complete"] == 3 * FRAMES
    assert m["split"] == "train" and m["config"] == cfg.fingerprint() and m["resolution"] == [W, H]
    assert [r["name"] for r in m["trajectories"]] == [s.name for s in specs]
    assert all(r["complete"] and (run_a / r["path"] / GRAPH_FILE).is_file() for r in m["trajectories"])


def test_only_train_houses(houses: list, specs: list, cfg: DemoConfig, tmp_path: Path) -> None:
    val = generate_house("val_demo_0", 900, "val")
    with pytest.raises(ValueError, match="val_demo_0 \\(val\\)"):
        check_train_houses([*houses, val])
    with pytest.raises(ValueError, match="only in train houses"):
        run_demos(tmp_path, [val], plan_trajectories([val.name], 1, 5), cfg, progress=False)
    assert not (tmp_path / DATASET_DIR).exists()
    from sim_worker.cli.demos import run_demos_cli

    args = argparse.Namespace(split="val", out=tmp_path, preset="tiny", trajectories=None, max_frames=None,
                              total_frames=None, seed=0, width=None, height=None, max_seconds=None, processes=1,
                              data_dir=tmp_path, no_progress=True)
    with pytest.raises(ValueError, match="only in the train houses"):
        run_demos_cli(args)


def test_train_split_names_are_the_plan(houses: list) -> None:
    splits = pytest.importorskip("sim_worker.house.splits")
    names = list(splits.split_house_names("train"))
    specs = plan_trajectories(names, 117, 500, 36834)
    assert {s.house for s in specs} == set(names)
    held_out = set(splits.split_house_names("val")) | set(splits.split_house_names("test"))
    assert not {s.house for s in specs} & held_out


def test_resume_keeps_finished_trajectories(run_a: Path, run_b: Path, houses: list, specs: list,
                                            cfg: DemoConfig, tmp_path: Path) -> None:
    out = tmp_path / "resumed"
    shutil.copytree(run_a, out)
    sim = out / DATASET_DIR
    kept = {s.name: (sim / s.name / GRAPH_FILE).stat().st_mtime_ns for s in specs[1:]}
    shutil.rmtree(sim / specs[0].name)  # "killed" before this one was finished:
    (out / PARTIAL_DIR / f"{specs[0].name}.123").mkdir(parents=True)  # its half-written temp folder
    (out / PARTIAL_DIR / f"{specs[0].name}.123" / "rgb_00000.jpg").write_bytes(b"junk")
    (sim / specs[0].name).mkdir()  # and an incomplete folder in its place (no worker_graph.json)
    (sim / specs[0].name / "rgb_00000.jpg").write_bytes(b"junk")

    report = run_demos(out, houses, specs, cfg, processes=1, progress=False)
    assert [r.spec.name for r in report.done] == [specs[0].name]
    assert sorted(r.spec.name for r in report.skipped) == sorted(kept)
    assert {n: (sim / n / GRAPH_FILE).stat().st_mtime_ns for n in kept} == kept  # not redone
    assert not (out / PARTIAL_DIR).exists()
    assert _files(out / DATASET_DIR) == _files(run_b / DATASET_DIR)  # and the redone one is the same bytes

    again = run_demos(out, houses, specs, cfg, processes=1, progress=False)
    assert again.done == [] and len(again.skipped) == 3


def test_time_budget_leaves_nothing_half_written(houses: list, specs: list, cfg: DemoConfig, tmp_path: Path) -> None:
    report = run_demos(tmp_path, houses, specs, cfg, processes=1, max_seconds=1e-6, progress=False)
    assert not report.complete and len(report.unfinished) == 3 and report.done == []
    assert not (tmp_path / PARTIAL_DIR).exists()
    assert not list(tmp_path.rglob(GRAPH_FILE))
    assert json.loads((tmp_path / MANIFEST).read_text())["complete"] == 0


def test_other_settings_are_not_mixed_in(run_a: Path, houses: list, specs: list, tmp_path: Path) -> None:
    out = tmp_path / "mixed"
    shutil.copytree(run_a, out)
    with pytest.raises(ValueError, match="other settings"):
        run_demos(out, houses, specs, DemoConfig(W, H, seed=7, teleop=TeleopConfig(jitter_frac=0.05)), progress=False)
    with pytest.raises(ValueError, match="other settings or code"):  # what a change of the renderer looks like
        run_demos(out, houses, specs, DemoConfig(W, H, seed=7, render_probe="0123456789ab"), progress=False)
    assert run_demos(out, houses, specs, DemoConfig(W, H, seed=7), progress=False).done == []  # probe filled in


def test_renderer_probe_is_stable() -> None:
    assert renderer_probe() == renderer_probe() and len(renderer_probe()) == 12


def test_one_run_per_output_folder(houses: list, specs: list, cfg: DemoConfig, tmp_path: Path) -> None:
    import os

    (tmp_path / ".lock").write_text(str(os.getppid()))  # a live process holds it
    with pytest.raises(ValueError, match="another run"):
        run_demos(tmp_path, houses, specs, cfg, max_seconds=1e-6, progress=False)
    (tmp_path / ".lock").write_text("999999999")  # its owner is gone: taken over, and released after
    run_demos(tmp_path, houses, specs, cfg, max_seconds=1e-6, progress=False)
    assert not (tmp_path / ".lock").exists()


def test_cli_makes_and_resumes(houses: list, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                               capsys: pytest.CaptureFixture[str]) -> None:
    from services.cli import main
    from sim_worker.cli import demos as cli_demos

    monkeypatch.setattr(cli_demos, "_train_houses", lambda houses_dir: houses)  # skip building all 72
    argv = ["demos", "--out", str(tmp_path / "cli"), "--trajectories", "2", "--max-frames", "6", "--seed", "3",
            "--processes", "1", "--data-dir", str(tmp_path / "data"), "--no-progress"]
    assert main(argv) == 0
    out = capsys.readouterr().out
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["planned"] == summary["complete"] == 2 and summary["frames_made"] == 12
    assert summary["geodesics"]["written"] == 2  # complete: the Figure-5 geodesics are written too
    assert len(list((tmp_path / "cli").rglob("geodesics.npz"))) == 2
    m = json.loads((tmp_path / "cli" / MANIFEST).read_text())
    assert m["resolution"] == [W, H] and m["frames_complete"] == 12 and m["seed"] == 3
    assert main(argv) == 0  # resumed: nothing to redo
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["frames_made"] == 0
    assert main([*argv[:-1], "--split", "test"]) == 2  # refused, with the reason on stderr
    assert "only in the train houses" in capsys.readouterr().err


def test_view_geodesics_are_never_below_the_straight_line() -> None:
    from sim_worker.demos.geodesics import trajectory_geodesics
    from sim_worker.world.geodesic import distance_field, geodesic_distance, sample_field

    grid = NavGrid.from_house(empty_room())  # in the open FMM's value often falls below the straight line
    rng = np.random.default_rng(0)
    positions = [grid.sample_free(rng) for _ in range(8)]
    frames, dist = trajectory_geodesics(grid, positions, 1)
    assert list(frames) == list(range(8)) and dist.dtype == np.float32
    below = 0
    for a, pa in enumerate(positions):
        field = distance_field(grid, pa)
        for b, pb in enumerate(positions):
            if a != b:
                assert dist[a, b] >= np.float32(math.dist(pa, pb))
                assert dist[a, b] == np.float32(geodesic_distance(grid, pa, pb))  # as the episodes' geodesics
                below += sample_field(grid, field, pb) < math.dist(pa, pb)
    assert below > 0  # so the bound made a difference here


def test_view_geodesics_of_an_older_version_are_recomputed(tmp_path: Path) -> None:
    from sim_worker.demos.geodesics import GEODESICS_FILE, GEODESICS_VERSION, write_demo_geodesics
    from sim_worker.world.geodesic import distance_field, sample_field

    house = empty_room()
    grid = NavGrid.from_house(house)
    rng = np.random.default_rng(1)
    positions = [grid.sample_free(rng) for _ in range(6)]
    traj = tmp_path / "Virtual" / "Sim" / "traj_empty_0"
    traj.mkdir(parents=True)
    graph = {"env_name": house.name, **{f"node{i}": {"pose": [x, y, 0.0]} for i, (x, y) in enumerate(positions)}}
    (traj / GRAPH_FILE).write_text(json.dumps(graph))
    out = traj / GEODESICS_FILE
    by_name = {house.name: house}.__getitem__
    euclid = np.array([[math.dist(a, b) for b in positions] for a in positions], np.float32)

    assert write_demo_geodesics(tmp_path, 1, house=by_name)["written"] == 1
    with np.load(out) as z:
        assert int(z["version"]) == GEODESICS_VERSION and int(z["stride"]) == 1
        fresh = z["dist_m"].copy()
    assert (fresh >= euclid).all()
    assert write_demo_geodesics(tmp_path, 1, house=by_name)["kept"] == 1
    # a file of version 1 (no `version`: the FMM value alone, below the line in the open) is stale
    old = np.array([[0.0 if a == b else sample_field(grid, distance_field(grid, pa), pb) for b, pb in enumerate(positions)]
                    for a, pa in enumerate(positions)], np.float32)
    assert (old < euclid).any()
    for extra in ({}, {"version": np.int64(GEODESICS_VERSION - 1)}):
        np.savez_compressed(out, frames=np.arange(6), dist_m=old, stride=np.int64(1), **extra)
        assert write_demo_geodesics(tmp_path, 1, house=by_name)["written"] == 1
        with np.load(out) as z:
            assert int(z["version"]) == GEODESICS_VERSION and np.array_equal(z["dist_m"], fresh)


def test_geodesics_between_kept_views(run_a: Path, houses: list, tmp_path: Path) -> None:
    from sim_worker.demos.geodesics import GEODESICS_FILE, write_demo_geodesics
    from sim_worker.world.geodesic import geodesic_distance
    from sim_worker.world.navgrid import NavGrid

    root = tmp_path / "demos"
    shutil.copytree(run_a, root)
    by_name = {h.name: h for h in houses}
    counts = write_demo_geodesics(root, 4, house=by_name.__getitem__)
    assert counts["written"] == 3 and counts["unreachable_pairs"] == 0
    assert write_demo_geodesics(root, 4, house=by_name.__getitem__)["kept"] == 3  # done once, resumable
    lavn = pytest.importorskip("agent_worker.data.lavn")
    for t in lavn.read_demonstrations(root):
        assert (t.path / GEODESICS_FILE).is_file() and t.geodesic(0, 2) is None  # frame 2 is not a kept view
        grid = NavGrid.from_house(by_name[t.env_name])
        g = json.loads((t.path / "worker_graph.json").read_text())
        a, b = g["node0"]["pose"][:2], g["node8"]["pose"][:2]
        assert t.geodesic(0, 8) == pytest.approx(geodesic_distance(grid, tuple(a), tuple(b)), abs=1e-4)
        assert t.geodesic(0, 8) >= np.float32(math.dist(a, b)) and t.geodesic(4, 4) == 0.0  # never below the line
    with pytest.raises(ValueError, match="env_name"):
        write_demo_geodesics(root, 2, house={}.__getitem__)
    with pytest.raises(FileNotFoundError, match="worker_graph.json"):
        write_demo_geodesics(tmp_path / "nothing-here")

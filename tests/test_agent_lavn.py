import json

import cv2
import numpy as np
import pytest

from agent_worker.data.lavn import LavnFormatError, LavnFrameDataset, read_demonstrations, read_trajectory, split_envs
from services.nav_types import Action


def _write(folder, nodes=2, depth="png", graph_edit=None):
    folder.mkdir(parents=True, exist_ok=True)
    graph = {"actions": ["move_forward", 2][:nodes], "edges": [[0, 1]], "start_location": [0, 0, 0],
             "goal_location": [1, 0, 0], "landmarks": [[[10, 20], 0]], "env_name": "Hand"}
    for i in range(nodes):
        rgb = np.full((30, 40, 3), 60 * i, np.uint8)
        cv2.imwrite(str(folder / f"rgb_{i:05d}.jpg"), rgb)
        if depth == "png":
            cv2.imwrite(str(folder / f"depth_{i:05d}.png"), np.full((30, 40), 1500, np.uint16))
            dname = f"depth_{i:05d}.png"
        else:
            cv2.imwrite(str(folder / f"depth_v2_{i}.jpg"), np.full((30, 40), 51, np.uint8))
            dname = f"depth_v2_{i}.jpg"
        graph[f"node{i}"] = {"img_path": f"/data/somewhere/rgb_{i:05d}.jpg", "depth_path": dname,
                             "location": [0.25 * i, 1.5, 0.0], "orientation": 0.1 * i, "click_point": [20, 10],
                             "reason": "doorway"}
    if graph_edit:
        graph_edit(graph)
    (folder / "worker_graph.json").write_text(json.dumps(graph))
    return folder


def test_reads_hand_made_trajectory(tmp_path):
    t = read_trajectory(_write(tmp_path / "traj_Hand"))
    assert t.env_name == "Hand" and len(t.frames) == 2
    f0, f1 = t.frames
    assert f0.action == Action.MOVE_FORWARD and f1.action == Action.TURN_LEFT
    assert f1.location == (0.25, 1.5, 0.0) and f1.yaw == pytest.approx(0.1)
    assert f0.click_point == (20.0, 10.0) and f0.reason == "doorway"
    assert f0.load_rgb().shape == (30, 40, 3)
    d = f0.load_depth()
    assert d.dtype == np.float32 and d.shape == (30, 40) and d.mean() == pytest.approx(1.5)
    assert t.landmarks == [{"point": (10.0, 20.0), "node": 0}]


def test_optional_geodesics_sidecar(tmp_path):
    folder = _write(tmp_path / "traj_Hand")
    assert read_trajectory(folder).geodesic(0, 1) is None  # real LAVN data has none
    np.savez(folder / "geodesics.npz", frames=np.array([0, 1]), dist_m=np.array([[0, 0.7], [0.7, 0]], np.float32))
    t = read_trajectory(folder)
    assert t.geodesic(0, 1) == pytest.approx(0.7) and t.geodesic(1, 1) == 0.0
    np.savez(folder / "geodesics.npz", frames=np.array([0, 5]), dist_m=np.zeros((2, 2), np.float32))
    with pytest.raises(LavnFormatError, match="geodesics.npz"):
        read_trajectory(folder)


def test_hidden_partial_folders_are_skipped(tmp_path):
    _write(tmp_path / "Virtual" / "Sim" / "traj_Hand")
    _write(tmp_path / ".partial" / "traj_Hand..123", nodes=1)
    trajs = read_demonstrations(tmp_path)
    assert [t.name for t in trajs] == ["traj_Hand"]


def test_lossy_depth_encoding(tmp_path):
    t = read_trajectory(_write(tmp_path / "traj_Lossy", depth="jpg"))
    assert t.frames[0].load_depth().mean() == pytest.approx(51 / 255 * 10, abs=0.05)


def test_dataset_resizes_and_normalises(tmp_path):
    _write(tmp_path / "a" / "traj_Hand")
    ds = LavnFrameDataset(read_demonstrations(tmp_path), (20, 15))
    item = ds[1]
    assert len(ds) == 2 and item["rgbd"].shape == (4, 15, 20)
    assert item["click"].tolist() == pytest.approx([0.5, 1 / 3])
    assert item["action"] == int(Action.TURN_LEFT)


@pytest.mark.parametrize("edit,message", [
    (lambda g: g["node1"].pop("location"), "node1.location: missing"),
    (lambda g: g["node0"].__setitem__("location", [1, 2]), "node0.location: expected a list of 3"),
    (lambda g: g.__setitem__("actions", ["fly", 1]), r"actions\[0\]: unknown action 'fly'"),
    (lambda g: g.__setitem__("actions", [1]), "1 actions for 2 nodes"),
    (lambda g: g["node0"].__setitem__("img_path", "rgb_99999.jpg"), "node0.img_path: file .* does not exist"),
    (lambda g: g["node0"].__setitem__("click_point", ["x", 1]), "node0.click_point: expected numbers"),
    (lambda g: g["node0"].__setitem__("orientation", "north"), "node0.orientation"),
])
def test_malformed_files_name_file_and_field(tmp_path, edit, message):
    folder = _write(tmp_path / "traj_Bad", graph_edit=edit)
    with pytest.raises(LavnFormatError, match=message) as info:
        read_trajectory(folder)
    assert "worker_graph.json" in str(info.value)


def test_invalid_json_and_missing_folder(tmp_path):
    folder = tmp_path / "traj_X"
    folder.mkdir()
    (folder / "worker_graph.json").write_text("{nope")
    with pytest.raises(LavnFormatError, match="invalid JSON"):
        read_trajectory(folder)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        read_demonstrations(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="no worker_graph.json"):
        read_demonstrations(tmp_path / "empty")


def test_split_envs_is_deterministic_and_disjoint():
    class T:
        def __init__(self, e):
            self.env_name = e
    trajs = [T(f"E{i}") for i in range(10)]
    train, val = split_envs(trajs)
    assert len(val) == 2 and not set(train) & set(val) and split_envs(trajs) == (train, val)

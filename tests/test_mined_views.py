"""Mined goal views (sim_worker.goal_views.mined, `feudalnav goal-views --from-runs`): the agent's own states where the stop
decision matters, picked from its results, rendered with their goals and labelled; and the per-cell episode ranges."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.cli import main
from services.episodes import parse_per_cell, per_cell_range
from services.nav_types import Pose
from sim_worker.goal_views.mined import KINDS, MineConfig, group_by_house, mine_episode, read_results

GOAL = Pose(0.0, 0.0, 0.0)


def _result(points, conf, stopped, key="h/e0"):
    """A result as `feudalnav eval` writes it: trajectory rows x, y, yaw, action, collided (start first)."""
    traj = [[x, y, yaw, -1 if i == 0 else 1, 0] for i, (x, y, yaw) in enumerate(points)]
    if stopped:
        traj.append([*points[-1], 0, 0])
    return {"episode_key": key, "metrics": {"stopped": stopped}, "trajectory": traj,
            "goal_trace": {"confidence": list(conf), "within": [0] * len(conf)}}


def test_mine_episode_picks_the_stop_the_confident_misses_and_the_missed_goal():
    # the agent walks along +x from 4 m behind the goal to 0.25 m past it; the steps within 0.5 m score lowest,
    # a confident step at 3 m is a false positive, and it stops at 1.1 m on the way back
    xs = [-4.0 + 0.25 * k for k in range(18)] + [0.25 - 0.25 * k for k in range(6)]
    points = [(x, 0.0, 0.0) for x in xs]
    conf = [0.1] * len(points)
    conf[4] = 0.97  # 3 m from the goal
    for k, x in enumerate(xs):
        if abs(x) <= 0.5:
            conf[k] = 0.05  # within the stop radius, facing the goal's way: the least recognised
    mined = mine_episode(_result(points, conf, stopped=True), GOAL, MineConfig(alpha_m=0.9, confident=2, missed=2),
                         np.random.default_rng(0))
    kinds = [k for _, k in mined]
    assert kinds.count("stop") == 1 and mined[kinds.index("stop")][0].x == pytest.approx(xs[-1])
    confident = [p for p, k in mined if k == "confident"]
    assert len(confident) == 2 and confident[0].x == pytest.approx(xs[4])  # the highest confidence first
    assert all(math.hypot(p.x, p.y) > 1.0 for p in confident)
    missed = [p for p, k in mined if k == "missed"]
    assert len(missed) == 2 and all(abs(p.x) <= 0.5 for p in missed)
    assert set(kinds) <= set(KINDS) and "goal" not in kinds


def test_mine_episode_keeps_its_picks_apart_and_names_what_is_missing():
    points = [(2.0, 0.0, 0.0)] * 40
    conf = [0.95] * 40
    mined = mine_episode(_result(points, conf, stopped=False), GOAL, MineConfig(confident=5, min_gap_steps=10),
                         np.random.default_rng(0))
    confident = [p for p, k in mined if k == "confident"]
    assert len(confident) == 4  # 40 steps, 10 apart
    assert not any(k == "stop" for _, k in mined)
    no_trace = _result(points, conf, stopped=False)
    no_trace["goal_trace"] = None
    with pytest.raises(ValueError, match="no goal trace"):
        mine_episode(no_trace, GOAL, MineConfig(), np.random.default_rng(0))
    with pytest.raises(ValueError, match="no trajectory"):
        mine_episode({"episode_key": "h/e", "trajectory": []}, GOAL, MineConfig(), np.random.default_rng(0))
    with pytest.raises(ValueError, match="alpha_m"):
        MineConfig(alpha_m=1.0)


def test_results_are_matched_to_their_split_and_bad_lines_named(tmp_path):
    class Ep:
        def __init__(self, scene, n):
            self.scene_id, self.key = scene, f"{scene}/{n}"

    eps = [Ep("val_000", "a"), Ep("val_000", "b"), Ep("val_001", "c")]
    rows = [{"episode_key": "val_000/a"}, {"episode_key": "val_001/c"}, {"episode_key": "val_000/a"}]
    grouped = group_by_house(rows, eps, ["val_000", "val_001"])
    assert {k: len(v[0]) for k, v in grouped.items()} == {"val_000": 1, "val_001": 1}  # the repeat mined once
    with pytest.raises(ValueError, match="not an episode of this split"):
        group_by_house([{"episode_key": "test_000/x"}], eps, ["val_000"])
    with pytest.raises(ValueError, match="'val_001' is not a house"):
        group_by_house(rows, eps, ["val_000"])
    f = tmp_path / "results.jsonl"
    f.write_text(json.dumps({"episode_key": "val_000/a"}) + "\n{oops\n")
    with pytest.raises(ValueError, match=r"results.jsonl:2: not JSON"):
        read_results([tmp_path])
    with pytest.raises(FileNotFoundError, match="no results.jsonl"):
        read_results([tmp_path / "none"])


@settings(max_examples=60, deadline=None)
@given(st.lists(st.sampled_from([("straight", "easy"), ("curved", "hard"), ("curved", "easy")]), max_size=30),
       st.integers(0, 5), st.integers(1, 6))
def test_per_cell_range_keeps_episodes_a_to_b_of_each_cell_in_order(cells, a, width):
    class Ep:
        def __init__(self, i, cell):
            self.i, (self.curvature, self.difficulty) = i, cell

    eps = [Ep(i, c) for i, c in enumerate(cells)]
    got = per_cell_range(eps, a, a + width)
    for cell in set(cells):
        mine = [e.i for e in eps if (e.curvature, e.difficulty) == cell]
        assert [e.i for e in got if (e.curvature, e.difficulty) == cell] == mine[a : a + width]
    assert [e.i for e in got] == sorted(e.i for e in got)


def test_parse_per_cell_names_a_bad_range():
    assert parse_per_cell("10:30") == (10, 30)
    for bad in ("10", "a:b", "5:5", "-1:3"):
        with pytest.raises(ValueError, match="per-cell range"):
            parse_per_cell(bad)


def test_goal_views_from_runs_renders_and_labels_the_mined_states(tmp_path):
    """End to end on the sim side: val smoke episodes, a hand-made result for two of them, then the CLI."""
    from sim_worker.episodes.splits import load_episodes

    data = tmp_path / "data"
    assert main(["episodes", "--split", "val", "--subset", "smoke", "--data-dir", str(data)]) == 0
    episodes = load_episodes("val", subset="smoke", episodes_dir=data / "episodes")
    mine = episodes[:2]
    runs = tmp_path / "run"
    runs.mkdir()
    with open(runs / "results.jsonl", "w") as fh:
        for e in mine:
            s, g = e.start, e.goal
            points = [(s.x + (g.x - s.x) * t, s.y + (g.y - s.y) * t, s.yaw) for t in np.linspace(0, 1, 12)]
            points.append((g.x, g.y, g.yaw))
            conf = [0.9 if k == 3 else 0.1 for k in range(len(points))]
            fh.write(json.dumps({**_result(points, conf, stopped=True, key=e.key), "scene_id": e.scene_id}) + "\n")
    out = tmp_path / "mined"
    args = ["goal-views", "--split", "val", "--from-runs", str(runs), "--subset", "smoke", "--alpha-m", "0.5",
            "--processes", "1", "--data-dir", str(data), "--out", str(out)]
    assert main(args) == 0
    files = sorted(out.glob("*.npz"))
    assert [f.stem for f in files] == sorted({e.scene_id for e in mine})
    for e in mine:
        with np.load(out / f"{e.scene_id}.npz") as z:
            kinds = [KINDS[k] for k in z["kind"]]
            assert kinds.count("goal") == 1 and kinds.count("stop") == 1 and z["rgb"].shape[1:] == (90, 120, 3)
            poses, gi = z["poses"], z["goal_index"]
            assert np.allclose(poses[gi][:, :2], [(e.goal.x, e.goal.y)], atol=1e-4)
            d = np.hypot(*(poses[gi][None, :, :2] - poses[:, None, :2]).transpose(2, 0, 1))
            assert np.allclose(z["euclid"], d, atol=1e-4)
    npz = files[0]
    mtime = npz.stat().st_mtime_ns
    assert main(args) == 0 and npz.stat().st_mtime_ns == mtime  # a rerun keeps what was written
    with pytest.raises(FileExistsError, match="other results or settings"):
        main([*args[:-2], "--seed", "3", "--out", str(out)])
    assert npz.stat().st_mtime_ns == mtime
    with pytest.raises(SystemExit):  # a --alpha-m that is no number: argparse's own error
        main([a if a != "0.5" else "x" for a in args])
    assert main([a for a in args if a not in ("--alpha-m", "0.5")]) == 2  # --alpha-m missing: named


def test_mined_goal_views_refuse_a_missing_alpha_m_by_name(tmp_path, capsys):
    out = tmp_path / "mined"
    assert main(["goal-views", "--split", "val", "--from-runs", str(tmp_path), "--processes", "1",
                 "--data-dir", str(tmp_path / "data"), "--out", str(out), "--houses", "1"]) == 2
    assert "--from-runs needs --alpha-m" in capsys.readouterr().err

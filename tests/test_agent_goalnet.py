"""The learned goal matcher's pieces and WayNet's side hysteresis, on hand-made inputs."""

import json
import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from agent_worker.training.goal import (GoalTrainConfig, ViewGroup, group_features, labels_from_poses,
                                        lavn_floor_pose, make_pairs, pair_classes, roc_auc, stop_weights,
                                        train_goalnet, x_of_bearing)
from agent_worker.nn.goalnet import GoalNet, encode_views, pair_dim
from agent_worker.nn.smog import Encoder
from agent_worker.nn.waynet import WayNet, WayNetVariant, side_weights


def test_labels_from_poses_bearing_and_heading():
    # a goal 1 m straight ahead (+x) of a view facing +x, and the same goal seen from a view facing +y
    poses = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, math.pi / 2], [1.0, 0.0, 0.0]])
    lab = labels_from_poses(poses, np.array([2]))
    assert lab.euclid[:, 0] == pytest.approx([1.0, 1.0, 0.0])
    assert lab.bearing[0, 0] == pytest.approx(0.0, abs=1e-6)
    assert lab.bearing[1, 0] == pytest.approx(-math.pi / 2)  # to the right of a view facing +y
    assert lab.dyaw[1, 0] == pytest.approx(-math.pi / 2)
    assert x_of_bearing(np.array([0.0]))[0] == pytest.approx(0.5)
    assert x_of_bearing(np.array([math.radians(60)]))[0] == pytest.approx(0.0, abs=1e-6)  # left border at HFOV/2


def test_lavn_floor_pose_matches_the_sim_writer():
    # sim_worker.demos.lavn_writer: habitat position (x, z_up, -y) and heading yaw - pi/2
    x, y, yaw = 1.5, -2.0, 0.3
    assert lavn_floor_pose([x, 1.25, -y], yaw - math.pi / 2) == pytest.approx((x, y, yaw))


def test_make_pairs_labels_and_ambiguous_band():
    poses = np.array([[0, 0, 0], [-0.5, 0, 0], [-1.1, 0, 0], [-0.5, 0, math.radians(35)], [-5, 0, 0]], float)
    lab = labels_from_poses(poses, np.array([0]), los=np.ones((5, 1), bool))
    group = ViewGroup("h", np.zeros((5, 4, 8, 8), np.float32), None, np.array([0]), lab)
    ps = make_pairs([group], [10])
    assert list(ps.cur) == [11, 12, 13, 14] and set(ps.goal) == {10}  # the goal view is not paired with itself
    assert list(ps.stop) == [1, 0, 0, 0]
    assert list(ps.stop_w) == [1, 0, 0, 1]  # 1.1 m and 35 deg are too close to the boundary to teach either way
    assert list(ps.near) == [1, 1, 1, 0]  # the goal point ahead, in sight, within 3 m
    assert ps.x[0] == pytest.approx(0.5) and ps.x[2] > 0.5  # turned left: the goal lies right of centre
    wide = make_pairs([group], [10], stop_yaw_deg=60.0)  # 35 deg off within 0.5 m: a positive at 60
    assert list(wide.stop) == [1, 0, 1, 0] and list(wide.stop_w) == [1, 0, 1, 1]
    with pytest.raises(ValueError, match="stop_yaw_deg"):
        GoalTrainConfig(stop_yaw_deg=2.0)
    far = make_pairs([group], [10], near_radius_m=5.0)  # the view 5 m behind the goal point, facing it: near at 5 m
    assert list(far.near) == [1, 1, 1, 1] and list(far.near_w) == [1, 1, 1, 1]
    assert list(make_pairs([group], [10], near_radius_m=4.7).near_w) == [1, 1, 1, 0]  # within the 0.5 m band
    with pytest.raises(ValueError, match="near_radius_m"):
        GoalTrainConfig(near_radius_m=0.5)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.integers(0, 5), min_size=2, max_size=40), st.lists(st.integers(0, 5), min_size=2, max_size=40))
def test_roc_auc_equals_sklearn_with_ties(pos, neg):
    from sklearn.metrics import roc_auc_score  # here, not at the top: every xdist worker collects this file (1.7 s)

    p, n = np.array(pos, float), np.array(neg, float)
    y = np.r_[np.ones(len(p)), np.zeros(len(n))]
    assert roc_auc(p, n) == pytest.approx(roc_auc_score(y, np.r_[p, n]))


def test_roc_auc_of_one_class_is_nan():
    assert math.isnan(roc_auc(np.array([0.3]), np.array([])))


def test_stop_weights_scale_only_the_hard_negatives():
    # one corridor facing +x: views 0-3 m behind a goal at x = 3, so every class (pos, hard, ambiguous band) occurs
    poses = np.c_[np.linspace(0.0, 3.0, 31), np.zeros(31), np.zeros(31)]
    lab = labels_from_poses(poses, np.array([30]))
    pairs = make_pairs([ViewGroup("h", None, None, np.array([30]), lab)], [0])
    hard = pair_classes(pairs)["hard"]
    assert hard.any() and (~hard).any()
    w = stop_weights(pairs, 5.0)
    np.testing.assert_array_equal(w[~hard], pairs.stop_w[~hard])
    np.testing.assert_array_equal(w[hard], 5.0 * pairs.stop_w[hard])
    assert (w[hard] == 0).any() and (w[hard] == 5.0).any()  # the band just past 1 m stays out of the loss
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="hard_weight"):
            stop_weights(pairs, bad)


def test_goalnet_shapes_and_training_separates_a_learnable_signal():
    torch.manual_seed(0)
    enc = Encoder(3, 8)
    rng = np.random.default_rng(0)
    # views whose depth says how far they are from the goal: the head must learn to read it
    n = 40
    poses = np.c_[rng.uniform(0, 4, n), np.zeros(n), np.zeros(n)]
    rgbd = rng.uniform(0, 1, (n, 4, 48, 64)).astype(np.float32)
    rgbd[:, 3] = (1.0 + poses[:, :1, None]) / 10.0
    lab = labels_from_poses(poses, np.arange(0, n, 5))
    groups = [ViewGroup("h", rgbd, None, np.arange(0, n, 5), lab)]
    feats, off = group_features(enc, groups)
    assert feats.cells.shape[1:] == (64, 2 * 2) and feats.emb.shape == (n, 128)
    net = GoalNet(128, 4, 32)
    assert net.net[1].in_features == pair_dim(128, 4)
    pairs = make_pairs(groups, off)
    trained, losses = train_goalnet(feats, pairs, GoalTrainConfig(epochs=30, batch=64, hidden=32))
    assert losses[-1] < losses[0]
    with torch.no_grad():
        out = trained(feats.index(torch.from_numpy(pairs.cur)), feats.index(torch.from_numpy(pairs.goal)))
    p_stop = torch.sigmoid(out[:, 0]).numpy()
    assert roc_auc(p_stop[pairs.stop > 0.5], p_stop[(pairs.stop < 0.5) & (pairs.euclid > 1.5)]) > 0.9
    view = encode_views(enc, torch.from_numpy(rgbd[:2]))
    assert torch.allclose(view.emb, enc(torch.from_numpy(rgbd[:2, :3])), atol=1e-5)  # the agent's embedding


def test_side_weights_keep_the_previous_side():
    logits = torch.full((1, 32), -10.0)
    logits[0, 1], logits[0, 30] = 2.0, 2.2  # two border modes, the right one a little more likely
    net = WayNet(WayNetVariant("rgbd", False), 8)
    plain = net.decode(torch.cat([logits, torch.zeros(1, 24)], 1))
    assert plain[0, 0] > 0.9
    kept = net.decode(torch.cat([logits, torch.zeros(1, 24)], 1), torch.tensor([0.1]), 1.0)
    assert kept[0, 0] < 0.1  # the previous waypoint was on the left: stay there
    centre = net.decode(torch.cat([logits, torch.zeros(1, 24)], 1), torch.tensor([0.5]), 1.0)
    assert centre[0, 0] > 0.9  # a centred previous waypoint favours no side
    w = side_weights(4, np.array([0.9, 0.5], np.float32), np.array([1.0, 1.0], np.float32))
    assert w.tolist() == [[1.0, 1.0, 2.0, 2.0], [1.0, 1.0, 1.0, 1.0]]


def test_range_output_learns_the_distance_and_survives_save_and_load(tmp_path):
    from agent_worker.nn.goalnet import load_goal_matcher, save_goal_matcher
    from agent_worker.training.goal import judge

    torch.manual_seed(0)
    enc = Encoder(3, 8)
    rng = np.random.default_rng(1)
    n = 60
    poses = np.c_[rng.uniform(0, 5, n), np.zeros(n), np.zeros(n)]  # all facing +x along one corridor
    rgbd = rng.uniform(0, 1, (n, 4, 48, 64)).astype(np.float32)
    rgbd[:, 3] = (1.0 + poses[:, :1, None]) / 10.0  # depth tells where along the corridor a view was taken
    goals = np.arange(0, n, 4)
    lab = labels_from_poses(poses, goals, los=np.ones((n, len(goals)), bool))
    groups = [ViewGroup("h", rgbd, None, goals, lab)]
    feats, off = group_features(enc, groups)
    pairs = make_pairs(groups, off)
    assert pairs.x_w.sum() > 100  # goals ahead, in sight, 0.3-5 m: the pairs that train column and range
    net, _ = train_goalnet(feats, pairs, GoalTrainConfig(epochs=60, batch=64, hidden=32))
    assert net.outputs == 4
    j = judge(net, feats, pairs, 0.5)
    assert j["range_median_rel_error"] < 0.35
    save_goal_matcher(net, tmp_path, alpha_m=0.9, alpha_k=0.4, report={})
    loaded, alpha = load_goal_matcher(tmp_path)
    assert loaded.outputs == 4 and alpha == {"alpha_m": 0.9, "alpha_k": 0.4}
    cur, goal = feats.index(torch.from_numpy(pairs.cur[:8])), feats.index(torch.from_numpy(pairs.goal[:8]))
    with torch.no_grad():
        assert torch.allclose(GoalNet.decode(loaded(cur, goal))[3], GoalNet.decode(net(cur, goal))[3], rtol=1e-2)


def test_three_output_heads_still_load_and_have_no_range():
    old = GoalNet(128, 4, 32, outputs=3).eval()
    out = old.net[-1].out_features
    assert out == 3
    p_stop, p_near, x, rng = GoalNet.decode(torch.zeros(2, 3))
    assert torch.isnan(rng).all() and torch.allclose(p_stop, torch.full((2,), 0.5))
    with pytest.raises(ValueError, match="outputs"):
        GoalNet(128, 4, 32, outputs=5)


def test_cross_pairing_reads_where_goal_cells_appear_and_survives_save_and_load(tmp_path):
    """``pairing=cross`` adds the K x K cell cosines: a goal view shifted by one cell column is told apart from the
    same view unshifted, which the per-cell comparison alone scores the same as any other mismatch."""
    from agent_worker.nn.goalnet import load_goal_matcher, save_goal_matcher
    from agent_worker.nn.goalnet import ViewFeatures, pair_features

    torch.manual_seed(0)
    k = 4
    cells = torch.nn.functional.normalize(torch.randn(1, 8, k), dim=1)
    view = ViewFeatures(torch.ones(1, 128) / 128**0.5, cells, cells.mean(2), torch.zeros(1, 48))
    shifted = ViewFeatures(view.emb, cells.roll(1, dims=2), view.pooled, view.depth)
    basic, cross = pair_features(view, shifted), pair_features(view, shifted, "cross")
    assert cross.shape[1] == basic.shape[1] + k * k == pair_dim(128, k, "cross")
    sim = cross[0, basic.shape[1]:].view(k, k)
    assert torch.allclose(sim, cells[0].T @ cells.roll(1, dims=2)[0], atol=1e-6)
    assert torch.allclose(sim.diagonal(1), torch.ones(k - 1), atol=1e-5)  # each cell found one column over
    net = GoalNet(128, k, 16, pairing="cross").eval()
    save_goal_matcher(net, tmp_path, alpha_m=0.9, alpha_k=0.5, report={})
    loaded, _ = load_goal_matcher(tmp_path)
    assert loaded.pairing == "cross"
    with torch.no_grad():
        assert torch.allclose(loaded(view, shifted), net(view, shifted), atol=1e-2)
    with pytest.raises(ValueError, match="pairing"):
        GoalNet(128, k, 16, pairing="sideways")
    cfg = json.loads((tmp_path / "goal_matcher.json").read_text())
    (tmp_path / "goal_matcher.json").write_text(json.dumps({**cfg, "pairing": "sideways"}))
    with pytest.raises(ValueError, match="goal_matcher.json: not a goal-matcher config"):
        load_goal_matcher(tmp_path)


def test_an_ensemble_averages_its_members_outputs_and_names_what_it_lacks(tmp_path):
    from agent_worker.nn.goalnet import ViewFeatures, load_goal_matcher, save_goal_matcher

    torch.manual_seed(0)
    a, b = (ViewFeatures(torch.nn.functional.normalize(torch.randn(3, 128), dim=1),
                         torch.nn.functional.normalize(torch.randn(3, 8, 4), dim=1), torch.randn(3, 8),
                         torch.rand(3, 48)) for _ in range(2))
    heads = [GoalNet(128, 4, 16, pairing="cross").eval() for _ in range(3)]
    for n, (net, where) in enumerate(zip(heads, ("one", "two", "three"))):
        (tmp_path / where).mkdir()
        save_goal_matcher(net, tmp_path / where, alpha_m=0.9, alpha_k=0.3, report={})
        if n:
            (tmp_path / where / "goal_matcher.pt").rename(tmp_path / "one" / f"goal_matcher_m{n}.pt")
    cfg = json.loads((tmp_path / "one" / "goal_matcher.json").read_text())
    (tmp_path / "one" / "goal_matcher.json").write_text(json.dumps({**cfg, "members": ["goal_matcher_m1.pt", "goal_matcher_m2.pt"]}))
    ensemble, _ = load_goal_matcher(tmp_path / "one")
    with torch.no_grad():
        mean = torch.stack([h(a, b) for h in heads]).mean(0)
        assert len(ensemble.members) == 2 and not ensemble.training
        assert torch.allclose(ensemble(a, b), mean, atol=1e-2)  # weights stored as float16
        assert not torch.allclose(ensemble(a, b), heads[0](a, b), atol=1e-2)
        (tmp_path / "saved").mkdir()
        save_goal_matcher(ensemble, tmp_path / "saved", alpha_m=0.9, alpha_k=0.3, report={})
        again, _ = load_goal_matcher(tmp_path / "saved")
        assert len(again.members) == 2 and torch.allclose(again(a, b), ensemble(a, b), atol=1e-3)
        (tmp_path / "saved" / "goal_matcher_m1.pt.bak").write_bytes(b"not a member")
        save_goal_matcher(heads[0], tmp_path / "saved", alpha_m=0.9, alpha_k=0.3, report={})  # one head replaces it
        assert sorted(p.name for p in (tmp_path / "saved").glob("goal_matcher_m*")) == ["goal_matcher_m1.pt.bak"]
        single, _ = load_goal_matcher(tmp_path / "saved")
        assert not single.members and torch.allclose(single(a, b), heads[0](a, b), atol=1e-2)
    (tmp_path / "one" / "goal_matcher_m2.pt").unlink()
    with pytest.raises(FileNotFoundError, match="goal_matcher_m2.pt"):
        load_goal_matcher(tmp_path / "one")
    (tmp_path / "one" / "goal_matcher.json").write_text(json.dumps({**cfg, "members": ["../elsewhere.pt"]}))
    with pytest.raises(ValueError, match="members"):
        load_goal_matcher(tmp_path / "one")


def test_train_goal_offers_every_pairing_the_head_knows():
    """The CLI lists its choices without importing torch; they must be GoalNet's."""
    from agent_worker.nn.goalnet import PAIRINGS
    from services.cli import build_parser

    sub = next(a for a in build_parser()._actions if a.dest == "command")
    [pairing] = [a for a in sub.choices["train-goal"]._actions if a.dest == "pairing"]
    assert tuple(pairing.choices) == PAIRINGS

"""`feudalnav train --preset tiny` end to end on a synthetic LAVN-layout folder, then the agent it feeds."""

import json
import math
import shutil

import numpy as np
import pytest
import torch

from agent_worker.feudalnav.agent import act_batch, make_agent
from agent_worker.data.lavn import read_demonstrations
from agent_worker.data.synthetic_lavn import SyntheticSpec, write_synthetic_lavn
from agent_worker.nn.goalnet import load_goal_matcher
from agent_worker.training.pipeline import TimeBudgetExceeded, Trainer, versioned
from services.cli import main
from services.nav_types import Action, Observation

@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    demos = tmp_path_factory.mktemp("demos")
    out = tmp_path_factory.mktemp("weights")
    write_synthetic_lavn(demos, SyntheticSpec(n_envs=3, trajs_per_env=2, frames_per_traj=24, seed=3,
                                              lossless_depth=True))
    args = ["train", "--preset", "tiny", "--demos", str(demos), "--out", str(out), "--no-progress"]
    # a zero time budget stops at the first checkpoint (exit 3); --resume then finishes the run
    assert main([*args, "--max-minutes", "0"]) == 3
    assert json.loads((out / "_work" / "state.json").read_text())["done"] == []
    # interrupted inside SMoG's second epoch, a resumed run continues from the first epoch's checkpoint
    calls = {"n": 0}
    original = Trainer._check_time

    def stop_on_fifth(self):  # calls: index, clusters, smog stage, smog epoch 1, smog epoch 2
        calls["n"] += 1
        if calls["n"] == 5:
            raise TimeBudgetExceeded("test interruption")
        original(self)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(Trainer, "_check_time", stop_on_fifth)
        assert main([*args, "--resume"]) == 3
    first_epoch = torch.load(out / "_work" / "smog.ckpt", weights_only=False)
    assert first_epoch["epoch"] == 1
    assert main([*args, "--resume"]) == 0
    losses = json.loads((out / "_work" / "state.json").read_text())["metrics"]["losses"]["smog"]
    assert len(losses) == 2 and losses[0] == pytest.approx(first_epoch["losses"][0])
    return demos, out


def _obs(frame):
    return Observation(frame.load_rgb(), frame.load_depth())


def test_weights_manifest_reads_what_export_writes_and_names_what_is_wrong(trained):
    from agent_worker.nn.manifest import WeightsManifest
    from agent_worker.training.config import PRESETS

    _, out = trained
    manifest = WeightsManifest.load(out / "manifest.json")
    tiny = PRESETS["tiny"]
    assert (manifest.preset, manifest.image_size, manifest.mpm, manifest.waynet_variants) == (
        "tiny", tiny.image_size, tiny.mpm, tiny.waynet_variants)
    assert manifest.to_dict() == json.loads((out / "manifest.json").read_text())
    old = {k: v for k, v in manifest.to_dict().items() if k not in ("waynet_head", "worker_waypoint", "imitator_hidden")}
    assert WeightsManifest.from_dict(old).waynet_head == {"kind": "regression"}  # what weights before the field had
    with pytest.raises(ValueError, match="missing.*'width'"):
        WeightsManifest.from_dict({k: v for k, v in old.items() if k != "width"})
    with pytest.raises(ValueError, match="malformed"):
        WeightsManifest.from_dict({**old, "image_size": [64]})


def test_outputs_and_report(trained):
    _, out = trained
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["preset"] == "tiny" and manifest["waynet_variants"] == ["rgbd_mpm"]
    for name in ("encoder.pt", "imitator.pt", "waynet_rgbd_mpm.pt", "worker.pt", "matcher_calibration.json",
                 "REPORT.md", "losses.png", "figure5_latent_vs_true.png"):
        assert (out / name).is_file(), name
    assert sum(f.stat().st_size for f in out.glob("*.pt")) < 60 * 2**20
    report = (out / "REPORT.md").read_text()
    for section in ("Clusters", "Matcher confidence", "Figure 5", "median px error", "classifier accuracy"):
        assert section in report
    state = json.loads((out / "_work" / "state.json").read_text())
    assert state["done"][-1] == versioned("export")
    assert set(state["metrics"]["figure5"]["models"]) == {"smog", "contrastive", "untrained"}
    assert 0.0 <= state["metrics"]["worker"]["accuracy"] <= 1.0


def test_resume_after_completion_is_a_no_op(trained):
    demos, out = trained
    before = (out / "encoder.pt").stat().st_mtime_ns
    assert main(["train", "--preset", "tiny", "--demos", str(demos), "--out", str(out), "--resume",
                 "--no-progress"]) == 0
    assert (out / "encoder.pt").stat().st_mtime_ns == before


def test_agent_loads_and_acts(trained):
    demos, out = trained
    traj = read_demonstrations(demos)[0]
    for options in ({}, {"worker": "det"}, {"goal_matching": False}, {"matcher": "orb"}):
        agent = make_agent(checkpoint=str(out), **options)
        agent.reset(_obs(traj.frames[-1]), seed=0)
        actions = [agent.act(_obs(f)) for f in traj.frames[:6]]
        assert all(isinstance(a, Action) for a in actions)
        assert agent.mpm.steps == 6 and agent.mpm.density.sum() > 0
        assert agent.last is not None and 0 <= agent.last.goal_confidence <= 1
    # ORB (the paper's shape): the goal view itself is matched with high confidence and overrides WayNet's waypoint
    agent = make_agent(checkpoint=str(out), matcher="orb")
    goal = _obs(traj.frames[3])
    agent.reset(goal, seed=0)
    agent.act(goal)
    assert agent.last.goal_confidence >= 0.7
    assert agent.last.waypoint != agent.last.waynet_waypoint
    # it stops there once the goal fills the view (a near goal: depth under 1 m)
    near = Observation(goal.rgb, np.full_like(goal.depth, 0.5))
    agent.reset(near, seed=0)
    assert agent.act(near) == Action.STOP


def test_learned_matcher_thresholds_come_from_the_checkpoint(trained, tmp_path):
    demos, out = trained
    traj = read_demonstrations(demos)[0]
    cfg = json.loads((out / "goal_matcher.json").read_text())
    agent = make_agent(checkpoint=str(out))
    assert agent.options.matcher == "learned"
    assert (agent.alpha_m, agent.alpha_k) == (cfg["alpha_m"], cfg["alpha_k"])
    assert make_agent(checkpoint=str(out), alpha_m=0.25).alpha_m == 0.25  # an explicit option wins
    # a copy of the checkpoint whose stored alpha_m is 0 stops at once; 1.0 (P < 1) never stops
    for alpha_m, stops in ((0.0, True), (1.0, False)):
        ck = tmp_path / f"ck_{alpha_m}"
        shutil.copytree(out, ck)
        (ck / "goal_matcher.json").write_text(json.dumps({**cfg, "alpha_m": alpha_m}))
        agent = make_agent(checkpoint=str(ck))
        agent.reset(_obs(traj.frames[3]), seed=0)
        acts = [agent.act(_obs(f)) for f in traj.frames[:4]]
        assert (acts[0] == Action.STOP) is stops and (Action.STOP in acts) is stops
        assert 0.0 <= agent.last_goal_confidence <= 1.0
    with pytest.raises(ValueError, match="matcher must be one of"):
        make_agent(checkpoint=str(out), matcher="superglue")
    bare = tmp_path / "no_goal_matcher"
    shutil.copytree(out, bare)
    (bare / "goal_matcher.pt").unlink()
    with pytest.raises(FileNotFoundError, match="train-goal"):
        make_agent(checkpoint=str(bare))
    assert make_agent(checkpoint=str(bare), matcher="orb").alpha_m == 0.7  # ORB keeps the paper's thresholds


def test_interventions_edit_the_mpm_at_a_landmark(trained):
    demos, out = trained
    traj = read_demonstrations(demos)[0]
    agent = make_agent(checkpoint=str(out), goal_matching=False)
    agent.reset(_obs(traj.frames[-1]), seed=0)
    for f in traj.frames[:8]:
        agent.act(_obs(f))
    assert agent.landmarks.nodes and agent.landmarks.steps == 8
    node = agent.landmarks.nodes[0]
    px = [int(round(v)) for v in agent.mpm.to_pixels(node.latent_xy)]
    before = float(agent.mpm.density[px[1], px[0]])
    agent.intervene({"node_id": 0, "kind": "away", "intervention_id": "i1"})
    filled = float(agent.mpm.density[px[1], px[0]])
    agent.intervene({"node_id": 0, "kind": "toward", "intervention_id": "i2"})
    assert filled >= before and filled > 0 and float(agent.mpm.density[px[1], px[0]]) == 0.0
    with pytest.raises(ValueError, match="node_id 99"):
        agent.intervene({"node_id": 99, "kind": "toward"})
    with pytest.raises(ValueError, match="node_id"):
        agent.intervene({"kind": "toward"})
    with pytest.raises(ValueError, match="toward"):
        agent.intervene({"node_id": 0, "kind": "sideways"})


def test_a_toward_click_with_the_beacon_steers_to_the_node_and_scans_there(trained):
    demos, out = trained
    traj = read_demonstrations(demos)[0]
    plain, beacon = (make_agent(checkpoint=str(out), goal_matching=False, feedback_beacon=on) for on in (False, True))
    for agent in (plain, beacon):
        agent.reset(_obs(traj.frames[-1]), seed=0)
        for f in traj.frames[:8]:
            agent.act(_obs(f))
        agent.intervene({"node_id": 0, "kind": "toward", "intervention_id": "t"})
    assert plain.beacon.target is None  # the paper's click edits the MPM only
    # the graph and the steering frame differ by the forward moves taken back (0.25 m each)
    slack = 0.25 * beacon.unstuck.bumps + 1e-9
    assert math.dist(beacon.beacon.target, beacon.landmarks.nodes[0].position_m) <= slack
    assert beacon.beacon.node_id == 0
    beacon.intervene({"node_id": 0, "kind": "away", "intervention_id": "a"})
    assert beacon.beacon.target is None
    beacon.home.pose = (5.0, 0.0, 0.0)  # the node (near the start) is behind the agent: the waypoint turns
    beacon.beacon.target, beacon.beacon.node_id = (0.0, 0.0), 0
    beacon.act(_obs(traj.frames[8]))
    assert beacon.last.waypoint[0] in (0.0, 1.0)  # at the border toward the turn
    beacon.home.pose = (*beacon.beacon.target, 0.0)  # there: dropped, and a turn in place starts
    beacon.look.cancel()
    assert beacon.act(_obs(traj.frames[9])) == Action.TURN_LEFT and beacon.look.scans == 1
    assert beacon.episode_info()["beacons_reached"] == 1 and beacon.beacon.target is None


def test_act_batch_matches_single_steps(trained):
    demos, out = trained
    traj = read_demonstrations(demos)[1]
    agents = [make_agent(checkpoint=str(out), goal_matching=False) for _ in range(3)]
    singles = [make_agent(checkpoint=str(out), goal_matching=False) for _ in range(3)]
    goal = _obs(traj.frames[-1])
    for a in agents + singles:
        a.reset(goal, seed=0)
    obs = [_obs(traj.frames[i]) for i in range(3)]
    batched = act_batch(agents, obs)
    assert batched == [s.act(o) for s, o in zip(singles, obs)]


def test_option_and_checkpoint_errors(trained, tmp_path):
    _, out = trained
    with pytest.raises(ValueError, match="unknown FeudalNav options"):
        make_agent(checkpoint=str(out), colour="blue")
    with pytest.raises(ValueError, match="no WayNet variant '3rgbd_mpm'"):
        make_agent(checkpoint=str(out), waynet_input="3rgbd")
    with pytest.raises(FileNotFoundError, match="feudalnav train"):
        make_agent(checkpoint=str(tmp_path / "nothing"))
    agent = make_agent(checkpoint=str(out))
    with pytest.raises(RuntimeError, match="before reset"):
        agent.act(_obs(read_demonstrations(trained[0])[0].frames[0]))


def test_resume_of_an_older_format_redoes_only_waynet_worker_export(trained, tmp_path):
    import shutil

    demos, out = trained
    old = tmp_path / "old"
    shutil.copytree(out, old)
    work = old / "_work"
    # what format-1 code left: unversioned markers and checkpoints of the WayNet, worker and export stages
    state = json.loads((work / "state.json").read_text())
    rename = {versioned("waynet_rgbd_mpm"): "waynet_rgbd_mpm", versioned("worker"): "worker",
              versioned("export"): "export"}
    state["done"] = [rename.get(n, n) for n in state["done"]]
    state["seconds"] = {rename.get(k, k): v for k, v in state["seconds"].items()}
    (work / "state.json").write_text(json.dumps(state))
    for f in work.glob(f"*_v{2}.*"):
        f.rename(work / f.name.replace("_v2.", "."))
    kept = {f: (work / f).stat().st_mtime_ns for f in ("frames.npz", "clusters.npy", "smog_encoder.pt",
                                                        "features.npy", "mpm_crops.npy")}
    assert main(["train", "--preset", "tiny", "--demos", str(demos), "--out", str(old), "--resume",
                 "--no-progress"]) == 0
    state = json.loads((work / "state.json").read_text())
    assert state["done"][:7] == ["index", "clusters", "smog", "contrastive", "features", versioned("figure5"), "mpm"]
    # the goal matcher reads only the encoder and BC only the demonstrations: kept, while the WayNet, worker and
    # export stages are redone
    assert state["done"][7:] == ["goal_matcher", "bc", versioned("waynet_rgbd_mpm"), versioned("worker"),
                                 versioned("export")]
    assert set(state["metrics"]["superseded_stage_seconds"]) == {"waynet_rgbd_mpm", "worker", "export"}
    assert all((work / f).stat().st_mtime_ns == t for f, t in kept.items())  # earlier stages were not redone
    assert json.loads((old / "manifest.json").read_text())["format_version"] == 2
    assert "accuracy_waynet_waypoint" in state["metrics"]["worker"]
    make_agent(checkpoint=str(old))


def test_agent_loads_a_format_1_checkpoint(trained, tmp_path):
    """Weights written before the bins head (format 1: regression WayNet, worker waypoint - 0.5) still load."""
    import shutil

    from agent_worker.nn.waynet import WayNet, WayNetVariant
    from agent_worker.nn.worker import WorkerNet

    demos, out = trained
    old = tmp_path / "fmt1"
    shutil.copytree(out, old, ignore=shutil.ignore_patterns("_work"))
    manifest = json.loads((old / "manifest.json").read_text())
    for key in ("waynet_head", "worker_waypoint"):
        manifest.pop(key)
    manifest["format_version"] = 1
    (old / "manifest.json").write_text(json.dumps(manifest))
    torch.save(WayNet(WayNetVariant(), manifest["width"], head="regression").state_dict(), old / "waynet_rgbd_mpm.pt")
    torch.save(WorkerNet(tuple(manifest["depth_grid"])).state_dict(), old / "worker.pt")
    agent = make_agent(checkpoint=str(old))
    assert agent.models.waynet.head_kind == "regression" and agent.models.worker.waypoint_scale == "centred"
    traj = read_demonstrations(demos)[0]
    agent.reset(_obs(traj.frames[-1]), seed=0)
    assert act_batch([agent], [_obs(traj.frames[0])])[0] in tuple(Action)


def test_goal_views_then_train_goal_on_a_checkpoint(trained, tmp_path):
    """`feudalnav goal-views` (sim side) feeds `feudalnav train-goal` (agent side); both resume or refuse clearly."""
    import numpy as np

    _, out = trained
    data, views = tmp_path / "data", tmp_path / "views"
    args = ["goal-views", "--split", "val", "--houses", "1", "--goals-per-house", "3", "--processes", "1",
            "--data-dir", str(data), "--out", str(views)]
    assert main(args) == 0
    [npz] = sorted(views.glob("*.npz"))
    with np.load(npz) as z:
        poses, gi = z["poses"], z["goal_index"]
        assert len(gi) == 3 and z["rgb"].shape[1:] == (90, 120, 3)
        d = np.hypot(*(poses[gi][None, :, :2] - poses[:, None, :2]).transpose(2, 0, 1))
        assert np.allclose(z["euclid"], d, atol=1e-4)
        assert (z["geodesic"] >= z["euclid"] - 1e-3).all()  # a geodesic is never shorter than the straight line
    mtime = npz.stat().st_mtime_ns
    assert main(args) == 0 and npz.stat().st_mtime_ns == mtime  # a rerun keeps what was written
    # another seed would mix two datasets in one folder: refused, the file kept
    with pytest.raises(FileExistsError, match="other settings"):
        main([*args, "--seed", "1"])
    assert npz.stat().st_mtime_ns == mtime
    ck = tmp_path / "ck"
    shutil.copytree(out, ck)
    for f in ("goal_matcher.pt", "goal_matcher.json"):
        (ck / f).unlink()
    assert main(["train-goal", "--checkpoint", str(ck), "--views", str(views), "--val-views", str(views),
                 "--epochs", "2", "--orb-pairs", "5", "--alpha-m", "0.6"]) == 0
    cfg = json.loads((ck / "goal_matcher.json").read_text())
    assert cfg["alpha_m"] == 0.6 and cfg["report"]["pairs_train"] > 0
    assert "<!-- goal-matcher:begin -->" in (ck / "REPORT.md").read_text()
    agent = make_agent(checkpoint=str(ck))
    assert agent.alpha_m == 0.6
    # the views' features were cached per encoder; a cached read gives what encoding again gives
    assert sorted(p.name.split(".")[0] for p in (views / ".features").glob("*.pt")) == [npz.stem]
    from agent_worker.feudalnav.models import load_state
    from agent_worker.training.goal import encode_goal_views
    from agent_worker.nn.smog import Encoder

    man = json.loads((ck / "manifest.json").read_text())
    enc = Encoder(3, int(man["width"]))
    load_state(enc, ck / "encoder.pt")
    size = tuple(man["image_size"])
    cached, _, groups = encode_goal_views(views, enc, size)
    fresh, _, fresh_groups = encode_goal_views(views, enc, size, cache=False)
    assert torch.allclose(cached.cells, fresh.cells, atol=1e-5) and torch.allclose(cached.emb, fresh.emb, atol=1e-5)
    assert np.array_equal(groups[0].labels.euclid, fresh_groups[0].labels.euclid)
    flipped, _, fgroups = encode_goal_views(views, enc, size, mirror=True)  # computed, then cached, with its mirror
    assert len(flipped.emb) == 2 * len(fresh.emb) and np.array_equal(fgroups[1].labels.bearing, -groups[0].labels.bearing)
    again, _, _ = encode_goal_views(views, enc, size, mirror=True)
    assert torch.equal(again.emb, flipped.emb)
    # mined views (`goal-views --from-runs` folders) join the training pairs; their stop loss has its own weight
    base = ["train-goal", "--checkpoint", str(ck), "--views", str(views), "--val-views", str(views), "--epochs", "1",
            "--orb-pairs", "5", "--alpha-m", "0.6", "--mined-views", str(views)]
    assert main([*base, "--mined-weight", "2", "--stop-radius", "0.8"]) == 0
    rep = json.loads((ck / "goal_matcher.json").read_text())["report"]
    assert rep["pairs_mined"] * 2 == rep["pairs_train"] and rep["mined_weight"] == 2 and rep["stop_radius_m"] == 0.8
    assert rep["positives_train"] < 2 * cfg["report"]["positives_train"]  # a smaller radius: fewer positives
    assert main([*base, "--mined-weight", "0"]) == 2 and main([*base, "--stop-radius", "0"]) == 2
    assert main([*base, "--stop-yaw", "1"]) == 2
    assert main([*base, "--ensemble", "0"]) == 2
    assert main([*base, "--ensemble", "2", "--near-radius", "4"]) == 0  # two seeds' heads, P(near) out to 4 m
    two = json.loads((ck / "goal_matcher.json").read_text())
    assert two["members"] == ["goal_matcher_m1.pt"] and two["report"]["ensemble"] == 2
    assert two["report"]["near_radius_m"] == 4 and len(load_goal_matcher(ck)[0].members) == 1
    assert main([*base, "--stop-yaw", "90"]) == 0  # wider: more positives (the mined pairs double them)
    wide = json.loads((ck / "goal_matcher.json").read_text())["report"]
    assert wide["stop_yaw_deg"] == 90 and wide["positives_train"] > 2 * cfg["report"]["positives_train"]
    traj = read_demonstrations(trained[0])[0]
    agent.reset(_obs(traj.frames[0]), seed=0)
    assert isinstance(agent.act(_obs(traj.frames[1])), Action)
    assert main(["train-goal", "--checkpoint", str(tmp_path / "none"), "--views", str(views),
                 "--val-views", str(views)]) == 2  # not a checkpoint: a clear error, exit 2


def test_only_waynet_adds_the_missing_no_mpm_variants_and_keeps_the_rest(trained, tmp_path):
    """`feudalnav train --only waynet`: the preset's no-MPM WayNet variants a checkpoint lacks are trained from the
    index alone and added (weights, manifest, REPORT section); the agent then runs that ablation row. A missing
    variant that reads the MPM is refused: it needs a whole run."""
    import dataclasses

    from agent_worker.nn.manifest import WeightsManifest
    from agent_worker.training.config import PRESETS

    demos, out = trained
    ck = tmp_path / "ck"
    shutil.copytree(out, ck, ignore=shutil.ignore_patterns("_work"))
    before = {f.name: f.read_bytes() for f in ck.glob("*.pt")}
    report = (ck / "REPORT.md").read_text()
    tiny = PRESETS["tiny"]
    args = ["train", "--preset", "tiny", "--demos", str(demos), "--out", str(ck), "--only", "waynet", "--no-progress"]
    with pytest.MonkeyPatch.context() as mp:
        mp.setitem(PRESETS, "tiny", dataclasses.replace(tiny, waynet_variants=(*tiny.waynet_variants, "rgb_nompm")))
        assert main(args) == 0
        assert main(args) == 0  # nothing missing any more: a no-op
    assert {f.name: f.read_bytes() for f in ck.glob("*.pt") if f.name != "waynet_rgb_nompm.pt"} == before
    assert WeightsManifest.load(ck / "manifest.json").waynet_variants == (*tiny.waynet_variants, "rgb_nompm")
    text = (ck / "REPORT.md").read_text()
    assert text.startswith(report.rstrip("\n")) and text.count("## WayNet variants added") == 1 and "| rgb_nompm |" in text
    agent = make_agent(checkpoint=str(ck), mpm=False, waynet_input="rgb", worker="det")
    frame = read_demonstrations(demos)[0].frames[0]
    agent.reset(_obs(frame), seed=0)
    assert isinstance(agent.act(_obs(frame)), Action)
    with pytest.MonkeyPatch.context() as mp:
        mp.setitem(PRESETS, "tiny", dataclasses.replace(tiny, waynet_variants=(*tiny.waynet_variants, "rgb_mpm")))
        with pytest.raises(ValueError, match=r"lacks \['rgb_mpm'\], which read the memory proxy map"):
            from agent_worker.training.pipeline import train

            train("tiny", demos, ck, progress=False, only="waynet")
    with pytest.raises(ValueError, match="is of preset 'tiny'"):
        train("full", demos, ck, progress=False, only="waynet")

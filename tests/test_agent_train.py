"""`feudalnav train --preset tiny` end to end on a synthetic LAVN-layout folder, then the agent it feeds."""

import json

import numpy as np
import pytest
import torch

from agent_worker.feudalnav.agent import act_batch, make_agent
from agent_worker.lavn import read_demonstrations
from agent_worker.synthetic_lavn import SyntheticSpec, write_synthetic_lavn
from agent_worker.train import TimeBudgetExceeded, Trainer, versioned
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
    for options in ({}, {"worker": "det"}, {"goal_matching": False}):
        agent = make_agent(checkpoint=str(out), **options)
        agent.reset(_obs(traj.frames[-1]), seed=0)
        actions = [agent.act(_obs(f)) for f in traj.frames[:6]]
        assert all(isinstance(a, Action) for a in actions)
        assert agent.mpm.steps == 6 and agent.mpm.density.sum() > 0
        assert agent.last is not None and 0 <= agent.last.goal_confidence <= 1
    # the goal view itself is matched with high confidence and overrides WayNet's waypoint
    agent = make_agent(checkpoint=str(out))
    goal = _obs(traj.frames[3])
    agent.reset(goal, seed=0)
    agent.act(goal)
    assert agent.last.goal_confidence >= 0.7
    assert agent.last.waypoint != agent.last.waynet_waypoint
    # it stops there once the goal fills the view (a near goal: depth under 1 m)
    near = Observation(goal.rgb, np.full_like(goal.depth, 0.5))
    agent.reset(near, seed=0)
    assert agent.act(near) == Action.STOP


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
    assert state["done"][7:] == [versioned("waynet_rgbd_mpm"), versioned("worker"), versioned("export")]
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

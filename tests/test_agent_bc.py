"""The behaviour-cloning baseline (`bc`) end to end on the tiny preset: its labelling, `feudalnav train`'s stage bc
(resumed inside its epochs), the agent in process and through the agent worker, batched."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

import agent_worker.bc.agent as bc_agent
from agent_worker.data.lavn import read_demonstrations, read_trajectory
from agent_worker.data.synthetic_lavn import SyntheticSpec, write_synthetic_lavn
from agent_worker.training.pipeline import TimeBudgetExceeded, Trainer
from agent_worker.training.bc import demo_legs
from agent_worker.serve.worker import AgentServer, batch_function
from services import messages as m
from services.agent_registry import make_agent
from services.cli import main
from services.nav_types import Action, Observation


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    demos, out = tmp_path_factory.mktemp("bc-demos"), tmp_path_factory.mktemp("bc-weights")
    write_synthetic_lavn(demos, SyntheticSpec(n_envs=3, trajs_per_env=2, frames_per_traj=24, seed=5, lossless_depth=True))
    args = ["train", "--preset", "tiny", "--demos", str(demos), "--out", str(out), "--no-progress"]
    original, calls = Trainer._bc_epoch, {"n": 0}

    def stop_in_second_epoch(self, *a, **k):  # type: ignore[no-untyped-def]
        calls["n"] += 1
        if calls["n"] == 2:
            raise TimeBudgetExceeded("test interruption")
        return original(self, *a, **k)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(Trainer, "_bc_epoch", stop_in_second_epoch)
        assert main(args) == 3
    import torch

    first = torch.load(out / "_work" / "bc_concat.ckpt", weights_only=False)
    assert first["epoch"] == 1
    assert main([*args, "--resume"]) == 0
    state = json.loads((out / "_work" / "state.json").read_text())
    assert state["done"][-2:] == ["bc", "export_v2"]
    assert len(state["metrics"]["bc"]["losses"]) == 2 and state["metrics"]["bc"]["losses"][0] == first["losses"][0]
    return demos, out


def _obs(frame) -> Observation:  # type: ignore[no-untyped-def]
    return Observation(frame.load_rgb(), frame.load_depth())


def _write_node_images(folder: Path, n: int) -> None:
    for i in range(n):
        cv2.imwrite(str(folder / f"rgb_{i:05d}.jpg"), np.full((12, 16, 3), 10 * i, np.uint8))
        cv2.imwrite(str(folder / f"depth_{i:05d}.png"), np.full((12, 16), 1000, np.uint16))


def test_legs_end_where_the_teleoperator_reached_its_target_and_stop_is_within_1_m(tmp_path: Path) -> None:
    folder = tmp_path / "traj_house_0"
    folder.mkdir()
    n = 12
    _write_node_images(folder, n)
    # target A for nodes 0-5, reached at node 6 (reason goal); target B abandoned at node 9 (no progress); C to the end
    targets = ["A"] * 6 + ["B"] * 3 + ["C"] * 3
    reasons = ["path"] * 6 + ["goal"] + ["path"] * 5
    xy = {"A": [2.0, 0.0], "B": [9.0, 9.0], "C": [-5.0, 0.0]}
    graph = {f"node{i}": {"img_path": f"rgb_{i:05d}.jpg", "depth_path": f"depth_{i:05d}.png",
                          "location": [0.25 * i, 0.0, 0.0], "orientation": 0.0, "click_point": [8, 6],
                          "reason": reasons[i], "target": xy[targets[i]]} for i in range(n)}
    graph.update(actions=["move_forward"] * 5 + ["turn_left"] + ["move_forward"] * 6, env_name="house")
    (folder / "worker_graph.json").write_text(json.dumps(graph))
    traj = read_trajectory(folder)
    [leg] = demo_legs([traj], stride=1, cap=100)
    assert leg.nodes == (0, 1, 2, 3, 4, 5, 6) and leg.goal == 6  # the arrival pose is the goal (and the last step)
    stop, fwd, left = int(Action.STOP), int(Action.MOVE_FORWARD), int(Action.TURN_LEFT)
    # node k lies 0.25 * (6 - k) m from the goal: within 1 m from node 2 on
    assert leg.labels == (fwd, fwd, stop, stop, stop, stop, stop)
    [strided] = demo_legs([traj], stride=4, cap=100)
    assert strided.nodes == (0, 4, 6)
    assert demo_legs([traj], stride=1, cap=6) == []  # the cap cuts the leg before its arrival
    # without per-node targets (real LAVN): one leg per trajectory, the last frame its goal
    for node in graph.values():
        if isinstance(node, dict):
            node.pop("target")
    (folder / "worker_graph.json").write_text(json.dumps(graph))
    [whole] = demo_legs([read_trajectory(folder)], stride=1, cap=100)
    assert whole.goal == n - 1 and whole.labels[:7] == (fwd,) * 5 + (left, fwd) and whole.labels[-1] == stop


@pytest.mark.parametrize("goal_input", ["concat", "siamese"])
def test_acting_step_by_step_is_the_sequence_the_network_was_trained_on(goal_input: str) -> None:
    import torch

    from agent_worker.nn.bcnet import BCNet

    torch.manual_seed(0)
    net = BCNet(goal_input, width=8, hidden=16).eval()
    views, goal = torch.rand(2, 5, 4, 48, 64), torch.rand(2, 4, 48, 64)
    with torch.no_grad():
        whole = net(views, goal)
        code, h = net.goal_code(goal), torch.zeros(2, 16)
        for t in range(5):
            logits, h = net.step(views[:, t], code, h)
            assert torch.allclose(logits, whole[:, t], atol=1e-5)


def test_training_outputs_and_report(trained: tuple[Path, Path]) -> None:
    _, out = trained
    config = json.loads((out / "bc.json").read_text())
    assert (config["input"], config["image_size"], config["width"]) == ("concat", [64, 48], 8)
    assert (out / "bc.pt").stat().st_size < 10 * 2**20
    bc = json.loads((out / "_work" / "state.json").read_text())["metrics"]["bc"]
    assert bc["held_out"] and 0.0 <= bc["accuracy"] <= 1.0 and bc["frames"] > 0
    assert np.asarray(bc["confusion"]).sum() == bc["frames"]
    report = (out / "REPORT.md").read_text()
    assert "## BC baseline (ResNet-18 + GRU, held-out actions)" in report and "held-out action accuracy" in report


def test_only_bc_adds_bc_to_a_trained_checkpoint_and_keeps_the_rest(
        trained: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import shutil

    demos, out = trained
    ck = tmp_path / "ck"
    shutil.copytree(out, ck, ignore=shutil.ignore_patterns("_work", "bc.*"))
    report = (ck / "REPORT.md").read_text()
    (ck / "REPORT.md").write_text(report.replace("## BC baseline", "## old BC baseline") + "\nlast line kept\n")
    before = {f.name: f.read_bytes() for f in ck.glob("*.pt")}
    assert main(["train", "--preset", "tiny", "--demos", str(demos), "--out", str(ck), "--only", "bc",
                 "--no-progress"]) == 0
    assert {f.name: f.read_bytes() for f in ck.glob("*.pt") if f.name != "bc.pt"} == before  # FeudalNav's untouched
    assert json.loads((ck / "bc.json").read_text()) == json.loads((out / "bc.json").read_text())
    text = (ck / "REPORT.md").read_text()
    assert "old BC baseline" not in text and text.count("## BC baseline") == 1 and "last line kept" in text
    rc = main(["train", "--preset", "tiny", "--demos", str(demos), "--out", str(tmp_path / "empty"), "--only", "bc"])
    assert rc != 0 and "has no manifest.json" in capsys.readouterr().err


def test_bc_acts_in_process_and_its_options(trained: tuple[Path, Path]) -> None:
    demos, out = trained
    traj = read_demonstrations(demos)[0]
    agent = make_agent("bc", {"checkpoint": str(out)})
    agent.reset(_obs(traj.frames[-1]), seed=0)
    actions = [agent.act(_obs(f)) for f in traj.frames[:8]]
    assert all(isinstance(a, Action) for a in actions)
    assert 0.0 <= agent.last_goal_confidence <= 1.0 and agent.steps == 8
    again = make_agent("bc", {"checkpoint": str(out)})
    again.reset(_obs(traj.frames[-1]), seed=0)
    assert [again.act(_obs(f)) for f in traj.frames[:8]] == actions  # deterministic; reset clears the GRU
    for threshold, stops in ((0.0, True), (1.0, False)):  # P(stop) >= 0 always; P(stop) < 1
        a = make_agent("bc", {"checkpoint": str(out), "stop_threshold": threshold})
        a.reset(_obs(traj.frames[-1]), seed=0)
        acts = [a.act(_obs(f)) for f in traj.frames[:4]]
        assert acts == [Action.STOP] * 4 if stops else Action.STOP not in acts
    with pytest.raises(ValueError, match="unknown BC options"):
        make_agent("bc", {"checkpoint": str(out), "mpm": False})
    with pytest.raises(ValueError, match="stop_threshold must be"):
        make_agent("bc", {"checkpoint": str(out), "stop_threshold": 2})
    with pytest.raises(FileNotFoundError, match="stage bc"):
        make_agent("bc", {"checkpoint": str(out / "_work")})
    with pytest.raises(RuntimeError, match="before reset"):
        make_agent("bc", {"checkpoint": str(out)}).act(_obs(traj.frames[0]))


def test_act_batch_matches_single_steps(trained: tuple[Path, Path]) -> None:
    demos, out = trained
    traj = read_demonstrations(demos)[1]
    batched = [make_agent("bc", {"checkpoint": str(out)}) for _ in range(3)]
    singles = [make_agent("bc", {"checkpoint": str(out)}) for _ in range(3)]
    for k, a in enumerate(batched + singles):
        a.reset(_obs(traj.frames[-1 - k % 3]), seed=0)
    for t in range(5):
        obs = [_obs(traj.frames[t + k]) for k in range(3)]
        assert bc_agent.act_batch(batched, obs) == [s.act(o) for s, o in zip(singles, obs)]
    for a, s in zip(batched, singles):
        assert a.last_goal_confidence == pytest.approx(s.last_goal_confidence, abs=1e-5)


def test_agent_worker_batches_bc_episodes(trained: tuple[Path, Path], monkeypatch: pytest.MonkeyPatch) -> None:
    demos, out = trained
    traj = read_demonstrations(demos)[2]
    assert batch_function(bc_agent.BcAgent) is bc_agent.BcAgent.act_batch  # declared batched; it runs the module's act_batch
    sizes: list[int] = []
    original = bc_agent.act_batch

    def counting(agents, observations):  # type: ignore[no-untyped-def]
        sizes.append(len(agents))
        return original(agents, observations)

    monkeypatch.setattr(bc_agent, "act_batch", counting)
    goal = _obs(traj.frames[-1])
    server = AgentServer()
    resets = [m.encode(m.StepRequest(op="reset", lease_id=ep, step_index=-1, agent_name="bc",
                                     agent_options={"checkpoint": str(out)}, seed=0, observation=goal)) for ep in "abc"]
    for r in server.handle(resets):
        assert m.decode(r, m.StepReply).error is None  # type: ignore[arg-type]
    reference = [make_agent("bc", {"checkpoint": str(out)}) for _ in "abc"]
    for a in reference:
        a.reset(goal, seed=0)
    for t in range(4):
        obs = [_obs(traj.frames[t + k]) for k in range(3)]
        replies = [m.decode(r, m.StepReply) for r in server.handle(  # type: ignore[arg-type]
            [m.encode(m.StepRequest(op="step", lease_id=ep, step_index=t, observation=o)) for ep, o in zip("abc", obs)])]
        assert [r.error for r in replies] == [None] * 3
        assert [r.to_action() for r in replies] == original(reference, obs)
        assert all(r.goal_confidence is not None and 0 <= r.goal_confidence <= 1 for r in replies)
    assert sizes == [3, 3, 3, 3] and server.steps == 12


def test_bc_without_a_checkpoint_loads_the_committed_weights() -> None:
    """The packaged weights are agent_worker/weights (agent_worker/nn/checkpoints.py), whichever module loads them."""
    from agent_worker.nn.checkpoints import WEIGHTS_DIR

    assert bc_agent.DEFAULT_WEIGHTS == WEIGHTS_DIR and (WEIGHTS_DIR / "bc.pt").is_file()
    agent = make_agent("bc", {"threads": 1})
    obs = Observation(rgb=np.zeros((48, 64, 3), np.uint8), depth=np.ones((48, 64), np.float32))
    agent.reset(obs, seed=0)
    assert Action.parse(agent.act(obs)) in set(Action)

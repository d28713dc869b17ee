"""The agent's inference backends (issue 27): the ONNX Runtime networks answer as the torch ones, their export is
cached by the weights' digest, a failed export says which network and what to do, and an episode run on either
backend in a rendered house takes the same actions."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from agent_worker.bc.agent import load_bc
from agent_worker.feudalnav.agent import load_models, make_agent
from agent_worker.nn.backends import BACKENDS, cache_dir, compile_net, export
from agent_worker.nn.checkpoints import WEIGHTS_DIR
from services.nav_types import Pose
from sim_worker.evaluation.loop import run_episode
from sim_worker.world.env import HouseEnv
from tests.house_fixtures import apartment
from tests.test_runner import _episode

TOL = 1e-4  # float32 kernels of two runtimes: measured differences are about 1e-6


@pytest.fixture(autouse=True)
def data_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setenv("FEUDALNAV_DATA_DIR", str(tmp_path))  # the export cache goes under it
    monkeypatch.delenv("FEUDALNAV_ONNX_CACHE", raising=False)  # not the suite's shared one (conftest.py)
    return tmp_path


def _close(a: tuple[np.ndarray, ...], b: tuple[np.ndarray, ...]) -> float:
    assert [x.shape for x in a] == [x.shape for x in b]
    return max(float(np.abs(x - y).max()) for x, y in zip(a, b))


@pytest.mark.parametrize("batch", [1, 3])
def test_feudalnav_networks_answer_alike(batch: int) -> None:
    torch_nets = load_models(WEIGHTS_DIR, "rgbd_mpm", True, True, "torch", 1).nets
    onnx_nets = load_models(WEIGHTS_DIR, "rgbd_mpm", True, True, "onnx", 1).nets
    manifest = load_models(WEIGHTS_DIR, "rgbd_mpm", True, True, "torch", 1).manifest
    w, h = manifest.image_size
    rng = np.random.default_rng(batch)
    rgbd = rng.random((batch, 4, h, w), dtype=np.float32)
    assert _close(torch_nets.view(rgbd), onnx_nets.view(rgbd)) < TOL
    way_in = rng.random((batch, load_models(WEIGHTS_DIR, "rgbd_mpm", True, True, "torch", 1).waynet.backbone.in_channels, h, w),
                        dtype=np.float32)  # RGB-D + the MPM crop
    assert _close(torch_nets.waynet(way_in), onnx_nets.waynet(way_in)) < TOL
    feats = torch_nets.view(rgbd)[:4]
    goal = torch_nets.view(rng.random((batch, 4, h, w), dtype=np.float32))[:4]
    assert torch_nets.goal is not None and onnx_nets.goal is not None
    assert _close(torch_nets.goal(*feats, *goal), onnx_nets.goal(*feats, *goal)) < TOL
    gw, gh = manifest.depth_grid
    depth, wp = rng.random((batch, gh, gw), dtype=np.float32), rng.random((batch, 2), dtype=np.float32)
    assert torch_nets.worker is not None and onnx_nets.worker is not None
    assert _close(torch_nets.worker(depth, wp), onnx_nets.worker(depth, wp)) < TOL


def test_bc_networks_answer_alike() -> None:
    t, o = load_bc(WEIGHTS_DIR, "torch", 1), load_bc(WEIGHTS_DIR, "onnx", 1)
    w, h = t.image_size
    rng = np.random.default_rng(0)
    goal = rng.random((2, 4, h, w), dtype=np.float32)
    assert _close(t.goal_code(goal), o.goal_code(goal)) < TOL
    code, hidden = t.goal_code(goal)[0], rng.standard_normal((2, t.net.hidden)).astype(np.float32)
    views = rng.random((2, 4, h, w), dtype=np.float32)
    assert _close(t.step(views, code, hidden), o.step(views, code, hidden)) < TOL


def test_exports_are_cached_per_weights_and_reused(data_dir: Path) -> None:
    load_models.cache_clear()
    load_models(WEIGHTS_DIR, "rgbd_mpm", True, True, "onnx", 1)
    files = sorted(cache_dir().glob("*/*.onnx"))
    assert cache_dir() == data_dir / "cache" / "onnx"
    assert {f.name for f in files} == {"view.onnx", "waynet_rgbd_mpm.onnx", "goal_head.onnx", "worker.onnx"}
    stamps = {f: f.stat().st_mtime_ns for f in files}
    load_models.cache_clear()  # a new process would find the files: nothing is exported again
    load_models(WEIGHTS_DIR, "rgbd_mpm", True, True, "onnx", 1)
    assert {f: f.stat().st_mtime_ns for f in sorted(cache_dir().glob("*/*.onnx"))} == stamps
    load_models(WEIGHTS_DIR, "rgb_mpm", True, True, "onnx", 1)  # another variant: its own WayNet graph
    assert len({f.parent for f in cache_dir().glob("*/*.onnx")}) == 2


def test_the_cache_can_live_elsewhere(data_dir: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("FEUDALNAV_ONNX_CACHE", str(data_dir / "shared"))
    assert cache_dir() == data_dir / "shared"


def test_a_failed_export_names_the_network_and_the_way_around(data_dir: Path) -> None:
    class Broken(torch.nn.Module):
        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return torch.linalg.eigvals(x).real  # no ONNX operator for it

    with pytest.raises(RuntimeError, match=r"exporting broken to ONNX .* failed: .*backend=torch runs without it"):
        export(Broken(), [np.zeros((1, 3, 3), np.float32)], data_dir / "k" / "broken.onnx", ("y",))
    assert not list((data_dir / "k").glob("*"))  # no half-written file left to be loaded later
    with pytest.raises(ValueError, match=r"backend must be one of \('torch', 'onnx'\), got 'tpu'"):
        compile_net(Broken(), [], backend="tpu", key="k", name="broken", outputs=("y",))
    with pytest.raises(ValueError, match="backend must be one of"):
        make_agent(backend="tpu")
    assert BACKENDS == ("torch", "onnx")


def test_an_episode_takes_the_same_actions_on_both_backends() -> None:
    """The committed weights in a rendered house, 60 steps: actions and goal confidences step by step."""
    env = HouseEnv(apartment())
    try:
        ep = _episode(env, Pose(1.0, 4.0, 0.0), (10.5, 3.2))
        runs = {}
        for backend in BACKENDS:
            agent = make_agent(backend=backend, threads=1)
            runs[backend] = run_episode(env, ep, agent, seed=1, max_steps=60)
        t, o = runs["torch"], runs["onnx"]
        assert [r.action for r in t.trajectory] == [r.action for r in o.trajectory]
        assert len(t.trajectory) > 10
        ct, co = np.array(t.goal_trace["confidence"]), np.array(o.goal_trace["confidence"])
        assert ct.shape == co.shape and float(np.abs(ct - co).max()) < TOL
    finally:
        env.close()


def test_the_agent_worker_backend_applies_where_a_job_names_none(monkeypatch: pytest.MonkeyPatch) -> None:
    from agent_worker.serve import worker
    from agent_worker.serve.worker import served_agents, with_backend

    built: list[tuple[str, dict[str, object]]] = []
    monkeypatch.setattr(worker, "make_agent", lambda name, options: built.append((name, dict(options))))
    factory = with_backend("onnx", served_agents())
    factory("feudalnav", {"mpm": False})
    factory("bc", {"backend": "torch"})  # the job's own choice wins
    factory("random", {})  # no backend option: nothing added
    assert built == [("feudalnav", {"backend": "onnx", "mpm": False}), ("bc", {"backend": "torch"}), ("random", {})]
    assert with_backend(None, served_agents()) is worker.make_agent

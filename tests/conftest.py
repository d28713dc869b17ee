"""What the whole suite shares: the order files run in, and trained weights built once per run.

- Files with `slow` tests run first. `make test` hands whole files to the pytest-xdist workers (`--dist
  loadfile`) in collection order; a long file that starts last keeps one worker busy while the others have nothing
  left, so the long ones go first and the many short files fill in at the end.
- `tiny_weights`: FeudalNav (and BC) weights of `feudalnav train --preset tiny` on the synthetic LAVN fixture,
  trained once per test run and shared by every worker (a file lock in the run's base temporary folder): the
  tests that only need some trained weights use these; the training tests train their own.
- FEUDALNAV_ONNX_CACHE: one export cache of the agents' ONNX graphs for the whole run (below).
- FEUDALNAV_TEXTURE_CACHE: one texture cache for the run's data folders (`shared_texture_cache`): each fresh data
  folder would otherwise generate the textures of every house it renders (bench/bench_textures.py). The textures are
  a pure function of their material and named by its hash; tests of the cache itself give their own folder.
- `fast_scrypt`: the tokens the tests hash in their own process (users added, the api token of an in-process app)
  use scrypt at N = 2^10 instead of the api's 2^14, 16x cheaper; verification reads the parameters from each stored
  hash, so nothing else changes. tests/test_users.py checks the api's own parameters. The service processes the
  tests start hash at the api's cost.
- Each xdist worker's own torch runs on one thread (`pytest_configure`), and `-n auto` starts one and a half workers a
  usable core, rounded (three on two cores): the service tests wait part of the time on the processes they
  start, and a third worker fills that (bench/bench_test_workers.py; two a core overloaded the cores until a
  test's 5 s stop budget was missed).
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest
from filelock import FileLock


# the agents' ONNX exports (agent_worker/nn/backends.py), shared by every test and the processes they start: the
# files are named by the weights' digest and the versions that shape them, so one test run exports each network once
os.environ.setdefault("FEUDALNAV_ONNX_CACHE", str(Path(tempfile.gettempdir()) / f"feudalnav-test-onnx-{os.getuid()}"))


WORKERS_PER_CORE = 1.5


@pytest.hookimpl(optionalhook=True)  # pytest-xdist's hook: a run without the plugin does not know it
def pytest_xdist_auto_num_workers(config: pytest.Config) -> int:
    return max(1, round(WORKERS_PER_CORE * len(os.sched_getaffinity(0))))


def pytest_configure(config: pytest.Config) -> None:
    # `make test` runs more than one xdist worker a usable core: torch's default of a thread a core in every worker
    # would put several threads on each core, whose spinning and hand-offs cost more than they gain. A worker's
    # in-process torch keeps to one thread; the processes the tests start choose their own (the service ones one).
    if os.environ.get("PYTEST_XDIST_WORKER"):
        import torch

        torch.set_num_threads(1)


def pytest_collection_modifyitems(session: pytest.Session, config: pytest.Config, items: list[pytest.Item]) -> None:
    slow_files = {item.path for item in items if item.get_closest_marker("slow") is not None}
    items.sort(key=lambda item: item.path not in slow_files)  # stable: the order within each group is kept


def run_shared_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The folder every xdist worker of this run shares (their common base folder), or this run's own without xdist.

    The environment, not xdist's worker_id fixture, tells a worker, so that a file also runs where xdist is off
    (`-p no:xdist`) or not installed."""
    in_worker = bool(os.environ.get("PYTEST_XDIST_WORKER"))
    return tmp_path_factory.getbasetemp().parent if in_worker else tmp_path_factory.getbasetemp()


@pytest.fixture(scope="session", autouse=True)
def shared_texture_cache(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """FEUDALNAV_TEXTURE_CACHE for this process and the ones its tests start (tests.test_service_support.clean_env
    passes it on), unless the environment names one already."""
    if os.environ.get("FEUDALNAV_TEXTURE_CACHE"):
        yield Path(os.environ["FEUDALNAV_TEXTURE_CACHE"])
        return
    path = run_shared_dir(tmp_path_factory) / "textures"
    os.environ["FEUDALNAV_TEXTURE_CACHE"] = str(path)
    try:
        yield path
    finally:
        os.environ.pop("FEUDALNAV_TEXTURE_CACHE", None)


FAST_SCRYPT_N = 2**10


@pytest.fixture(autouse=True)
def fast_scrypt(monkeypatch: pytest.MonkeyPatch) -> None:
    from api import tokens

    monkeypatch.setattr(tokens, "SCRYPT_N", FAST_SCRYPT_N)


@pytest.fixture(scope="session")
def tiny_weights(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A checkpoint folder of `feudalnav train --preset tiny` (synthetic demonstrations, seed 3). Read only."""
    from agent_worker.data.synthetic_lavn import SyntheticSpec, write_synthetic_lavn
    from services.cli import main

    shared = run_shared_dir(tmp_path_factory)  # xdist workers share one checkpoint
    out, demos = shared / "tiny-weights", shared / "tiny-demos"
    done = shared / "tiny-weights.done"
    with FileLock(str(shared / "tiny-weights.lock")):
        if not done.is_file():
            write_synthetic_lavn(demos, SyntheticSpec(n_envs=3, trajs_per_env=2, frames_per_traj=24, seed=3, lossless_depth=True))
            assert main(["train", "--preset", "tiny", "--demos", str(demos), "--out", str(out), "--no-progress"]) == 0
            done.touch()
    return out

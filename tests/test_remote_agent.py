"""An agent worker written from docs/protocol.md alone: examples/remote_agent/server.py, run in an interpreter
where feudalnav cannot be imported (only eclipse-zenoh and numpy), completes a job whose results equal, episode by
episode, the same policy run in process."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from services import agent_registry
from services.agent_registry import Registry, agents
from services.agents import AgentSpec, Capabilities
from services.nav_types import Action, Observation
from tests.test_service_support import Proc, Service, assert_table_equals, in_process_results, make_data, wait_for

pytestmark = pytest.mark.slow

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "remote_agent"
sys.path.insert(0, str(EXAMPLE))
from policy import DepthWalker  # noqa: E402  (the example's own policy: the in-process twin runs the same code)

# -I -S: no site processing, so neither the project's editable install nor PYTHONPATH is seen; only the folders of
# the two packages the example needs are put on the path, and the launcher checks the project stays out of reach
LAUNCHER = """
import importlib.util, runpy, sys
sys.path[:0] = {paths!r}
assert importlib.util.find_spec("services") is None and importlib.util.find_spec("sim_worker") is None, "feudalnav is importable"
import numpy, zenoh
sys.argv = [{script!r}, *{args!r}]
runpy.run_path({script!r}, run_name="__main__")
"""


class InProcessWalker:
    """The example's policy as an in-process Agent, for the reference run."""

    capabilities = Capabilities(observes=True)

    def __init__(self, **options: Any) -> None:
        self.policy = DepthWalker(**options)

    def reset(self, goal: Observation, *, seed: int) -> None:
        self.policy.reset(seed)

    def act(self, observation: Observation) -> Action:
        return Action(self.policy.act(observation.depth))


def package_dirs() -> list[str]:
    import numpy
    import zenoh

    return sorted({str(Path(m.__file__).resolve().parent.parent) for m in (numpy, zenoh)})


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list]:
    d = tmp_path_factory.mktemp("remote-data")
    return d, make_data(d, houses=2, per_cell=1)


def test_the_remote_agent_completes_a_job_equal_to_in_process(data, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    data_dir, episodes = data
    svc = Service(data_dir=data_dir, log_dir=tmp_path)
    try:
        svc.start_api()
        svc.start_sim("sim-0", 2)
        script = str(EXAMPLE / "server.py")
        code = LAUNCHER.format(paths=package_dirs(), script=script, args=["--connect", svc.endpoint, "--id", "remote-0"])
        remote = Proc("remote-0", [sys.executable, "-I", "-S", "-c", code], tmp_path / "remote-0.log")
        remote.start(svc.env())
        svc.procs["remote-0"] = remote

        def offered() -> bool:
            with svc.client() as c:
                return any(a["name"] == "depth_walker" and a["served_by"] == ["remote-0"] for a in c.get("/agents").json())

        wait_for(offered, 60, "the remote agent's catalog", svc)
        with svc.client() as c:
            bad = c.post("/jobs", json={"agent": "depth_walker", "split": "svc", "variant": {"clearance_m": 0}})
        assert bad.status_code == 422 and bad.json()["detail"][0]["loc"] == ["body", "variant", "clearance_m"], bad.text
        options = {"stop_probability": 0.05}
        job = svc.submit(agent="depth_walker", seed=3, variant=options)
        done = svc.wait_job(job["id"], timeout=240)
        assert done["state"] == "done", svc.logs()

        twin = AgentSpec("depth_walker", "tests.test_remote_agent:InProcessWalker", False, "the example's policy in process")
        reg = Registry({**agents(), "depth_walker": twin})
        monkeypatch.setattr(agent_registry, "registry", lambda: reg)
        reference = in_process_results(data_dir, episodes, "depth_walker", seed=3, options=options)
        assert_table_equals(svc, job["id"], reference)
        rows = svc.episodes(job["id"])
        assert sorted(r["episode_key"] for r in rows) == sorted(reference)
        for row in rows:
            got = svc.episode_detail(row["id"])
            want = reference[row["episode_key"]]
            assert got["trajectory"] == want["trajectory"], row["episode_key"]
            assert got["metrics"]["num_steps"] == want["metrics"]["num_steps"]
        assert any(len(r["trajectory"]) > 3 for r in reference.values())  # the walker walked
        assert np.unique([r["metrics"]["num_steps"] for r in reference.values()]).size > 1
    finally:
        svc.stop()

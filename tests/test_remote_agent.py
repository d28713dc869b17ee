"""An agent worker written from docs/protocol.md alone: examples/remote_agent/server.py, run in an interpreter
where feudalnav cannot be imported (only eclipse-zenoh and numpy), completes a job whose results equal, episode by
episode, the same policy run in process."""

from __future__ import annotations

import sys
from pathlib import Path
import numpy as np
import pytest

from services import agent_registry
from services.agent_registry import Registry, agents
from tests.test_service_support import Proc, Service, assert_table_equals, in_process_results, make_data, wait_for

pytestmark = pytest.mark.slow

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "remote_agent"
sys.path.insert(0, str(EXAMPLE))
from harness import SPEC, isolated_argv  # noqa: E402  (the example's policy in process, and its isolated launcher)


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
        remote = Proc("remote-0", isolated_argv("--connect", svc.endpoint, "--id", "remote-0"), tmp_path / "remote-0.log")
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

        reg = Registry({**agents(), "depth_walker": SPEC})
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

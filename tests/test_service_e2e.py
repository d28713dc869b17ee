"""The service end to end, real processes on loopback: results equal the in-process loop, episode by episode."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from tests.test_service_support import Service, assert_table_equals, in_process_results, make_data


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list]:
    d = tmp_path_factory.mktemp("svc-data")
    return d, make_data(d, houses=2, per_cell=1)


@pytest.fixture(scope="module")
def shared_service(data, tmp_path_factory: pytest.TempPathFactory):
    """One api and agent worker for every case (fresh job each); each case starts the sim worker it needs."""
    data_dir, _ = data
    svc = Service(data_dir=data_dir, log_dir=tmp_path_factory.mktemp("svc-e2e-logs"))
    try:
        svc.start_api()
        svc.start_agent()
        yield svc
    finally:
        svc.stop()


@pytest.fixture
def service(shared_service: Service):
    with shared_service.workers_of_one_test() as svc:
        yield svc


def _same(a: float, b: float) -> bool:
    return (math.isnan(a) and math.isnan(b)) or a == b or (math.isinf(a) and math.isinf(b))


@pytest.mark.slow
@pytest.mark.parametrize(("agent", "images"), [("random", False), ("random", True), ("oracle", False)])
def test_service_results_equal_in_process(agent: str, images: bool, data, service: Service) -> None:
    """images: the sim worker renders and sends every observation over the bus although random ignores them."""
    data_dir, episodes = data
    service.start_sim(f"sim-{agent}{'-images' if images else ''}", 2, *(["--always-render"] if images else []))
    job = service.submit(agent=agent, seed=3)
    assert job["total"] == len(episodes)
    done = service.wait_job(job["id"], timeout=180)
    assert done["state"] == "done", service.logs()
    reference = in_process_results(data_dir, episodes, agent, seed=3)
    rows = service.episodes(job["id"])
    assert sorted(r["episode_key"] for r in rows) == sorted(reference)
    for row in rows:
        detail = service.episode_detail(row["id"])
        ref = reference[row["episode_key"]]
        got = detail["metrics"]
        for name, value in ref["metrics"].items():
            g = got[name]
            g = math.inf if g is None else g  # JSON has no inf: an unreachable goal reads null
            assert _same(float(g), float(value)), (row["episode_key"], name, g, value)
        assert detail["trajectory"] == ref["trajectory"], row["episode_key"]
        assert detail["goal_trace"] == ref["goal_trace"] is None, row["episode_key"]  # random and oracle give no confidence
    # Table 1 and the diagnostics (reach, stop precision, false stops; no AUC) as summarised in process
    results = assert_table_equals(service, job["id"], reference)
    assert results["goal_auc"] is None and all(c["reach"] is not None for c in results["table"])

"""The results dashboard: HTML pages over the scheduler, Table 1 figures equal to the JSON api's."""

from __future__ import annotations

import re
from collections.abc import Iterator

import pytest
from fastapi.testclient import TestClient

from api.app import create_app
from api.dashboard import table1_html, trajectory_svg
from api.settings import ApiSettings
from services.metrics import summarize
from tests.test_api import AUTH, run_all, scheduler_of
from tests.test_api_support import api_settings, make_split


@pytest.fixture
def client(tmp_path) -> Iterator[TestClient]:
    settings: ApiSettings = api_settings(tmp_path)
    make_split(settings.episodes_dir)
    with TestClient(create_app(settings)) as c:
        yield c


def test_pages_show_jobs_table1_episodes_and_trajectories(client: TestClient) -> None:
    assert "no jobs yet" in client.get("/dashboard").text
    job = client.post("/jobs", json={"agent": "random", "split": "test", "hf_mode": "human"}, headers=AUTH).json()
    running = client.get("/dashboard").text
    assert f"/dashboard/jobs/{job['id']}" in running and 'http-equiv="refresh"' in running  # refreshes while queued
    s = scheduler_of(client)
    run_all(s, success=1.0)
    page = client.get(f"/dashboard/jobs/{job['id']}").text
    table = client.get(f"/jobs/{job['id']}/results").json()["table"]
    straight_avg = next(c for c in table if c["curvature"] == "straight" and c["difficulty"] == "average")
    assert f"<td>{straight_avg['success']:.1f}</td><td>{straight_avg['spl']:.1f}</td>" in page
    assert "refresh" not in page  # done: no reload
    episode_ids = re.findall(r"/dashboard/episodes/(\d+)", page)
    assert len(episode_ids) == 12
    key = s.list_episodes(job["id"], None, 1, 0).items[0].episode_key
    s.add_intervention(job["id"], key, 3, "toward")
    ep = client.get(f"/dashboard/episodes/{episode_ids[0]}").text
    assert "<svg" in ep and "<polyline" in ep and "interventions" in ep and "toward" in ep
    assert client.get("/dashboard/jobs/999").status_code == 404
    assert client.get("/dashboard/episodes/999").status_code == 404


def test_values_are_escaped(client: TestClient) -> None:
    job = client.post("/jobs", json={"agent": "random", "split": "test", "variant": {"x": "<script>"}}, headers=AUTH).json()
    page = client.get("/dashboard").text
    assert "<script>" not in page and "&lt;script&gt;" in page
    assert job["id"] == 1


def test_table1_and_svg_helpers() -> None:
    rows = [{"curvature": "curved", "difficulty": "hard", "success": 1.0, "spl": 0.5, "soft_spl": 0.5, "distance_to_goal": 0.2,
             "num_steps": 10, "collisions": 0}]
    html = table1_html(summarize(rows))
    assert "Curved" in html and "Straight" not in html and "<td>100.0</td><td>50.0</td>" in html
    assert "no results yet" in table1_html([])
    svg = trajectory_svg([[0, 0, 0, -1, 0], [0.25, 0, 0, 1, 1]], (2.0, 0.0))
    assert svg.count("<circle") == 4  # goal area, goal, one collision, start

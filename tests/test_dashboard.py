"""The results dashboard: Jinja2 pages over the scheduler, figures equal to the JSON api's, constant queries, plots,
comparison, the floor-plan map (the browser side is tests/test_dashboard_browser.py)."""

from __future__ import annotations

import math
import re
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import event

from api.app import create_app
from api.dashboard import queries
from api.dashboard.plots import cell_bars, closest_approach, nice_ticks, spl_vs_geodesic
from api.dashboard.routes import parse_job_ids
from api.scheduler import JobSpec
from api.settings import ApiSettings
from services.metrics import summarize
from sim_worker.house.generator import generate_house
from sim_worker.house.schema import save_house
from services.floorplan import on_map
from tests.test_api import AUTH, run_all, scheduler_of
from tests.test_api_support import FakeClock, api_settings, make_scheduler, make_split, metrics


@pytest.fixture
def settings(tmp_path: Path) -> ApiSettings:
    s: ApiSettings = api_settings(tmp_path)
    make_split(s.episodes_dir)
    return s


@pytest.fixture
def client(settings: ApiSettings) -> Iterator[TestClient]:
    with TestClient(create_app(settings)) as c:
        yield c


def submit(client: TestClient, **body: object) -> dict:
    r = client.post("/jobs", json={"agent": "random", "split": "test", **body}, headers=AUTH)
    assert r.status_code == 201, r.text
    return r.json()


def cell(page: str, name: str, curvature: str = "straight") -> str:
    """The text of Table 1's cell `name` (e.g. average-success) in the row of `curvature`."""
    row = re.search(rf'<tr data-curvature="{curvature}">(.*?)</tr>', page, re.S)
    assert row, page
    got = re.search(rf'data-cell="{name}">([^<]*)<', row.group(1))
    assert got, row.group(1)
    return got.group(1)


def test_pages_show_jobs_table1_episodes_and_trajectories(client: TestClient) -> None:
    assert "no jobs yet" in client.get("/dashboard").text
    job = submit(client, hf_mode="human")
    running = client.get("/dashboard").text
    assert f"/dashboard/jobs/{job['id']}" in running and 'http-equiv="refresh"' in running  # reloads while queued
    assert 'class="cancel" data-job="1"' in running  # a cancel button while it runs
    s = scheduler_of(client)
    run_all(s, success=1.0)
    page = client.get(f"/dashboard/jobs/{job['id']}").text
    table = client.get(f"/jobs/{job['id']}/results").json()["table"]
    for c in table:
        assert cell(page, f"{c['difficulty']}-success", c["curvature"]) == f"{c['success']:.1f}"
        assert cell(page, f"{c['difficulty']}-spl", c["curvature"]) == f"{c['spl']:.1f}"
    assert "refresh" not in page  # done: no reload
    for name in ("cells", "spl-geodesic", "closest", "diagnostics"):
        assert f'id="plot-{name}"' in page
    episode_ids = re.findall(r"/dashboard/episodes/(\d+)", page)
    assert len(episode_ids) == 12
    key = s.list_episodes(job["id"], None, 1, 0).items[0].episode_key
    s.add_intervention(job["id"], key, 3, "toward")
    first = s.list_episodes(job["id"], None, 1, 0).items[0].id
    ep = client.get(f"/dashboard/episodes/{first}").text
    assert '<svg id="map"' in ep and 'id="path"' in ep and 'id="interventions"' in ep and "toward" in ep
    assert "no house file" in ep  # the test split's scenes have no house file: the path alone, and why
    assert client.get("/dashboard/jobs/999").status_code == 404
    assert client.get("/dashboard/episodes/999").status_code == 404
    assert client.get("/dashboard/static/jobs.js").status_code == 200
    assert client.get("/dashboard/static/..%2Fapp.py").status_code == 404


def test_values_are_escaped(client: TestClient) -> None:
    # POST /jobs refuses options its agent lacks, so the job goes in behind the door (as one stored before the check)
    job_id = scheduler_of(client).create_job(JobSpec(agent="random", split="test", variant={"x": "<script>alert(1)</script>"}))
    for url in ("/dashboard", f"/dashboard/jobs/{job_id}", f"/dashboard/compare?jobs={job_id}"):
        page = client.get(url).text
        assert "<script>alert" not in page and "&lt;script&gt;alert(1)&lt;/script&gt;" in page, url


def test_the_job_page_shows_the_partner_parameters_a_job_set(client: TestClient) -> None:
    job_id = submit(client, hf_mode="simulated", partner={"not_here_confidence": 0.8})["id"]
    assert "(partner not_here_confidence=0.8)" in client.get(f"/dashboard/jobs/{job_id}").text
    assert "(partner" not in client.get(f"/dashboard/jobs/{submit(client)['id']}").text


def test_jobs_page_issues_a_constant_number_of_queries(client: TestClient) -> None:
    s = scheduler_of(client)
    engine = s._sessions.kw["bind"]
    statements: list[str] = []

    def count(conn: object, cursor: object, statement: str, *args: object) -> None:
        statements.append(statement)

    def queries_for_page() -> int:
        statements.clear()
        event.listen(engine, "before_cursor_execute", count)
        try:
            assert client.get("/dashboard").status_code == 200
        finally:
            event.remove(engine, "before_cursor_execute", count)
        return len(statements)

    submit(client)
    run_all(s)
    one = queries_for_page()
    for _ in range(8):
        submit(client, max_episodes=3)
    run_all(s, success=0.0)
    s.worker_alive("sim-9", "sim")
    nine = queries_for_page()
    assert one == nine and nine <= 8, statements
    page = client.get("/dashboard").text
    assert page.count('<tr data-job="') == 9
    first = re.search(r'<tr data-job="1".*?</tr>', page, re.S).group(0)  # type: ignore[union-attr]
    assert '<td data-col="success">100.0</td>' in first and '<td data-col="results">12</td>' in first


def test_metric_rows_are_the_result_rows_without_trajectories(client: TestClient) -> None:
    job = submit(client)
    s = scheduler_of(client)
    run_all(s)
    assert queries.metric_rows(s, job["id"]) == s.result_rows(job["id"])


def test_failed_episodes_come_first_with_their_error(settings: ApiSettings) -> None:
    with TestClient(create_app(settings.model_copy(update={"max_attempts": 1}))) as client:
        job = submit(client)
        s = scheduler_of(client)
        grant = s.request_lease("sim-1", ["agent-1"])
        assert grant is not None
        assert s.report_failure(grant.lease_id, "the house fell down").task_state == "failed"
        g2 = s.request_lease("sim-1", ["agent-1"])
        assert g2 is not None
        s.report_result(g2.lease_id, g2.job_id, g2.episode_key, metrics(success=0.0, spl=0.0), [[0, 0, 0]])
        run_all(s)
        page = client.get(f"/dashboard/jobs/{job['id']}").text
        rows = re.findall(r'<tr class="state-(\w+)"><td class="l"><a href="/dashboard/episodes/\d+">([^<]+)</a>', page)
        assert rows[0] == ("failed", grant.episode_key) and rows[1] == ("done", g2.episode_key)
        assert "the house fell down" in page


def test_compare_shows_the_difference_to_the_first_job(client: TestClient) -> None:
    s = scheduler_of(client)
    a = submit(client)
    run_all(s, success=1.0)
    b = submit(client, variant={"stop_probability": 0.2})
    n = 0
    while (g := s.request_lease("sim-1", ["agent-1"])) is not None:  # every other episode succeeds
        s.report_result(g.lease_id, g.job_id, g.episode_key, metrics(success=float(n % 2), spl=0.25 * (n % 2)), [[0, 0, 0]])
        n += 1
    page = client.get(f"/dashboard/compare?jobs={a['id']},{b['id']}").text
    ta = {(c["curvature"], c["difficulty"]): c for c in client.get(f"/jobs/{a['id']}/results").json()["table"]}
    tb = {(c["curvature"], c["difficulty"]): c for c in client.get(f"/jobs/{b['id']}/results").json()["table"]}
    row = re.search(rf'<tr data-job="{b["id"]}">.*?</tr>', page, re.S).group(0)  # type: ignore[union-attr]
    d = tb[("straight", "average")]["success"] - ta[("straight", "average")]["success"]
    assert d < 0 and f'data-delta="average-success">{d:+.1f}</span>' in row
    d_spl = tb[("straight", "easy")]["spl"] - ta[("straight", "easy")]["spl"]
    assert f'data-delta="easy-spl">{d_spl:+.1f}</span>' in row
    assert "random stop_probability=0.2" in page  # labelled by agent and variant options
    first = re.search(rf'<tr data-job="{a["id"]}">.*?</tr>', page, re.S).group(0)  # type: ignore[union-attr]
    assert "data-delta" not in first  # the reference has no difference
    assert client.get(f"/dashboard/compare?jobs={a['id']}&jobs={b['id']}").text == page
    assert client.get("/dashboard/compare?jobs=1,x").status_code == 422
    assert client.get("/dashboard/compare?jobs=1,77").status_code == 404
    assert "/dashboard/compare" in client.get("/dashboard").text  # the jobs page links to it
    assert parse_job_ids(["4,5", "6", "4"]) == [4, 5, 6]


def test_episode_page_draws_the_floor_plan_of_the_house_file(settings: ApiSettings) -> None:
    house = generate_house("sceneA", 7)
    save_house(house, settings.houses_dir / "test" / "sceneA.json")
    with TestClient(create_app(settings)) as client:
        job = submit(client)
        s = scheduler_of(client)
        g = s.request_lease("sim-1", ["agent-1"])
        assert g is not None
        trajectory = [[0.0, 0.0, 0.0, -1, 0], [0.25, 0.0, 0.0, 1, 0], [0.3, 0.0, 0.0, 1, 1], [0.3, 0.0, 0.26, 2, 0]]
        s.report_result(g.lease_id, g.job_id, g.episode_key, metrics(), trajectory)
        episode = next(e for e in s.list_episodes(job["id"], None, 100, 0).items if e.episode_key == g.episode_key)
        page = client.get(f"/dashboard/episodes/{episode.id}").text
    assert episode.scene_id == "sceneA"
    assert page.count('class="wall"') == len(house.walls)
    assert page.count('class="furniture"') == sum(1 for o in house.objects if o.blocks_motion)
    assert page.count('class="rug"') == sum(1 for o in house.objects if on_map(o.position, o.size) and not o.blocks_motion)
    assert page.count('class="door"') == len(house.doors)
    assert page.count('class="room"') == len(house.rooms)
    assert f'data-points="{len(trajectory)}"' in page and page.count('class="collision"') == 1
    assert 'id="goal-area"' in page and 'id="start"' in page and 'id="step-slider"' in page and 'max="3"' in page
    assert "floor plan of sceneA" in page


def test_plot_helpers() -> None:
    assert nice_ticks(7.3) == [0, 2, 4, 6, 8] and nice_ticks(0) == [0.0, 1.0]
    rows = [{"episode_key": f"e{i}", "curvature": "curved", "difficulty": "hard", "success": float(i % 2), "spl": 0.5 * (i % 2),
             "soft_spl": 0.5, "distance_to_goal": 0.2, "num_steps": 10, "collisions": 0, "length_shortest": 5.0 + i,
             "min_euclidean_to_goal": 0.3 * i, "reach": float(0.3 * i <= 1.0), "stopped": False, "euclidean_to_goal": 2.0}
            for i in range(6)]
    summary = summarize(rows)
    bars = cell_bars("x", "t", summary, (("success", "Succ"), ("stop_precision", "StopPrec")))
    assert len(bars.bars) == 2  # hard and average success; stop precision undefined (no stop): no bar, a '-' label
    assert sum(1 for label in bars.labels if label.text == "-") == 2
    hist = closest_approach(rows)
    total = sum(int(re.match(r"\w+: (\d+) episodes", b.tip).group(1)) for b in hist.bars)  # type: ignore[union-attr]
    assert total == 6 and hist.note.startswith("4 of 6 episodes came within 1 m")
    scatter = spl_vs_geodesic(rows)
    assert len(scatter.points) == 6 and all(scatter.x0 <= p.x <= scatter.x1 and scatter.y1 <= p.y <= scatter.y0 for p in scatter.points)
    assert not math.isnan(summary[0].reach)


def test_overview_eta_matches_the_scheduler(settings: ApiSettings) -> None:
    clock = FakeClock()
    s = make_scheduler(settings, clock)
    with TestClient(create_app(settings, s)) as client:
        job = submit(client)
        g = s.request_lease("sim-1", ["agent-1"])
        assert g is not None
        s.report_result(g.lease_id, g.job_id, g.episode_key, metrics(), [[0, 0, 0]])
        clock.advance(30)
        overview = queries.job_overviews(s)[0]
        status = s.job_status(job["id"])
        assert overview.eta_s is not None and overview.eta_s > 0
        assert (overview.eta_s, overview.progress, overview.counts) == (status.eta_s, status.progress, status.counts)
        assert f"{overview.eta_s:.0f} s" in client.get("/dashboard").text


def _jpeg_b64(width: int = 32, height: int = 24) -> str:
    import base64

    from sim_worker.service.frames import jpeg_bytes

    import numpy as np

    rgb = np.zeros((height, width, 3), np.uint8)
    rgb[:, : width // 2] = (200, 40, 40)
    return base64.b64encode(jpeg_bytes(rgb)).decode("ascii")


def test_episode_page_shows_kept_frames_with_waypoints_and_landmark_nodes(settings: ApiSettings) -> None:
    """A job with keep_frames: the frames (inline JPEG) with the waypoint marked, the cap's drops said; landmark nodes
    on the map with the intervention made on one of them."""
    jpeg = _jpeg_b64()
    cap = 2 * len(__import__("base64").b64decode(jpeg))  # room for two frames of the job, no more
    with TestClient(create_app(settings.model_copy(update={"frames_max_bytes_per_job": cap}))) as client:
        job = submit(client, keep_frames=3, max_episodes=2)
        assert job["keep_frames"] == 3
        s = scheduler_of(client)
        g = s.request_lease("sim-1", ["agent-1"])
        assert g is not None and g.keep_frames == 3
        frames = [{"step": k, "w": 32, "h": 24, "jpeg": jpeg, "waypoint": [0.25, 0.5] if k else None} for k in (0, 1, 2)]
        landmarks = [[0, 0, 0.0, 0.0], [1, 2, 0.3, 0.0]]
        trajectory = [[0.0, 0.0, 0.0, -1, 0], [0.25, 0.0, 0.0, 1, 0], [0.3, 0.0, 0.0, 1, 1], [0.3, 0.0, 0.26, 2, 0]]
        assert s.report_result(g.lease_id, g.job_id, g.episode_key, metrics(num_steps=3), trajectory,
                               [{"node_id": 1, "kind": "toward"}], landmarks=landmarks, frames=frames).stored
        episode = next(e for e in s.list_episodes(job["id"], None, 10, 0).items if e.episode_key == g.episode_key)
        page = client.get(f"/dashboard/episodes/{episode.id}").text
        rest = client.get(f"/episodes/{episode.id}").json()
        g2 = s.request_lease("sim-1", ["agent-1"])
        assert g2 is not None
        assert s.report_result(g2.lease_id, g2.job_id, g2.episode_key, metrics(), [[0, 0, 0]]).stored  # random: nothing
        other = next(e for e in s.list_episodes(job["id"], None, 10, 0).items if e.episode_key == g2.episode_key)
        plain = client.get(f"/dashboard/episodes/{other.id}").text
    assert page.count('class="frame"') == 3 and page.count("data:image/jpeg;base64,") == 2  # the third one over the cap
    assert page.count('class="waypoint"') == 1  # frame 0 has no waypoint, frame 2 was dropped
    assert 'translate(8.0 12.0)' in page and "waypoint (0.25, 0.50)" in page
    assert 'id="frames-dropped"' in page and "1 of 3 frames dropped" in page and 'src="/dashboard/static/frames.js"' in page
    assert page.count('class="landmark"') == 2 and 'data-node="1"' in page
    node1 = re.search(r'<g class="landmark-node intervened toward" data-node="1" transform="translate\(([\d.]+) ([\d.]+)\)', page)
    assert node1 is not None and 'class="intervention"' in page and "toward (simulated)" in page
    assert rest["landmarks"] == landmarks and [f["dropped"] for f in rest["frames"]] == [False, False, True]
    assert 'id="no-frames"' in plain and "the agent ignores images" in plain and 'id="no-landmarks"' in plain
    assert 'class="landmark"' not in plain


def test_keep_frames_out_of_range_is_a_422_naming_it(client: TestClient) -> None:
    for bad in (-1, 33, "many", True):
        r = client.post("/jobs", json={"agent": "random", "split": "test", "keep_frames": bad}, headers=AUTH)
        assert r.status_code == 422 and "keep_frames" in r.text, (bad, r.text)
    job = submit(client)
    assert job["keep_frames"] == 0
    first = scheduler_of(client).list_episodes(job["id"], None, 1, 0).items[0].id
    assert "the job did not ask to keep them" in client.get(f"/dashboard/episodes/{first}").text

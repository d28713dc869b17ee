"""The dashboard in a real browser: Playwright driving the system's Chromium against a real service on loopback.

The api runs as `feudalnav api` with a sim worker (`feudalnav sim-worker`) on a tiny generated split; the oracle
runs inside the sim worker, so no agent worker is needed for the results pages. The human-feedback test adds an
agent worker with tiny trained FeudalNav weights.

Playwright's own browser download does not work here: the tests launch Debian's `chromium` (`apt-get install -y
chromium`, which `make test` runs when it is missing), or the executable named by FEUDALNAV_CHROMIUM. They skip,
saying so, only when no Chromium can be found. With FEUDALNAV_SCREENSHOTS=DIR they also save the README's
screenshots into DIR (`make screenshots` writes docs/screenshots/).
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.test_service_support import SPLIT, TOKEN, Service, make_data

pytestmark = pytest.mark.slow

playwright_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed (pip install -e '.[dev]')")

SCREENSHOTS = os.environ.get("FEUDALNAV_SCREENSHOTS")


def find_chromium() -> str | None:
    """The Chromium to drive: FEUDALNAV_CHROMIUM, else the first of the usual system names on PATH."""
    named = os.environ.get("FEUDALNAV_CHROMIUM")
    if named:
        return named if Path(named).is_file() else None
    for name in ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable"):
        path = shutil.which(name)
        if path:
            return path
    return None


@pytest.fixture(scope="module")
def chromium() -> Iterator[Any]:
    executable = find_chromium()
    if executable is None:
        pytest.skip("no Chromium found: install Debian's chromium (apt-get install -y chromium) or set FEUDALNAV_CHROMIUM "
                    "to a Chromium executable (Playwright's own browser download is not used)")
    with playwright_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=executable, args=["--no-sandbox", "--disable-dev-shm-usage"])
        try:
            yield browser
        finally:
            browser.close()


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Service]:
    data_dir = tmp_path_factory.mktemp("dash-data")
    make_data(data_dir, houses=2, per_cell=2)
    svc = Service(data_dir=data_dir, log_dir=tmp_path_factory.mktemp("dash-logs"))
    try:
        svc.start_api(60.0)
        svc.start_sim("sim-0", 2)
        yield svc
    finally:
        svc.stop()


@pytest.fixture
def page(chromium: Any) -> Iterator[Any]:
    context = chromium.new_context(viewport={"width": 1280, "height": 900})
    pg = context.new_page()
    pg.set_default_timeout(30_000)
    try:
        yield pg
    finally:
        context.close()


def screenshot(page: Any, name: str) -> None:
    if SCREENSHOTS:
        Path(SCREENSHOTS).mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(Path(SCREENSHOTS) / f"{name}.png"), full_page=True)


def results(service: Service, job_id: int) -> dict[str, Any]:
    with service.client() as c:
        return c.get(f"/jobs/{job_id}/results").json()


def episode_weighted(table: list[dict[str, Any]], key: str) -> float:
    cells = [c for c in table if c["difficulty"] != "average"]
    return sum(c[key] * c["episodes"] for c in cells) / sum(c["episodes"] for c in cells)


def sign_in(page: Any, token: str = TOKEN) -> str:
    """Sign in with the bar at the top of the page; returns what it says (\"signed in as NAME (ROLE)\" or why not)."""
    page.locator("#signin-token").fill(token)
    page.evaluate("document.getElementById('signin-who').textContent = ''")  # what an earlier sign-in said
    page.locator("#signin-go").click()
    page.wait_for_function("document.getElementById('signin-who').textContent !== ''")
    return str(page.locator("#signin-who").inner_text())


def add_user(service: Service, name: str, role: str) -> str:
    """`feudalnav users add` on the running api's data folder, as its operator would; returns the printed token."""
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-m", "services.cli", "users", "add", name, "--role", role, "--data-dir",
                          str(service.data_dir)], env=service.env(), capture_output=True, text=True, check=True)
    return out.stdout.strip()


def goto(page: Any, url: str) -> Any:
    """page.goto(url), again when the page's own reload interrupts it: the jobs page reloads itself after a
    submission and every few seconds while a job runs, and one of those can start just as the test navigates."""
    for _ in range(2):
        try:
            return page.goto(url)
        except playwright_api.Error as err:
            if "interrupted by another navigation" not in str(err):
                raise
            page.wait_for_load_state()
    return page.goto(url)


def submit_through_form(page: Any, service: Service, **fields: str) -> int:
    """Fill the jobs page's form (agent, split, subset, variant, ...) and submit it; returns the new job's id."""
    goto(page, f"{service.url}/dashboard")
    if page.locator("#signin-out").is_hidden():
        assert sign_in(page) == "signed in as admin (admin)"
    form = page.locator("#submit-form")
    form.locator("select[name=agent]").select_option(fields.pop("agent", "oracle"))
    form.locator("input[name=split]").fill(fields.pop("split", SPLIT))
    form.locator("input[name=subset]").fill(fields.pop("subset", ""))
    for name, value in fields.items():
        form.locator(f"[name={name}]").fill(value)
    form.locator("#submit").click()
    page.wait_for_function("document.getElementById('submit-msg').textContent.includes('submitted')")
    job_id = int(re.search(r"job (\d+) submitted", page.locator("#submit-msg").inner_text()).group(1))  # type: ignore[union-attr]
    return job_id


def test_a_job_submitted_through_the_form_is_listed_with_the_api_numbers(page: Any, service: Service) -> None:
    # a bad value first: the api's field error shows beside the field, and nothing is submitted
    goto(page, f"{service.url}/dashboard")
    form = page.locator("#submit-form")
    form.locator("input[name=split]").fill(SPLIT)
    form.locator("input[name=subset]").fill("")
    form.locator("#submit").click()  # not signed in: nothing is sent
    page.wait_for_function("document.getElementById('submit-msg').textContent.includes('sign in first')")
    assert sign_in(page, "wrong-token").startswith("refused (401): invalid bearer token: unknown token")
    # a viewer signs in, and is refused with the reason
    assert sign_in(page, add_user(service, "vera", "viewer")) == "signed in as vera (viewer)"
    form.locator("#submit").click()
    page.wait_for_function("document.getElementById('submit-msg').textContent.includes('403')")
    assert "viewers read results and submit no jobs" in page.locator("#submit-msg").inner_text()
    page.locator("#signin-out").click()
    assert sign_in(page) == "signed in as admin (admin)"
    form.locator("input[name=max_episodes]").fill("0")
    form.locator("#submit").click()
    page.wait_for_function("document.getElementById('submit-msg').textContent.includes('refused')")
    error = form.locator("[data-field=max_episodes] .err").inner_text()
    assert "greater than or equal to 1" in error, error
    assert "422" in page.locator("#submit-msg").inner_text()
    form.locator("input[name=max_episodes]").fill("")
    form.locator("[name=partner]").fill("check_every=5")  # the simulated partner's parameters need hf_mode simulated
    form.locator("#submit").click()
    page.wait_for_function("document.querySelector('[data-field=partner] .err').textContent.length > 0")
    assert "need hf_mode 'simulated', got 'none'" in form.locator("[data-field=partner] .err").inner_text()
    form.locator("[name=partner]").fill("")
    with service.client() as c:
        assert c.get("/jobs").json() == []

    # an oracle that stops up to 1.1 m short of the goal: some episodes end just outside the 1 m success radius
    job_id = submit_through_form(page, service, variant="goal_radius=1.1")
    done = service.wait_job(job_id, timeout=180)
    assert done["state"] == "done", service.logs()
    goto(page, f"{service.url}/dashboard")
    row = page.locator(f"#jobs tr[data-job='{job_id}']")
    table = results(service, job_id)["table"]
    assert row.locator("td[data-col=success]").inner_text() == f"{episode_weighted(table, 'success'):.1f}"
    assert row.locator("td[data-col=spl]").inner_text() == f"{episode_weighted(table, 'spl'):.1f}"
    assert row.locator("td[data-col=results]").inner_text() == str(done["total"])
    assert row.get_attribute("data-state") == "done" and "goal_radius=1.1" in row.inner_text()
    assert row.locator("td[data-col=owner]").inner_text() == "admin"
    screenshot(page, "jobs")

    page.locator(f"#jobs tr[data-job='{job_id}'] a").first.click()
    page.wait_for_url(f"**/dashboard/jobs/{job_id}")
    # signed in once for this browser session: another page knows it without asking again
    page.wait_for_function("document.getElementById('signin-who').textContent === 'signed in as admin (admin)'")
    assert page.locator("#job-owner").inner_text() == "admin"
    for c in table:
        tr = page.locator(f"#table1 tr[data-curvature={c['curvature']}]")
        assert tr.locator(f"td[data-cell={c['difficulty']}-success]").inner_text() == f"{c['success']:.1f}"
        assert tr.locator(f"td[data-cell={c['difficulty']}-spl]").inner_text() == f"{c['spl']:.1f}"
    for plot in ("cells", "spl-geodesic", "closest", "diagnostics"):
        assert page.locator(f"svg#plot-{plot}").is_visible()
    assert page.locator("svg#plot-spl-geodesic circle.point").count() == done["total"]
    screenshot(page, "job")


def test_cancel_button_cancels_a_queued_job(page: Any, service: Service) -> None:
    with service.client() as c:  # the random agent runs on agent workers, and this service has none: it stays queued
        job = c.post("/jobs", json={"agent": "random", "split": SPLIT}).json()
    goto(page, f"{service.url}/dashboard")
    # another submitter may not cancel it: the reason shows, and the job stays queued
    assert sign_in(page, add_user(service, "sam", "submitter")) == "signed in as sam (submitter)"
    row = page.locator(f"#jobs tr[data-job='{job['id']}']")
    row.locator("input[name=jobs]").check()  # a ticked box holds the page's reload, which would clear the message
    row.locator("button.cancel").click()
    page.wait_for_function("document.getElementById('submit-msg').textContent.includes('cancel refused (403)')")
    assert "only its owner or an admin may cancel it" in page.locator("#submit-msg").inner_text()
    assert service.job(job["id"])["state"] == "queued"
    row.locator("input[name=jobs]").uncheck()
    page.locator("#signin-out").click()
    assert sign_in(page) == "signed in as admin (admin)"
    assert row.get_attribute("data-state") == "queued"
    row.locator("button.cancel").click()
    page.wait_for_selector(f"#jobs tr[data-job='{job['id']}'][data-state=cancelled]")
    assert service.job(job["id"])["state"] == "cancelled"
    assert page.locator(f"#jobs tr[data-job='{job['id']}'] button.cancel").count() == 0


def test_compare_page_shows_the_difference_between_two_jobs(page: Any, service: Service) -> None:
    with service.client() as c:
        first = c.post("/jobs", json={"agent": "oracle", "split": SPLIT}).json()
        # an oracle that stops 2 m short of the goal never succeeds (the goal is more than 1 m from every start)
        second = c.post("/jobs", json={"agent": "oracle", "split": SPLIT, "variant": {"goal_radius": 2.0}}).json()
    for j in (first, second):
        assert service.wait_job(j["id"], timeout=180)["state"] == "done", service.logs()
    goto(page, f"{service.url}/dashboard")
    page.locator(f"#jobs input[name=jobs][value='{first['id']}']").check()
    page.locator(f"#jobs input[name=jobs][value='{second['id']}']").check()
    page.locator("#compare").click()
    page.wait_for_url("**/dashboard/compare?**")
    ta = {(c["curvature"], c["difficulty"]): c for c in results(service, first["id"])["table"]}
    tb = {(c["curvature"], c["difficulty"]): c for c in results(service, second["id"])["table"]}
    checked = 0
    for (curvature, difficulty), b in tb.items():
        tr = page.locator(f"#compare tbody[data-curvature={curvature}] tr[data-job='{second['id']}']")
        for key in ("success", "spl"):
            want = b[key] - ta[(curvature, difficulty)][key]
            assert tr.locator(f"[data-delta={difficulty}-{key}]").inner_text() == f"{want:+.1f}"
            checked += 1
        assert b["success"] == 0.0 and ta[(curvature, difficulty)]["success"] == 100.0
    assert checked == 2 * len(tb) and checked > 0
    assert "oracle goal_radius=2.0" in page.locator(f"#compare tr[data-job='{second['id']}']").first.inner_text()
    assert page.locator(f"#compare tr[data-job='{first['id']}'] [data-delta]").count() == 0
    screenshot(page, "compare")


def test_leaderboard_ranks_agents_with_intervals_and_links_their_jobs(page: Any, service: Service) -> None:
    with service.client() as c:
        good = c.post("/jobs", json={"agent": "oracle", "split": SPLIT, "subset": "smoke"}).json()
        # an oracle that stops 2 m short of the goal never succeeds: it ranks below
        short = c.post("/jobs", json={"agent": "oracle", "split": SPLIT, "subset": "smoke", "variant": {"goal_radius": 2.0}}).json()
    for j in (good, short):
        assert service.wait_job(j["id"], timeout=180)["state"] == "done", service.logs()
    goto(page, f"{service.url}/dashboard")
    page.locator("nav a", has_text="leaderboard").click()
    page.wait_for_url("**/dashboard/leaderboard")
    page.locator("a", has_text=f"{SPLIT}/smoke").click()
    page.wait_for_url("**/dashboard/leaderboard?split=*")
    table = page.locator("table.leaderboard").first
    ranked = [int(tr.get_attribute("data-job")) for tr in table.locator("tbody tr").all()]
    assert ranked.index(good["id"]) < ranked.index(short["id"])
    best = table.locator(f"tr[data-job='{good['id']}']")
    assert best.locator("td[data-col=success]").inner_text() == "100.0"
    low, high = (float(v) for v in best.locator("td[data-col=success-ci]").inner_text().split(" - "))
    assert low < 100.0 and high == 100.0
    assert table.locator(f"tr[data-job='{short['id']}'] td[data-col=success]").inner_text() == "0.0"
    screenshot(page, "leaderboard")
    best.locator("a").click()
    page.wait_for_url(f"**/dashboard/jobs/{good['id']}")


def test_episode_page_draws_the_floor_plan_and_the_slider_moves_the_robot(page: Any, service: Service) -> None:
    with service.client() as c:
        job = c.post("/jobs", json={"agent": "oracle", "split": SPLIT, "curvatures": ["curved"], "difficulties": ["medium"]}).json()
    assert service.wait_job(job["id"], timeout=180)["state"] == "done", service.logs()
    episode = service.episodes(job["id"])[0]
    detail = service.episode_detail(episode["id"])
    house = json.loads((service.data_dir / "houses" / SPLIT / f"{episode['scene_id']}.json").read_text())
    goto(page, f"{service.url}/dashboard/jobs/{job['id']}")
    page.locator(f"a[href='/dashboard/episodes/{episode['id']}']").click()
    page.wait_for_url(f"**/dashboard/episodes/{episode['id']}")
    svg = page.locator("svg#map")
    assert svg.locator("polygon.wall").count() == len(house["walls"])  # an element per wall
    assert svg.locator("line.door").count() == len(house["doors"])
    assert svg.locator("rect.room").count() == len(house["rooms"])
    assert svg.locator("polygon.furniture").count() > 0
    trajectory = detail["trajectory"]
    points = svg.locator("#path").get_attribute("points").split()  # type: ignore[union-attr]
    assert len(points) == len(trajectory) > 2  # a point per step
    assert svg.locator("#goal-area").is_visible() and svg.locator("#start").is_visible()
    px_per_m = float(svg.get_attribute("data-px-per-m"))  # type: ignore[arg-type]
    assert float(svg.locator("#goal-area").get_attribute("r")) == pytest.approx(px_per_m, abs=0.1)  # type: ignore[arg-type]

    def robot() -> tuple[float, float]:
        m = re.match(r"translate\(([-\d.]+) ([-\d.]+)\)", svg.locator("#robot").get_attribute("transform") or "")
        assert m
        return float(m.group(1)), float(m.group(2))

    end = robot()
    assert end == tuple(float(v) for v in points[-1].split(","))
    slider = page.locator("#step-slider")
    slider.fill("0")
    assert robot() == tuple(float(v) for v in points[0].split(","))
    assert page.locator("#step-readout").inner_text().startswith(f"step 0 of {len(trajectory) - 1}: start")
    middle = len(trajectory) // 2
    slider.fill(str(middle))
    assert robot() == tuple(float(v) for v in points[middle].split(","))
    assert robot() != end and math.dist(robot(), end) > 0
    slider.fill(str(len(trajectory) - 1))
    assert robot() == end
    screenshot(page, "episode")


@pytest.fixture(scope="module")
def feudalnav_service(tmp_path_factory: pytest.TempPathFactory, tiny_weights: Path) -> Iterator[tuple[Service, Path]]:
    """A service with an agent worker, FeudalNav weights from `feudalnav train --preset tiny` on synthetic
    demonstrations, and human-feedback steps paced at 100 ms so that the partner can click in time."""
    weights = tiny_weights
    data_dir = tmp_path_factory.mktemp("hf-data")
    make_data(data_dir, houses=1, per_cell=1)
    svc = Service(data_dir=data_dir, log_dir=tmp_path_factory.mktemp("hf-logs"))
    try:
        svc.start_api(60.0, "--max-steps", "200", "--human-step-ms", "100")
        svc.start_agent()
        svc.start_sim("sim-0", 1)
        yield svc, weights
    finally:
        svc.stop()


def test_live_panel_shows_the_view_and_a_click_sends_an_intervention(page: Any, feudalnav_service: tuple[Service, Path]) -> None:
    service, weights = feudalnav_service
    # stop_steps: the tiny weights' stop rule would end the episode within a few steps; this one runs to the cap
    job = service.submit(agent="feudalnav", checkpoint=str(weights), hf_mode="human", seed=2, max_episodes=1,
                         variant={"stop_steps": 1000}, keep_frames=4)
    episode = service.episodes(job["id"])[0]
    goto(page, f"{service.url}/dashboard/episodes/{episode['id']}")
    assert sign_in(page) == "signed in as admin (admin)"
    node = page.locator("#live-graph g.node").first
    node.wait_for(timeout=120_000)  # the first live view with a landmark node
    assert page.locator("#live-view").get_attribute("src").startswith("data:image/jpeg;base64,")  # type: ignore[union-attr]
    assert page.locator("#live-goal").get_attribute("src").startswith("data:image/jpeg;base64,")  # type: ignore[union-attr]
    assert page.locator("#live-status").inner_text().startswith("step ")
    # FeudalNav's goal confidence behind its last action, which the simulated partner reads too
    page.wait_for_function("document.getElementById('live-status').textContent.includes('goal confidence 0.')"
                           " || document.getElementById('live-status').textContent.includes('goal confidence 1.')")
    node_id = int(node.get_attribute("data-node"))  # type: ignore[arg-type]
    node.click()
    assert page.locator("#live-node").input_value() == str(node_id)
    page.locator("#live button[data-kind=toward]").click()
    page.wait_for_function("document.getElementById('live-msg').textContent.startsWith('sent')")
    assert page.locator("#live-msg").inner_text() == f"sent: toward node {node_id}"
    screenshot(page, "live")
    done = service.wait_job(job["id"], timeout=180)
    assert done["state"] == "done", service.logs()
    detail = service.episode_detail(episode["id"])
    assert [(i["node_id"], i["kind"], i["source"], i["delivered"]) for i in detail["interventions"]] == [(node_id, "toward", "human", True)]
    assert "refused" not in service.procs["sim-0"].log()  # the agent worker took it
    page.wait_for_function("!document.getElementById('live')", timeout=30_000)  # the page reloads without the panel when it ends
    assert page.locator("#interventions").inner_text().count("toward") == 1
    # the finished episode: its landmark nodes on the floor plan, the intervened one ringed; the kept frames with the
    # waypoint drawn, one at a time with the stepper (the script shows the last first)
    assert page.locator("#map g.landmark-node").count() == len(detail["landmarks"]) > 0
    assert page.locator(f"#map g.landmark-node.intervened[data-node='{node_id}'] circle.intervention").count() == 1
    frames = page.locator("#frame-strip figure.frame")
    assert frames.count() == 4 and page.locator("#frame-strip svg.frame-view g.waypoint").count() == 4
    assert page.locator("#frame-3").is_visible() and not page.locator("#frame-0").is_visible()
    page.locator("#frame-prev").click()
    assert page.locator("#frame-2").is_visible() and not page.locator("#frame-3").is_visible()
    assert page.locator("#frame-readout").inner_text().startswith("frame 3 of 4")
    page.locator("#step-slider").fill("0")  # the slider brings the frame of that step
    assert page.locator("#frame-0").is_visible()
    screenshot(page, "episode-replay")

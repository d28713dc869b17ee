"""An agent from outside the tree: the example package examples/wall_follower, installed into a temporary folder
(`pip install --target`), is evaluated with no edit of this project by `feudalnav eval`, `feudalnav submit`,
POST /jobs and the dashboard's form, and its bad options get 422.

The api here does not have the package (its processes never see the folder): it learns the agent, and its options,
from the agent worker that has it installed and announces it (its AgentCatalog)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.test_service_support import HEIGHT, SPLIT, Service, TOKEN, WIDTH, clean_env, make_data, wait_for

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "wall_follower"


@pytest.fixture(scope="module")
def plugin_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The example installed as a user would, into a folder of its own (a copy is built: the tree stays clean)."""
    work = tmp_path_factory.mktemp("plugin")
    source = work / "src"
    shutil.copytree(EXAMPLE, source)
    target = work / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-build-isolation", "--no-index",
                    "--target", str(target), str(source)], check=True, timeout=300)
    return target


def with_plugin(plugin_path: Path) -> dict[str, str]:
    env = clean_env()
    env["PYTHONPATH"] = os.pathsep.join([str(plugin_path), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    return env


def feudalnav(*args: str, env: dict[str, str], timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "services.cli", *args], env=env, capture_output=True, text=True,
                          timeout=timeout, check=False)


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("plugin-data")
    make_data(d, houses=1, per_cell=1)
    return d


def test_the_installed_package_is_listed_with_its_options(plugin_path: Path) -> None:
    listed = feudalnav("agents", "--json", env=with_plugin(plugin_path))
    assert listed.returncode == 0, listed.stderr
    agents = {a["name"]: a for a in json.loads(listed.stdout)["agents"]}
    wall = agents["wall_follower"]
    assert (wall["distribution"], wall["version"]) == ("feudalnav-wall-follower", "0.1.0")
    assert [o["name"] for o in wall["options"]] == ["similarity", "side", "wall_distance_m"]
    assert wall["capabilities"]["goal_confidence"] and wall["capabilities"]["observes"]
    without = feudalnav("agents", "--json", env=with_plugin(plugin_path.parent / "nothing-here"))
    assert "wall_follower" not in {a["name"] for a in json.loads(without.stdout)["agents"]}


def test_feudalnav_eval_runs_it_and_refuses_its_bad_options(plugin_path: Path, data: Path, tmp_path: Path) -> None:
    env = with_plugin(plugin_path)
    common = ("eval", "--agent", "wall_follower", "--split", SPLIT, "--subset", "all", "--max-episodes", "2",
              "--data-dir", str(data), "--width", str(WIDTH), "--height", str(HEIGHT), "--no-pictures", "--quiet")
    bad = feudalnav(*common, "--option", "side=up", "--out", str(tmp_path / "bad"), env=env)
    assert bad.returncode == 2 and "variant.side: expected one of ['left', 'right'], got 'up'" in bad.stderr, bad.stderr
    ran = feudalnav(*common, "--option", "side=left", "--out", str(tmp_path / "run"), env=env)
    assert ran.returncode == 0, ran.stderr
    rows = [json.loads(line) for line in (tmp_path / "run" / "results.jsonl").read_text().splitlines()]
    assert len(rows) == 2 and all(r["metrics"]["num_steps"] >= 1 for r in rows)
    unknown = feudalnav(*common, env=with_plugin(plugin_path.parent / "nothing-here"))
    assert unknown.returncode == 2 and "unknown agent 'wall_follower'" in unknown.stderr


@pytest.fixture(scope="module")
def service(plugin_path: Path, data: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Service]:
    svc = Service(data_dir=data, log_dir=tmp_path_factory.mktemp("plugin-logs"),
                  agent_env={"PYTHONPATH": with_plugin(plugin_path)["PYTHONPATH"]})
    try:
        svc.start_api()
        svc.start_sim("sim-0", 2)
        yield svc
    finally:
        svc.stop()


def post(svc: Service, **body: Any) -> Any:
    with svc.client() as c:
        return c.post("/jobs", json={"split": SPLIT, **body})


def get(svc: Service, path: str) -> Any:
    with svc.client() as c:
        return c.get(path)


def test_submit_rest_and_the_form_run_it_through_the_service(service: Service, plugin_path: Path) -> None:
    refused = post(service, agent="wall_follower")
    assert refused.status_code == 422 and "unknown agent 'wall_follower'" in refused.text  # no worker offers it yet
    start_agent_worker(service)

    bad = post(service, agent="wall_follower", variant={"similarity": 1.5, "side": "up"})
    assert bad.status_code == 422, bad.text
    assert [d["loc"] for d in bad.json()["detail"]] == [["body", "variant", "similarity"], ["body", "variant", "side"]]

    submitted = feudalnav("submit", "--agent", "wall_follower", "--variant", "wall_distance_m=0.5", "--split", SPLIT,
                          "--max-episodes", "3", "--api", service.url, "--token", TOKEN, "--wait", "--timeout", "240",
                          env=with_plugin(plugin_path.parent / "nothing-here"))  # the client needs no plugin either
    assert submitted.returncode == 0, submitted.stderr + service.logs()
    assert "Succ" in submitted.stdout and "SPL" in submitted.stdout
    jobs = get(service, "/jobs").json()
    assert [(j["agent"], j["variant"], j["state"], j["counts"]["done"]) for j in jobs] == [
        ("wall_follower", {"wall_distance_m": 0.5}, "done", 3)]

    job_id = submit_through_the_form(service)
    done = service.wait_job(job_id, timeout=240)
    assert done["state"] == "done" and done["agent"] == "wall_follower", service.logs()


def start_agent_worker(service: Service) -> None:
    """The agent worker that has the plugin, once; back when the api lists the agent as served by it."""
    if "agent-0" not in service.procs:
        service.start_agent("agent-0")
    wait_for(lambda: any(a["name"] == "wall_follower" and a["served_by"] == ["agent-0"]
                         for a in get(service, "/agents").json()), 60, "the agent worker's catalog", service)


def test_the_leaderboard_lists_every_agent_with_intervals(service: Service, tiny_weights: Path) -> None:
    """oracle, random, feudalnav (tiny weights) and the plugin on the smoke subset: one table, sorted by success."""
    start_agent_worker(service)
    jobs = [service.submit(agent=agent, subset="smoke", **extra)["id"] for agent, extra in
            (("oracle", {}), ("random", {}), ("feudalnav", {"checkpoint": str(tiny_weights)}), ("wall_follower", {}))]
    for job_id in jobs:
        assert service.wait_job(job_id, timeout=300)["state"] == "done", service.logs()
    board = get(service, f"/leaderboard?split={SPLIT}&subset=smoke").json()
    (table,) = board["tables"]
    rows = {r["agent"]: r for r in table["rows"]}
    assert set(rows) == {"oracle", "random", "feudalnav", "wall_follower"}
    assert table["rows"][0]["agent"] == "oracle" and rows["oracle"]["success"] == 100.0
    assert [r["success"] for r in table["rows"]] == sorted((r["success"] for r in table["rows"]), reverse=True)
    for r in table["rows"]:
        lo, hi = r["success_ci"]
        assert lo <= r["success"] <= hi and hi - lo > 0 and r["episodes"] == table["episodes"]
    assert rows["feudalnav"]["checkpoint"] == str(tiny_weights)
    page = get(service, f"/dashboard/leaderboard?split={SPLIT}&subset=smoke").text
    for agent in rows:
        assert f'data-agent="{agent}"' in page


def submit_through_the_form(service: Service) -> int:
    """The jobs page's form, in Chromium where one is installed; else what the form does: its agent list is the
    server's, and it posts the fields as JSON to POST /jobs."""
    page_html = get(service, "/dashboard").text
    assert "<option>wall_follower</option>" in page_html
    try:
        from tests.test_dashboard_browser import find_chromium, submit_through_form
    except pytest.skip.Exception:
        find_chromium = None  # type: ignore[assignment]
    executable = find_chromium() if find_chromium is not None else None
    if executable is None:
        response = post(service, agent="wall_follower", max_episodes=2)
        assert response.status_code == 201, response.text
        return int(response.json()["id"])
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=executable, args=["--no-sandbox", "--disable-dev-shm-usage"])
        try:
            page = browser.new_context().new_page()
            page.set_default_timeout(30_000)
            return submit_through_form(page, service, agent="wall_follower", max_episodes="2", variant="side=left")
        finally:
            browser.close()

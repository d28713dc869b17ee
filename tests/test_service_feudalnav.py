"""FeudalNav through the service (real processes on loopback), with the simulated human partner: the results and
the simulated interventions equal the in-process loop's, episode by episode.

The weights come from `feudalnav train --preset tiny` on the synthetic LAVN fixture (64x48 networks, the test
camera's size). One runner thread, so that the agent worker never batches two episodes: batched convolutions
may round differently from single ones, and this test compares actions bit for bit.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.test_service_support import Service, assert_table_equals, in_process_results, make_data

pytestmark = pytest.mark.slow
MAX_STEPS = 60  # one look of the simulated human (every 40 steps) per episode
# these tests are about the partner, not the stop: the tiny head's P(stop) can pass its 0.5 in the first steps
NO_STOP = {"stop_steps": MAX_STEPS + 1}


@pytest.fixture(scope="module")
def weights(tiny_weights: Path) -> Path:
    return tiny_weights


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory):
    """One service for both tests (they kill nothing; a fresh job each). The pace applies to hf_mode human only."""
    data_dir = tmp_path_factory.mktemp("fn-data")
    episodes = make_data(data_dir, houses=1, per_cell=1)
    svc = Service(data_dir=data_dir, log_dir=tmp_path_factory.mktemp("fn-logs"))
    try:
        svc.start_api(60.0, "--max-steps", str(MAX_STEPS), "--human-step-ms", "60")
        svc.start_agent()
        svc.start_sim("sim-0", 1)
        yield svc, episodes
    finally:
        svc.stop()


def test_feudalnav_with_simulated_human_through_the_service(weights: Path, service: tuple[Service, list]) -> None:
    svc, episodes = service
    job = svc.submit(agent="feudalnav", checkpoint=str(weights), hf_mode="simulated", seed=2, max_episodes=2,
                     variant=NO_STOP, keep_frames=3)
    done = svc.wait_job(job["id"], timeout=240)
    assert done["state"] == "done", svc.logs()
    rows = svc.episodes(job["id"])
    keys = sorted(r["episode_key"] for r in rows)
    reference = in_process_results(svc.data_dir, [e for e in episodes if e.key in keys], "feudalnav", seed=2,
                                   options={"checkpoint": str(weights), **NO_STOP}, hf_mode="simulated",
                                   max_steps=MAX_STEPS)
    assert keys == sorted(reference) and len(keys) == 2
    for row in rows:
        detail = svc.episode_detail(row["id"])
        ref = reference[row["episode_key"]]
        assert detail["trajectory"] == ref["trajectory"], row["episode_key"]
        # the agent worker's goal confidence reaches the sim side's episode loop as in process, step for step
        assert detail["goal_trace"] == ref["goal_trace"], row["episode_key"]
        assert ref["goal_trace"] is not None and len(ref["goal_trace"]["confidence"]) == ref["metrics"]["num_steps"]
        assert [(i["node_id"], i["kind"], i["source"]) for i in detail["interventions"]] == [
            (i["node_id"], i["kind"], "simulated") for i in ref["agent_info"]["interventions"]], row["episode_key"]
        # keep_frames: three frames over the episode, each with the agent's waypoint; landmark nodes at world poses
        steps = ref["metrics"]["num_steps"]
        assert [f["step"] for f in detail["frames"]][::2] == [0, steps - 1] and len(detail["frames"]) == 3
        assert all(f["waypoint"] is not None and not f["dropped"] for f in detail["frames"])
        assert detail["landmarks"] and [n[0] for n in detail["landmarks"]] == list(range(len(detail["landmarks"])))
        for node_id, step, x, y in detail["landmarks"]:
            assert (x, y) == pytest.approx(ref["trajectory"][step][:2], abs=1e-3), node_id
    # the tiny agent does not get far in 40 steps: the partner steps in, so the comparison above is not empty
    assert any(ref["agent_info"]["interventions"] for ref in reference.values())
    # Table 1, reach / stop figures and the goal AUC pooled over the steps equal the in-process figures
    results = assert_table_equals(svc, job["id"], reference)
    assert results["goal_steps"] == sum(ref["metrics"]["num_steps"] for ref in reference.values())


def test_a_jobs_partner_parameters_reach_the_simulated_partner(weights: Path, service: tuple[Service, list]) -> None:
    """The job's `partner`: the tiny head's goal confidence never reaches the default 0.9, so a partner that says
    "not here" from any confidence on, a step apart, clicks "away" on the agent's node from the first step: as many
    clicks as it may make, every one an "away", the same as the in-process loop with the same parameters."""
    svc, episodes = service
    partner = {"not_here_confidence": 0.0, "not_here_m": 0.0, "not_here_spacing_m": 0.0, "max_interventions": 3}
    job = svc.submit(agent="feudalnav", checkpoint=str(weights), hf_mode="simulated", seed=4, max_episodes=1,
                     variant=NO_STOP, partner=partner)
    assert job["partner"] == partner
    done = svc.wait_job(job["id"], timeout=240)
    assert done["state"] == "done", svc.logs()
    (row,) = svc.episodes(job["id"])
    (ref,) = in_process_results(svc.data_dir, [e for e in episodes if e.key == row["episode_key"]], "feudalnav", seed=4,
                                options={"checkpoint": str(weights), **NO_STOP}, hf_mode="simulated",
                                max_steps=MAX_STEPS, partner=partner).values()
    clicks = [(i["node_id"], i["kind"]) for i in svc.episode_detail(row["id"])["interventions"]]
    assert clicks == [(i["node_id"], i["kind"]) for i in ref["agent_info"]["interventions"]]
    assert len(clicks) == 3 and {kind for _, kind in clicks} == {"away"}, clicks
    assert ref["agent_info"]["not_here"] >= 1  # FeudalNav took them as "not here"


def test_human_partner_sees_the_episode_and_steps_in(weights: Path, service: tuple[Service, list]) -> None:
    """hf_mode human: the sim worker publishes the live view, paced; the partner reads it over REST, names a node
    of the graph it shows, and the intervention reaches the agent and is stored with the episode."""
    import time

    svc, _ = service
    sim_log_start = len(svc.procs["sim-0"].log())  # the shared sim worker's log before this test's job
    job = svc.submit(agent="feudalnav", checkpoint=str(weights), hf_mode="human", seed=2, max_episodes=1,
                     variant=NO_STOP)
    episode = svc.episodes(job["id"])[0]
    live: dict = {}
    with svc.client() as c:
        deadline = time.monotonic() + 120
        while not live.get("landmarks"):
            assert time.monotonic() < deadline, f"no live view with landmarks: {live}\n{svc.logs()}"
            r = c.get(f"/episodes/{episode['id']}/live")
            live = r.json() if r.status_code == 200 else {}
            time.sleep(0.1)
        assert live["episode_key"] == episode["episode_key"] and live["step_index"] < MAX_STEPS
        assert "live-graph" in c.get(f"/dashboard/episodes/{episode['id']}").text
        node = live["landmarks"][0]["node_id"]
        bad = c.post(f"/jobs/{job['id']}/interventions", json={"episode_key": episode["episode_key"], "node_id": 999, "kind": "away"})
        assert bad.status_code == 422 and "node_id" in bad.json()["message"]
        sent = c.post(f"/jobs/{job['id']}/interventions", json={"episode_key": episode["episode_key"], "node_id": node, "kind": "toward"})
        assert sent.status_code == 201, sent.text
    done = svc.wait_job(job["id"], timeout=120)
    assert done["state"] == "done", svc.logs()
    detail = svc.episode_detail(episode["id"])
    assert [(i["node_id"], i["kind"], i["source"], i["delivered"]) for i in detail["interventions"]] == [(node, "toward", "human", True)]
    assert "refused" not in svc.procs["sim-0"].log(since=sim_log_start)  # the agent took it

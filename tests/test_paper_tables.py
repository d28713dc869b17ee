"""bench/paper_tables.py against a real service (api, sim worker, agent worker on loopback) running the random and
oracle agents on a smoke subset: one job per row, the tables written, a failed row reported as failed, rows the
checkpoint cannot build reported as not run, and a rerun reusing the finished jobs with the same numbers."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from services.signals import parent_death_preexec
from tests.test_service_support import ROOT, SPLIT, Service, TOKEN, clean_env, make_data

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory):
    data_dir = tmp_path_factory.mktemp("pt-data")
    make_data(data_dir, houses=1, per_cell=2)  # 4 cells (no hard ones in a small house) x 2: its `smoke` subset
    svc = Service(data_dir=data_dir, log_dir=tmp_path_factory.mktemp("pt-logs"))
    try:
        svc.start_api(60.0, "--max-steps", "80")
        svc.start_agent()
        svc.start_sim("sim-0", 4)
        yield svc
    finally:
        svc.stop()


def run_tables(svc: Service, out: Path, bc: Path) -> subprocess.CompletedProcess[str]:
    argv = [sys.executable, str(ROOT / "bench" / "paper_tables.py"), "--api", svc.url, "--token", TOKEN,
            "--data-dir", str(svc.data_dir), "--split", SPLIT, "--subset", "smoke", "--cut-per-cell", "1",
            "--rows", "t1_oracle", "t1_random", "t1_bc", "t2_nompm_rgb_det", "t3_feedback",
            "--bc-checkpoint", str(bc), "--checkpoint", str(out.parent / "no_rgb_nompm"), "--out", str(out), "--timeout", "120"]
    env = clean_env()
    return subprocess.run(argv, capture_output=True, text=True, cwd=ROOT, timeout=180, env={**env, "OMP_NUM_THREADS": "1"},
                          preexec_fn=parent_death_preexec())


def test_tables_through_the_service_and_a_resumed_rerun(service: Service, tmp_path: Path) -> None:
    broken = tmp_path / "broken_bc"  # files there, so the local check passes; the agent worker cannot load them
    broken.mkdir()
    (broken / "bc.pt").write_bytes(b"not a state dict")
    (broken / "bc.json").write_text("{}")
    out = tmp_path / "out"
    lacking = tmp_path / "no_rgb_nompm"  # a FeudalNav checkpoint without the RGB no-MPM WayNet: that row is not run
    lacking.mkdir()
    manifest = json.loads((ROOT / "agent_worker" / "weights" / "manifest.json").read_text())
    manifest["waynet_variants"] = [v for v in manifest["waynet_variants"] if v != "rgb_nompm"]
    (lacking / "manifest.json").write_text(json.dumps(manifest))
    first = run_tables(service, out, broken)
    assert first.returncode == 1 and "Traceback" not in first.stderr, first.stdout + first.stderr + service.logs()
    body = json.loads((out / "paper_tables.json").read_text())
    rows = body["rows"]
    assert rows["t1_oracle"]["state"] == rows["t1_random"]["state"] == "done"
    assert rows["t1_bc"]["state"] == "failed" and "BC weights of format" in rows["t1_bc"]["error"]
    assert "no WayNet variant 'rgb_nompm'" in rows["t2_nompm_rgb_det"]["not_run"] and "job_id" not in rows["t2_nompm_rgb_det"]
    assert "t1_feudalnav" in rows["t3_feedback"]["not_run"]
    assert body["cut"] == {"name": "smoke_cut1", "per_cell": 1, "episodes": 4} and body["episodes"] == 8
    assert body["checkpoints"]["bc"]["digest"] and body["checkpoints"]["bc"]["path"] == str(broken)
    oracle = {(c["curvature"], c["difficulty"]): c for c in rows["t1_oracle"]["table_cells"]}
    assert oracle[("straight", "average")]["success"] == 100.0 and rows["t1_oracle"]["episodes"] == 8
    md = (out / "paper_tables.md").read_text()
    for text in ("## Table 1: FeudalNav against baselines", "## Table 2", "## Table 3", "| straight | Random |",
                 "FAILED (job", "not run: the checkpoint has no WayNet variant", "19.5 / 18.8", "Not made: not run"):
        assert text in md, text
    # the cut is a subset of its own (one cell file per cell) that the api serves
    assert len(list((service.data_dir / "episodes" / SPLIT / "subsets" / "smoke_cut1").glob("*.json.gz"))) == 4
    assert service.submit(agent="random", split=SPLIT, subset="smoke_cut1")["total"] == 4

    again = run_tables(service, out, broken)
    assert again.returncode == 1, again.stdout + again.stderr
    for row in ("t1_oracle", "t1_random"):
        assert f"[{row}] reusing job {rows[row]['job_id']} (done)" in again.stdout
    rerun = json.loads((out / "paper_tables.json").read_text())["rows"]
    assert rerun["t1_random"]["table_cells"] == rows["t1_random"]["table_cells"]
    assert rerun["t1_bc"]["job_id"] != rows["t1_bc"]["job_id"] and rerun["t1_bc"]["state"] == "failed"  # failed: resubmitted


def test_bc_runs_through_the_service(service: Service, tiny_weights: Path) -> None:
    """The BC baseline trained by `feudalnav train --preset tiny` runs as a job (the agent worker batches its
    episodes: 4 run at once); its P(stop) is recorded as the goal confidence."""
    job = service.submit(agent="bc", split=SPLIT, subset="smoke", checkpoint=str(tiny_weights), variant={"threads": 1})
    done = service.wait_job(job["id"], timeout=120)
    assert done["state"] == "done", service.logs()
    with service.client() as c:
        results = c.get(f"/jobs/{job['id']}/results").json()
    assert results["episodes"] == 8 and results["goal_steps"] > 0

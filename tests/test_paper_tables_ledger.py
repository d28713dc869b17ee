"""bench/paper_tables.py's ledger without a service: a run with --rows keeps the rows earlier runs made and names
the run of each, a ledger from before `runs` is read as one run, and a kept row made on other episodes than this
run's is flagged instead of being shown beside it."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import pytest

from tests.test_service_support import ROOT

sys.path.insert(0, str(ROOT / "bench"))
import paper_tables as pt  # noqa: E402

CELLS = [{"curvature": c, "difficulty": d, "success": 50.0, "spl": 40.0, "reach": 60.0, "stop_precision": 70.0,
          "num_steps": 100.0, "collisions": 2.0} for c in ("straight", "curved") for d in ("easy", "medium", "hard", "average")]


def header(command: str, cut: str = "standard_cut20") -> dict[str, Any]:
    return {"command": command, "api": "http://127.0.0.1:8000", "split": "test", "subset": "standard", "episodes": 600,
            "cut": {"name": cut, "per_cell": int(cut.rsplit("cut", 1)[1]), "episodes": 6 * int(cut.rsplit("cut", 1)[1])},
            "machine": {"cpu": "cpu", "cores_usable": 2}, "workers": [], "checkpoints": {}}


def done_row(row_id: str, job: int, subset: str) -> dict[str, Any]:
    return {"name": row_id, "table": 1 if row_id.startswith("t1") else 2, "job_id": job, "state": "done",
            "body": {"agent": "feudalnav", "variant": {}, "split": "test", "subset": subset, "hf_mode": "none", "seed": 0},
            "table_cells": CELLS}


def plan(cut: str = "standard_cut20") -> pt.Plan:
    return pt.Plan("test", "standard", cut, {}, {})


def test_an_old_ledger_is_one_run_and_its_rows_are_kept_by_a_run_of_other_rows(tmp_path: Path) -> None:
    path = tmp_path / "paper_tables.json"
    old = {**header("python bench/paper_tables.py --rows t1_random"), "finished": "2026-12-16 23:11 UTC",
           "rows": {"t1_random": done_row("t1_random", 6, "standard")}}
    path.write_text(json.dumps(old))
    ledger = pt.Ledger(path, header("python bench/paper_tables.py --rows t2_mpm_rgbd_det"))
    assert ledger.run == 1 and ledger.rows["t1_random"]["run"] == 0
    assert ledger.runs[0]["command"].endswith("--rows t1_random") and ledger.runs[0]["finished"] == "2026-12-16 23:11 UTC"
    ledger.rows["t2_mpm_rgbd_det"] = {**done_row("t2_mpm_rgbd_det", 1, "standard_cut20"), "run": ledger.run}
    ledger.mark_other_episodes(plan())
    ledger.save()
    md = pt.markdown(pt.Ledger(path, header("again")), list(pt.ROWS))
    assert "| straight | Random | 50.0 | 40.0 |" in md and "| 6 (run 0) |" in md and "| 1 (run 1) |" in md
    assert "- run 0: `python bench/paper_tables.py --rows t1_random`, finished 2026-12-16 23:11 UTC" in md
    assert "- run 1: `python bench/paper_tables.py --rows t2_mpm_rgbd_det`, not finished" in md
    assert "- run 2" not in md  # the run making this markdown holds no row
    assert "not run yet: no run of the script has had this row in --rows" in md  # e.g. the oracle row
    assert json.loads(path.read_text())["runs"][1]["command"].endswith("t2_mpm_rgbd_det")


@pytest.mark.parametrize("cut, flagged", [("standard_cut20", False), ("standard_cut10", True)])
def test_a_kept_row_of_other_episodes_is_flagged_not_shown(tmp_path: Path, cut: str, flagged: bool) -> None:
    path = tmp_path / "paper_tables.json"
    first = pt.Ledger(path, header("first"))
    first.rows["t2_mpm_rgbd_det"] = {**done_row("t2_mpm_rgbd_det", 3, "standard_cut20"), "run": 0}
    first.save()
    ledger = pt.Ledger(path, header("second", cut))
    ledger.mark_other_episodes(plan(cut))
    md = pt.markdown(ledger, list(pt.ROWS))
    line = next(x for x in md.splitlines() if x.startswith("| straight | mpm_rgbd_det |"))
    assert ("made on test/standard_cut20, not these episodes: rerun the row" in line) is flagged
    assert ("| 50.0 | 40.0 |" in line) is not flagged
    assert ledger.rows["t2_mpm_rgbd_det"]["table_cells"] == CELLS  # the record is kept either way


def test_table3_is_shown_only_for_the_rows_own_job(tmp_path: Path) -> None:
    ledger = pt.Ledger(tmp_path / "paper_tables.json", header("run"))
    ledger.rows["t3_feedback"] = {"name": "t3", "table": 3, "job_id": 9, "state": "done"}
    made = {"base_job": 8, "feedback_job": 9, "rerun_episodes": 2, "recovered": 1, "average": {"without": [1, 1], "with": [2, 2]},
            "cells": {d: {"episodes": 1, "reruns": 1, "without": [1, 1], "with": [2, 2], "interventions_per_trial": 3.0}
                      for d in ("easy", "medium", "hard")}}
    ledger.extra["table3"] = made
    assert "1 of 2 failures succeeded with the partner" in pt.markdown(ledger, list(pt.ROWS))
    made["failures"] = {"false_stop": {"episodes": 1, "recovered": 0}, "passed": {"episodes": 1, "recovered": 1},
                        "never_near": {"episodes": 0, "recovered": 0}}
    assert "- came within 1 m of the goal but never stopped: 1 (1 recovered)" in pt.markdown(ledger, list(pt.ROWS))
    ledger.rows["t3_feedback"]["job_id"] = 12  # a newer job of the row, its table not made yet
    assert "Not made" in pt.markdown(ledger, list(pt.ROWS))


@pytest.mark.parametrize("metrics, kind", [
    ({"success": 1.0, "stopped": True, "reach": 1.0}, None),
    ({"success": 0.0, "stopped": True, "reach": 1.0}, "false_stop"),  # passed near the goal, then stopped elsewhere
    ({"success": 0.0, "stopped": False, "reach": 1.0}, "passed"),
    ({"success": 0.0, "stopped": False, "reach": 0.0}, "never_near"),
])
def test_failure_kind(metrics: dict[str, float], kind: str | None) -> None:
    assert pt.failure_kind(metrics) == kind


def test_checkpoint_changes_name_the_files() -> None:
    before = {"a.pt": "1", "b.pt": "2", "manifest.json": "3"}
    after = {"a.pt": "1", "manifest.json": "4", "waynet_rgb_nompm.pt": "5"}
    assert pt.checkpoint_changes(before, after) == "added waynet_rgb_nompm.pt; changed manifest.json; removed b.pt"
    assert pt.checkpoint_changes(before, dict(before)) == ""


def test_report_only_rewrites_the_tables_and_submits_nothing(tmp_path: Path) -> None:
    class NoService:  # a service that holds none of the ledger's jobs: Table 3 is not remade, nothing submitted
        def get(self, path: str, **params: Any) -> Any:
            return None

        def submit(self, body: dict[str, Any]) -> dict[str, Any]:
            raise AssertionError("--report-only submitted a job")

    assert pt.report_only(NoService(), tmp_path) == 2  # no JSON yet
    first = pt.Ledger(tmp_path / "paper_tables.json", {**header("python bench/paper_tables.py --rows t1_random"), "rows_spec": []})
    first.rows["t1_random"] = {**done_row("t1_random", 6, "standard"), "run": 0}
    first.save()
    assert pt.report_only(NoService(), tmp_path) == 0
    body = json.loads((tmp_path / "paper_tables.json").read_text())
    assert len(body["runs"]) == 1 and body["rows"]["t1_random"]["job_id"] == 6
    assert "| straight | Random | 50.0 | 40.0 |" in (tmp_path / "paper_tables.md").read_text()


def test_same_episodes_compares_the_table2_defaults_row_with_table1(tmp_path: Path) -> None:
    ledger = pt.Ledger(tmp_path / "paper_tables.json", header("run"))
    ledger.rows["t1_feudalnav"] = done_row("t1_feudalnav", 1, "standard")
    ledger.rows["t2_mpm_rgbd_cl"] = done_row("t2_mpm_rgbd_cl", 5, "standard_cut20")
    eps = {1: [{"episode_key": f"e{i}", "success": 1.0, "spl": 0.5 + i / 10} for i in range(6)],
           5: [{"episode_key": f"e{i}", "success": 1.0, "spl": 0.5 + i / 10 + (i == 2)} for i in range(3)]}

    class Service:
        def get(self, path: str, **params: Any) -> Any:
            job_id = int(path.rsplit("/", 1)[1])
            body = ledger.rows["t1_feudalnav" if job_id == 1 else "t2_mpm_rgbd_cl"]["body"]
            return {**body, "id": job_id, "checkpoint": None, "filters": {}}

        def episodes(self, job_id: int) -> list[dict[str, Any]]:
            return eps[job_id]

    assert pt.same_episodes(Service(), ledger) == {"table1_job": 1, "table2_job": 5, "episodes": 3, "identical": 2}
    ledger.rows["t2_mpm_rgbd_cl"]["state"] = "running"
    assert pt.same_episodes(Service(), ledger) is None


def test_every_row_has_its_place_in_the_run_order() -> None:
    assert sorted(pt.RUN_ORDER) == sorted(r.id for r in pt.ROWS) and len(set(pt.RUN_ORDER)) == len(pt.ROWS)
    for row in pt.ROWS:  # a row that reruns another's failures comes after it
        if row.failures_of is not None:
            assert pt.RUN_ORDER.index(row.failures_of) < pt.RUN_ORDER.index(row.id)


def test_report_only_without_the_service_makes_the_tables_from_the_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out"
    out.mkdir()
    feudalnav = {**done_row("t2_mpm_rgbd_cl", 3, "standard_cut20"), "run": 0,
                 "per_episode": {f"e{i}": ["straight", "easy", float(i % 2), 0.5 * (i % 2)] for i in range(10)}}
    det = {**done_row("t2_mpm_rgbd_det", 4, "standard_cut20"), "run": 0,
           "per_episode": {f"e{i}": ["straight", "easy", 1.0, 0.5] for i in range(10)}}
    (out / "paper_tables.json").write_text(json.dumps({**header("python bench/paper_tables.py"), "runs": [],
                                                       "rows": {"t2_mpm_rgbd_cl": feudalnav, "t2_mpm_rgbd_det": det}}))
    # port 9 (discard) refuses at once; no token anywhere: neither is needed to rewrite the tables
    argv = ["--report-only", "--out", str(out), "--api", "http://127.0.0.1:9", "--data-dir", str(tmp_path / "none")]
    assert pt.main(argv) == 0
    assert "did not answer" in capsys.readouterr().err
    md = (out / "paper_tables.md").read_text()
    assert "| straight | mpm_rgbd_det | 10 | +50.0 [" in md and "| 5 / 0 |" in md
    with pytest.raises(ValueError, match="no api token"):  # a run that submits jobs still needs one
        pt.main(["--out", str(out), "--api", "http://127.0.0.1:9", "--data-dir", str(tmp_path / "none")])


def test_failures_by_kind_counts_each_kind_and_its_recoveries() -> None:
    kinds = {"a": "false_stop", "b": "false_stop", "c": "passed", "d": None}
    got = pt.failures_by_kind(kinds, {"a": True, "b": False, "c": True, "d": True})
    assert got == {"false_stop": {"episodes": 2, "recovered": 1}, "passed": {"episodes": 1, "recovered": 1},
                   "never_near": {"episodes": 0, "recovered": 0}}


class FakeApi:
    """Just enough of paper_tables.Api for start_row: one stored job, and submissions counted."""

    def __init__(self, job: dict[str, Any]) -> None:
        self.job, self.submitted = job, []

    def get(self, path: str, **params: Any) -> Any:
        return self.job if path == f"/jobs/{self.job['id']}" else None

    def submit(self, body: dict[str, Any]) -> dict[str, Any]:
        self.submitted.append(body)
        return {"id": 100 + len(self.submitted), "total": 8}


def test_a_recorded_job_is_reused_only_under_the_same_agent_defaults(tmp_path: Path) -> None:
    """A row's variant names only what differs from the defaults: once a default changed, the job recorded under
    the old one is not the row's any more, and a new one is submitted."""
    row = next(r for r in pt.ROWS if r.id == "t1_feudalnav")
    plan = pt.Plan("test", "standard", "standard_cut50", {}, {}, {"feudalnav": "d1"})
    body = plan.body(row, {})
    job = {"id": 7, "state": "done", "agent": "feudalnav", "variant": {}, "split": "test", "subset": "standard",
           "hf_mode": "none", "seed": 0, "checkpoint": None, "filters": {}}
    defaults = pt.agent_defaults("feudalnav")
    assert defaults["close_in_steps"] == 2
    for recorded, reused in ((defaults, True), ({**defaults, "close_in_steps": 0}, False), (None, False)):
        ledger = pt.Ledger(tmp_path / f"l{reused}{recorded is None}.json", header("x"))
        ledger.rows["t1_feudalnav"] = {"job_id": 7, "body": body, "digest": "d1",
                                       **({"defaults": recorded} if recorded is not None else {})}
        api = FakeApi(job)
        got = pt.start_row(api, ledger, plan, row, {})  # type: ignore[arg-type]
        assert (got == 7) == reused and len(api.submitted) == (0 if reused else 1)
        assert ledger.rows["t1_feudalnav"]["defaults"] == defaults


class _Jobs:
    """An api that holds some jobs, as GET /jobs/N answers them."""

    def __init__(self, jobs: dict[int, dict[str, Any]]) -> None:
        self.jobs = jobs

    def get(self, path: str) -> dict[str, Any] | None:
        return self.jobs.get(int(path.rsplit("/", 1)[1]))


def _job(job_id: int, hf_mode: str = "none", failures_of: int | None = None, state: str = "done",
         digest: str | None = "d1", variant: dict[str, Any] | None = None) -> dict[str, Any]:
    return {"id": job_id, "agent": "feudalnav", "variant": variant or {}, "split": "test", "subset": "standard",
            "hf_mode": hf_mode, "seed": 0, "checkpoint": None, "state": state, "checkpoint_digest": digest,
            "filters": {"failures_of": failures_of}}


def test_adopted_jobs_become_rows_that_a_run_reuses_and_a_mismatch_is_refused(tmp_path: Path) -> None:
    ledger = pt.Ledger(tmp_path / "paper_tables.json", header("python bench/paper_tables.py --adopt"))
    p = pt.Plan("test", "standard", "standard_cut20", {}, {}, {"feudalnav": "d1"})
    api = _Jobs({28: _job(28), 29: _job(29, "simulated", failures_of=28), 30: _job(30, "simulated", failures_of=7),
                 31: _job(31, digest="other"), 32: _job(32, state="running"), 33: _job(33, variant={"worker": "det"})})
    # Table 3's row reruns the failures of Table 1's: adopted in that order whatever the order given
    pt.adopt_rows(api, ledger, p, {"t3_feedback": 29, "t1_feudalnav": 28})
    assert ledger.rows["t1_feudalnav"]["job_id"] == 28 and ledger.rows["t3_feedback"]["body"]["failures_of"] == 28
    assert ledger.rows["t1_feudalnav"]["defaults"] == pt.agent_defaults("feudalnav")
    saved = json.loads((tmp_path / "paper_tables.json").read_text())["rows"]
    assert saved["t3_feedback"]["job_id"] == 29 and saved["t3_feedback"]["adopted"]
    for adopt, words in (({"t3_feedback": 29}, "adopt that row's too"),
                         ({"t1_feudalnav": 28, "t3_feedback": 30}, "not this row's"), ({"t1_feudalnav": 31}, "weights other"),
                         ({"t1_feudalnav": 32}, "running, not done"), ({"t1_feudalnav": 33}, "not this row's"),
                         ({"t1_feudalnav": 99}, "no job 99")):
        fresh = pt.Ledger(tmp_path / f"other{len(words)}.json", header("again"))
        with pytest.raises(ValueError, match=words):
            pt.adopt_rows(api, fresh, p, adopt)
        assert "t1_feudalnav" not in fresh.rows and "t3_feedback" not in fresh.rows


def test_a_job_that_named_todays_defaults_as_options_is_adopted_and_reused(tmp_path: Path) -> None:
    """A bench's --variant run before the default changed names as options what the defaults are now: its options
    resolve over today's defaults to the row's, so it stands for the row (and the job's own variant is recorded);
    one whose named option differs from today's default does not."""
    defaults = pt.agent_defaults("feudalnav")
    assert defaults["clearance_near_goal_bumps"] is True and defaults["close_in_steps"] == 2
    p = pt.Plan("test", "standard", "standard_cut20", {}, {}, {"feudalnav": "d1"})
    api = _Jobs({62: _job(62, variant={"clearance_near_goal_bumps": True}),
                 63: _job(63, variant={"clearance_near_goal_bumps": False})})
    ledger = pt.Ledger(tmp_path / "paper_tables.json", header("python bench/paper_tables.py --adopt"))
    pt.adopt_rows(api, ledger, p, {"t1_feudalnav": 62})
    rec = ledger.rows["t1_feudalnav"]
    assert rec["job_id"] == 62 and rec["body"]["variant"] == {} and rec["job_variant"] == {"clearance_near_goal_bumps": True}
    row = next(r for r in pt.ROWS if r.id == "t1_feudalnav")
    assert pt.start_row(api, ledger, p, row, {}) == 62  # type: ignore[arg-type]  # a later run reuses it
    with pytest.raises(ValueError, match="not this row's"):
        pt.adopt_rows(api, pt.Ledger(tmp_path / "other.json", header("again")), p, {"t1_feudalnav": 63})
    assert not pt.job_matches(api.jobs[62], rec["body"])  # without the defaults: only the exact options match

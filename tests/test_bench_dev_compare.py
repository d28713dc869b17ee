"""bench/bench_dev.py --compare: two recorded dev runs paired episode by episode, from dev.json or, for runs
recorded before it kept per-episode outcomes, from their per-episode files; pairs pooled across samples."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import pytest

from tests.test_service_support import ROOT

sys.path.insert(0, str(ROOT / "bench"))
import bench_dev  # noqa: E402

CELLS = [(c, d) for c in ("straight", "curved") for d in ("easy", "medium", "hard")]


def outcomes(successes: list[int], prefix: str = "ep") -> dict[str, list[Any]]:
    """Ten episodes per cell; the first successes[i] of cell i succeed (SPL 0.5 each)."""
    return {f"{prefix}_{c}_{d}_{k}": [c, d, float(k < s), 0.5 * (k < s)]
            for (c, d), s in zip(CELLS, successes) for k in range(10)}


def write_runs(tmp_path: Path, runs: dict[str, dict[str, Any]]) -> Path:
    path = tmp_path / "dev.json"
    path.write_text(json.dumps({"benchmark": "dev", "runs": runs}))
    return path


def test_a_better_run_is_ahead_and_the_interval_is_on_its_side(tmp_path: Path) -> None:
    path = write_runs(tmp_path, {"base": {"per_episode": outcomes([5] * 6)}, "new": {"per_episode": outcomes([8] * 6)}})
    [line] = bench_dev.paired_lines(path, [["base", "new"]], tmp_path)
    assert line.startswith("new - base: success +30.0 [")
    low = float(line.split("[")[1].split(",")[0])
    assert low > 0
    assert "over 60 episodes, 18 better, 0 worse" in line
    assert "spl +15.0" in line


def test_runs_without_per_episode_outcomes_are_read_from_their_files_and_pairs_pool(tmp_path: Path) -> None:
    runs_dir = tmp_path / "runs"
    runs_dir.mkdir()
    rows = [{"episode_key": k, "curvature": v[0], "difficulty": v[1], "metrics": {"success": v[2], "spl": v[3]}}
            for k, v in outcomes([5] * 6).items()]
    (runs_dir / "dev_old.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    path = write_runs(tmp_path, {"old": {}, "new": {"per_episode": outcomes([5] * 6)},
                                 "v2_old": {"per_episode": outcomes([2] * 6, "v2")},
                                 "v2_new": {"per_episode": outcomes([4] * 6, "v2")}})
    lines = bench_dev.paired_lines(path, [["old", "new"], ["v2_old", "v2_new"]], runs_dir)
    assert lines[0].startswith("new - old: success +0.0 [+0.0, +0.0]")
    assert lines[1].startswith("v2_new - v2_old: success +20.0")
    # pooled: 120 episodes, the same key in both samples kept apart
    assert lines[2].startswith("pooled: success +10.0") and "over 120 episodes, 12 better" in lines[2]


def test_an_unknown_run_or_one_without_outcomes_is_named(tmp_path: Path) -> None:
    path = write_runs(tmp_path, {"base": {"per_episode": outcomes([5] * 6)}, "bare": {}})
    with pytest.raises(SystemExit, match="no run 'nope'"):
        bench_dev.paired_lines(path, [["base", "nope"]], tmp_path)
    with pytest.raises(SystemExit, match="'bare' has no per-episode outcomes"):
        bench_dev.paired_lines(path, [["base", "bare"]], tmp_path)


def test_the_test_bench_pairs_two_jobs_episode_by_episode() -> None:
    """bench_test_standard --paired-with: the episodes of both jobs (paper_tables.Api.episodes), paired by key."""
    import bench_test_standard as bts

    def items(successes: list[int]) -> list[dict[str, Any]]:
        return [{"episode_key": k, "curvature": v[0], "difficulty": v[1], "success": v[2], "spl": v[3]}
                for k, v in outcomes(successes).items()]

    class FakeApi:
        def episodes(self, job_id: int) -> list[dict[str, Any]]:
            return {1: items([5] * 6), 2: items([7] * 6)}[job_id]

    got = bts.paired_with(FakeApi(), 2, 1)
    assert got["both_success"]["difference"] == 20.0 and got["both_success"]["episodes"] == 60
    assert got["straight_success"]["better"] == 6 and got["curved_spl"]["difference"] == 10.0
    assert got["both_success"]["low"] > 0


def test_the_test_bench_feedback_reruns_the_failures_and_makes_table3(monkeypatch: pytest.MonkeyPatch) -> None:
    """bench_test_standard --feedback: a simulated-partner job over the base job's failures, then Table 3 of the two
    (paper_tables.table3: cells without / with the partner, lift, failures by kind, interventions per rerun)."""
    import argparse

    import bench_test_standard as bts

    base = outcomes([5] * 6)
    failed = [k for k, v in base.items() if v[2] < 1.0]
    fixed = set(failed[::3])  # the partner recovers every third failure
    episodes = {1: [{"id": n, "episode_key": k, "curvature": v[0], "difficulty": v[1], "success": v[2], "spl": v[3]}
                    for n, (k, v) in enumerate(base.items())],
                2: [{"id": 1000 + n, "episode_key": k, "curvature": base[k][0], "difficulty": base[k][1],
                     "success": float(k in fixed), "spl": 0.4 * (k in fixed)} for n, k in enumerate(failed)]}
    by_id = {e["id"]: e for job in episodes.values() for e in job}

    class FakeApi:
        def episodes(self, job_id: int) -> list[dict[str, Any]]:
            return episodes[job_id]

        def get(self, path: str) -> dict[str, Any]:
            e = by_id[int(path.rsplit("/", 1)[1])]
            stopped = e["id"] % 2 == 0  # half the base failures stopped short, half never stopped
            return {"interventions": [{}] * (3 if e["id"] >= 1000 else 0),
                    "metrics": {"success": e["success"], "stopped": stopped, "reach": 0.0}}

    submitted: list[tuple[str, ...]] = []

    def fake_submit(api: str, data_dir: Path, split: str, subset: str, agent: str, variant: list[str],
                    extra: tuple[str, ...] = ()) -> tuple[dict[str, Any], float]:
        submitted.append((agent, split, subset, *extra))
        return {"job_id": 2}, 1.5

    monkeypatch.setattr(bts, "submit", fake_submit)
    monkeypatch.setattr(bts, "service_api", lambda api, data_dir: FakeApi())
    args = argparse.Namespace(split="test", subset="standard", variant=[])
    got = bts.table3_of("http://api", Path("data"), args, 1)
    assert submitted == [("feudalnav", "test", "standard", "--failures-of", "1", "--hf-mode", "simulated")]
    assert got["base_job"] == 1 and got["feedback_job"] == 2 and got["seconds"] == 1.5
    assert got["rerun_episodes"] == len(failed) == 30 and got["recovered"] == len(fixed) == 10
    assert got["cells"]["easy"]["without"][0] == 50.0 and got["cells"]["easy"]["reruns"] == 10
    assert got["cells"]["easy"]["with"][0] > 50.0 and got["cells"]["hard"]["interventions_per_trial"] == 3.0
    kinds = got["failures"]
    assert kinds["false_stop"]["episodes"] + kinds["never_near"]["episodes"] == 30 and kinds["passed"]["episodes"] == 0
    assert kinds["false_stop"]["recovered"] + kinds["never_near"]["recovered"] == 10
    assert got["lift"]["success"][0] == pytest.approx(100 * 10 / 60) and got["lift"]["success"][1] > 0


def _result(key: str, success: float, stopped: bool, collisions: int, trajectory: list[list[float]]) -> dict[str, Any]:
    end = trajectory[-1]
    return {"episode_key": key, "trajectory": trajectory, "agent_info": {"escapes": 1, "clearance_turns": 2},
            "metrics": {"success": success, "spl": 0.8 * success, "stopped": stopped, "collisions": collisions,
                        "num_steps": len(trajectory) - 1, "reach": float(end[0] ** 2 + end[1] ** 2 <= 1.0),
                        "euclidean_to_goal": (end[0] ** 2 + end[1] ** 2) ** 0.5}}


def test_diagnostics_count_collisions_failures_and_stops() -> None:
    walk = [[3.0, 0.0, 0.0, -1, 0], [2.0, 0.0, 0.0, 1, 0], [0.5, 0.0, 0.0, 1, 1]]
    results = [_result("a", 1.0, True, 2, walk + [[0.5, 0.0, 0.0, 0, 0]]),
               _result("b", 0.0, True, 30, [[3.0, 0.0, 0.0, -1, 0], [2.5, 0.0, 0.0, 1, 1], [2.5, 0.0, 0.0, 0, 0]]),
               _result("c", 0.0, False, 4, walk)]
    d = bench_dev.diagnostics(results, {k: (0.0, 0.0) for k in "abc"})
    assert d["mean_collisions"] == pytest.approx(12.0) and d["max_collisions"] == 30
    assert d["failures"] == {"false_stop": 1, "passed": 1, "never_near": 0}
    assert d["stops"] == 2 and d["stop_precision_pct"] == pytest.approx(50.0)
    assert d["reach_pct"] == pytest.approx(200 / 3)
    assert d["mean_escapes"] == pytest.approx(1.0) and d["mean_clearance_turns"] == pytest.approx(2.0)

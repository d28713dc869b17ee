"""`feudalnav eval` on the real test houses: the oracle succeeds, random does not, outputs are complete."""

import csv
import json

import pytest

from services.cli import main


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("data")


def _eval(data_dir, agent, capsys, *extra):
    out = data_dir / "runs" / agent
    code = main(["eval", "--agent", agent, "--subset", "smoke", "--data-dir", str(data_dir), "--out", str(out), "--quiet", *extra])
    assert code == 0
    return out, capsys.readouterr().out


def test_oracle_on_smoke_succeeds_everywhere_and_writes_everything(data_dir, capsys):
    out, printed = _eval(data_dir, "oracle", capsys)
    assert "Straight" in printed and "Curved" in printed
    with open(out / "results.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 12  # smoke: 2 per curvature x difficulty cell
    assert {(r["curvature"], r["difficulty"]) for r in rows} == {
        (c, d) for c in ("straight", "curved") for d in ("easy", "medium", "hard")
    }
    assert all(float(r["success"]) == 1.0 for r in rows)
    assert all(float(r["spl"]) > 0.9 for r in rows)
    # diagnostics: every path reaches, every stop is within 1 m, the oracle exposes no goal confidence
    assert all((r["reach"], r["stop_precision"], r["false_stop_rate"], r["goal_auc"]) == ("1.0", "1.0", "0.0", "") for r in rows)
    assert all(float(r["min_euclidean_to_goal"]) <= float(r["euclidean_to_goal"]) for r in rows)
    assert "Reach" in printed and "StopPr" in printed and "all 0 steps: - (the agent gives no goal confidence)" in printed
    lines = (out / "results.jsonl").read_text().splitlines()
    assert len(lines) == 12 and all(json.loads(line)["trajectory"] for line in lines)
    assert len(list((out / "trajectories").glob("*.png"))) == 12
    summary = json.loads((out / "summary.json").read_text())
    assert {s["difficulty"] for s in summary} == {"easy", "medium", "hard", "average"}
    assert all(s["reach"] == 100.0 and s["stop_precision"] == 100.0 and s["false_stop_rate"] == 0.0 for s in summary)
    assert all(json.loads(line)["goal_trace"] is None for line in lines)
    assert "FStop" in (out / "table.txt").read_text()


def test_random_on_smoke_mostly_fails(data_dir, capsys):
    out, _ = _eval(data_dir, "random", capsys, "--no-pictures")
    with open(out / "results.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 12
    assert sum(float(r["success"]) for r in rows) <= 1  # the standard subset's figure is in bench/results
    assert not (out / "trajectories").exists()


def test_bad_selection_is_refused_with_the_flag_named(data_dir, capsys):
    code = main(["eval", "--agent", "oracle", "--subset", "smoke", "--data-dir", str(data_dir), "--max-episodes", "0"])
    assert code == 2
    assert "--max-episodes" in capsys.readouterr().err
    # the simulated partner's parameters: only with --hf-mode simulated, each checked by name before any episode runs
    code = main(["eval", "--agent", "random", "--subset", "smoke", "--data-dir", str(data_dir), "--partner", "check_every=3"])
    assert code == 2 and "need hf_mode 'simulated', got 'none' (--hf-mode)" in capsys.readouterr().err
    code = main(["eval", "--agent", "random", "--subset", "smoke", "--data-dir", str(data_dir), "--hf-mode", "simulated",
                 "--partner", "check_every=0"])
    assert code == 2 and "partner.check_every: expected an integer in [1, 100000], got 0" in capsys.readouterr().err


def test_per_cell_keeps_the_second_episode_of_every_cell(data_dir, capsys):
    out, _ = _eval(data_dir, "oracle", capsys, "--per-cell", "1:2", "--no-pictures")
    rows = [json.loads(line) for line in (out / "results.jsonl").read_text().splitlines()]
    assert len(rows) == 6 and len({(r["curvature"], r["difficulty"]) for r in rows}) == 6
    first, _ = _eval(data_dir, "oracle", capsys, "--per-cell", "0:1", "--no-pictures")
    firsts = {json.loads(x)["episode_key"] for x in (first / "results.jsonl").read_text().splitlines()}
    assert len(firsts) == 6 and not {r["episode_key"] for r in rows} & firsts
    assert main(["eval", "--agent", "oracle", "--subset", "smoke", "--data-dir", str(data_dir), "--per-cell", "2:1"]) == 2
    assert "per-cell range A:B needs 0 <= A < B" in capsys.readouterr().err

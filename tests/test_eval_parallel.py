"""`feudalnav eval --processes N` (sim_worker/evaluation/parallel.py): the episodes over N processes, results those
of one process, episode by episode, in the same order."""

from __future__ import annotations

from pathlib import Path

import pytest
from hypothesis import given, strategies as st

from sim_worker.evaluation.in_process import EvalConfig, evaluate
from sim_worker.evaluation.parallel import evaluate_parallel, shares
from tests.test_service_support import HEIGHT, WIDTH, make_data


@given(st.integers(0, 200), st.integers(1, 16))
def test_shares_cover_the_order_once_in_near_equal_runs(n: int, processes: int) -> None:
    parts = shares(n, processes)
    assert [i for r in parts for i in r] == list(range(n))
    assert len(parts) == max(1, min(processes, n))
    sizes = [len(r) for r in parts]
    assert max(sizes) - min(sizes) <= 1


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list]:
    d = tmp_path_factory.mktemp("parallel")
    return d, make_data(d, houses=2, per_cell=1)


@pytest.mark.parametrize(("agent", "options"), [("oracle", {}), ("random", {"stop_probability": 0.02})])
def test_two_processes_give_the_runs_of_one(data: tuple[Path, list], agent: str, options: dict) -> None:
    data_dir, episodes = data
    config = EvalConfig(agent=agent, options=options, houses_dir=data_dir / "houses", width=WIDTH, height=HEIGHT, seed=4)
    seen: list[int] = []
    one = evaluate(episodes, config)
    two = evaluate_parallel(episodes, config, 2, progress=lambda n, total, run: seen.append(n))
    assert [r.result_dict() for r in two] == [r.result_dict() for r in one]
    assert seen == list(range(1, len(episodes) + 1))


def test_a_failing_process_fails_the_evaluation_with_its_traceback(data: tuple[Path, list]) -> None:
    data_dir, episodes = data
    config = EvalConfig(agent="random", options={"stop_probability": 2.0}, houses_dir=data_dir / "houses")
    with pytest.raises(RuntimeError, match="an evaluation process failed:(.|\n)*stop_probability must be in"):
        evaluate_parallel(episodes, config, 2)


def test_the_command_writes_one_set_of_results_equal_to_one_process(data: tuple[Path, list], tmp_path: Path) -> None:
    import json
    import subprocess
    import sys

    data_dir, episodes = data
    outs = []
    for processes in ("1", "auto"):
        out = tmp_path / processes
        done = subprocess.run([sys.executable, "-m", "services.cli", "eval", "--agent", "oracle", "--split", "svc", "--subset", "all",
                               "--data-dir", str(data_dir), "--width", str(WIDTH), "--height", str(HEIGHT), "--no-pictures",
                               "--processes", processes, "--out", str(out)], capture_output=True, text=True, check=False)
        assert done.returncode == 0, done.stderr
        assert done.stderr.count(f"/{len(episodes)}]") == len(episodes)  # one progress line per episode, over all of them
        outs.append(out)
    for name in ("results.jsonl", "results.csv"):
        assert (outs[0] / name).read_text() == (outs[1] / name).read_text()
    assert len((outs[1] / "results.jsonl").read_text().splitlines()) == len(episodes)
    assert json.loads((outs[0] / "summary.json").read_text()) == json.loads((outs[1] / "summary.json").read_text())

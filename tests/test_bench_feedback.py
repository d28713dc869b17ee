"""bench/bench_feedback.py's figures: the reruns in place of the failures, Table 3's layout per difficulty, the
interventions per rerun by difficulty, and each rerun's outcome kept for later pairing; the partner's parameters
checked before anything runs."""

from __future__ import annotations

import sys
from typing import Any

import pytest

from tests.test_service_support import ROOT

sys.path.insert(0, str(ROOT / "bench"))
import bench_feedback  # noqa: E402


def row(key: str, difficulty: str, success: float, spl: float, clicks: int | None = None) -> dict[str, Any]:
    r: dict[str, Any] = {"episode_key": key, "curvature": "straight", "difficulty": difficulty,
                         "metrics": {"success": success, "spl": spl, "stopped": True}}
    if clicks is not None:
        r["agent_info"] = {"interventions": [{"step": 40, "node_id": 0, "kind": "away"}] * clicks,
                           "beacons_reached": 1}
    return r


def test_the_reruns_replace_the_failures_per_difficulty_with_their_interventions() -> None:
    base = [row("e1", "easy", 1.0, 0.8), row("e2", "easy", 0.0, 0.0), row("h1", "hard", 0.0, 0.0), row("h2", "hard", 0.0, 0.0)]
    reruns = [row("e2", "easy", 1.0, 0.4, clicks=2), row("h1", "hard", 0.0, 0.0, clicks=5), row("h2", "hard", 1.0, 0.2, clicks=3)]
    kinds = {"e2": "false_stop", "h1": "never_near", "h2": "passed"}
    f = bench_feedback._variant_figures(base, reruns, kinds)
    assert f["success_pct"] == 75.0 and f["spl_pct"] == pytest.approx(35.0)
    assert f["by_difficulty"] == {"easy": [100.0, pytest.approx(60.0)], "hard": [50.0, pytest.approx(10.0)]}
    assert f["interventions_per_rerun"] == pytest.approx(10 / 3)
    assert f["interventions_per_rerun_by_difficulty"] == {"easy": 2.0, "hard": 4.0}
    assert f["failures"]["false_stop"] == {"episodes": 1, "recovered": 1}
    assert f["failures"]["never_near"] == {"episodes": 1, "recovered": 0}
    assert f["reruns"] == {"e2": [1.0, 0.4, 2], "h1": [0.0, 0.0, 5], "h2": [1.0, 0.2, 3]}
    assert f["lift_points"]["success"][0] == pytest.approx(50.0) and f["beacons_reached"] == 3


def test_an_unknown_partner_parameter_is_refused_by_name(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        bench_feedback.main(["--partner", "patience=3"])
    assert "partner.patience: the simulated partner has no parameter 'patience'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        bench_feedback.main(["--partner", "not_here_confidence=2"])
    assert "partner.not_here_confidence: expected a finite number in [0, 1], got 2" in capsys.readouterr().err

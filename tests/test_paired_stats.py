"""services.paired_stats: the paired, stratified bootstrap of two evaluations' difference, and the paired parts of
bench/paper_tables.py that use it (Table 2's differences to FeudalNav, the paper's claims, Table 3's lift)."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.paired_stats import PairedDifference, pair_by_key, paired_bootstrap
from tests.test_service_support import ROOT

sys.path.insert(0, str(ROOT / "bench"))
import paper_paired as pp  # noqa: E402
import paper_tables as pt  # noqa: E402

outcomes = st.lists(st.tuples(st.sampled_from([0.0, 1.0]), st.sampled_from([0.0, 1.0])), min_size=1, max_size=40)


@settings(max_examples=60, deadline=None)
@given(st.dictionaries(st.sampled_from(["easy", "medium", "hard"]), outcomes, min_size=1))
def test_the_interval_holds_the_difference_of_the_cell_averages(strata: dict[str, list[tuple[float, float]]]) -> None:
    d = paired_bootstrap(strata, resamples=500)
    means = [np.mean([b - a for a, b in pairs]) for pairs in strata.values()]
    assert d.difference == pytest.approx(float(np.mean(means)))
    assert d.low - 1e-12 <= d.difference <= d.high + 1e-12 and -1.0 <= d.low <= d.high <= 1.0
    assert d.episodes == sum(len(p) for p in strata.values())
    assert d.better == sum(b > a for p in strata.values() for a, b in p)
    assert d.worse == sum(b < a for p in strata.values() for a, b in p)


@settings(max_examples=30, deadline=None)
@given(outcomes)
def test_swapping_the_rows_mirrors_the_interval(pairs: list[tuple[float, float]]) -> None:
    ab = paired_bootstrap({"c": pairs}, resamples=400, seed=3)
    ba = paired_bootstrap({"c": [(b, a) for a, b in pairs]}, resamples=400, seed=3)
    assert ba.difference == pytest.approx(-ab.difference)
    assert (ba.low, ba.high) == pytest.approx((-ab.high, -ab.low))
    assert (ba.better, ba.worse) == (ab.worse, ab.better)


def test_pairing_cancels_what_the_rows_share() -> None:
    # b succeeds wherever a does and in 10 more of 100 episodes: a clear +10 points, although each row alone,
    # with its 50 % success, has an interval about 20 points wide
    rng = np.random.default_rng(1)
    a = (rng.random(100) < 0.5).astype(float)
    b = a.copy()
    b[np.flatnonzero(a == 0)[:10]] = 1.0
    d = paired_bootstrap({"all": list(zip(a, b))})
    assert d.difference == pytest.approx(0.10) and d.low > 0.03 and d.high < 0.17
    assert d.verdict(+1) == "holds" and d.verdict(-1) == "reversed"
    same = paired_bootstrap({"all": [(x, x) for x in a]})
    assert (same.difference, same.low, same.high) == (0.0, 0.0, 0.0) and same.verdict(+1) == "cannot tell"


def test_a_rerun_gives_the_same_interval_and_bad_input_is_named() -> None:
    pairs = {"easy": [(0.0, 1.0), (1.0, 1.0), (1.0, 0.0), (0.0, 1.0)]}
    assert paired_bootstrap(pairs) == paired_bootstrap(pairs)
    with pytest.raises(ValueError, match="no paired episodes"):
        paired_bootstrap({"easy": []})
    with pytest.raises(ValueError, match="finite"):
        paired_bootstrap({"easy": [(0.0, float("nan"))]})
    with pytest.raises(ValueError, match="level"):
        paired_bootstrap(pairs, level=95)
    with pytest.raises(ValueError, match="resamples"):
        paired_bootstrap(pairs, resamples=10)
    with pytest.raises(ValueError, match="expected_sign"):
        PairedDifference(0.1, 0.0, 0.2, 4, 2, 1).verdict(2)
    assert PairedDifference(0.1, -0.1, 0.2, 4, 2, 1).verdict(0) == "holds"
    assert PairedDifference(0.1, 0.05, 0.2, 4, 2, 1).verdict(0) == "differs"


def test_pair_by_key_joins_on_the_episode_and_refuses_a_cell_mismatch() -> None:
    a = {"e1": ("easy", 1.0), "e2": ("hard", 0.0), "only_a": ("easy", 1.0)}
    b = {"e1": ("easy", 0.0), "e2": ("hard", 1.0), "only_b": ("hard", 1.0)}
    assert pair_by_key(a, b) == {"easy": [(1.0, 0.0)], "hard": [(0.0, 1.0)]}
    with pytest.raises(ValueError, match="'e1' is in stratum 'easy' in one evaluation and 'hard'"):
        pair_by_key(a, {"e1": ("hard", 1.0)})


# ---- bench/paper_tables.py's paired parts ------------------------------------------------------------------------
def episodes(success: dict[str, float]) -> list[dict[str, Any]]:
    """Finished episodes as the api lists them: keys e<i>, both curvatures, the three difficulties."""
    return [{"episode_key": k, "curvature": ("straight", "curved")[i % 2], "difficulty": ("easy", "medium", "hard")[i % 3],
             "success": s, "spl": 0.5 * s, "state": "done"} for i, (k, s) in enumerate(success.items())]


def test_table2_differences_and_claims_in_the_markdown(tmp_path: Path) -> None:
    keys = [f"e{i}" for i in range(60)]
    base = {k: float((i // 2) % 2) for i, k in enumerate(keys)}  # FeudalNav: half of each cell
    better = {k: 1.0 for k in keys}  # succeeds everywhere: every claim with it as treatment holds
    rows = {"t2_mpm_rgbd_cl": base, "t2_mpm_rgbd_det": base, "t2_nompm_rgbd_det": {k: 0.0 for k in keys},
            "t2_matcher_orb": better, "t2_nompm_rgb_det": base}
    ledger = pt.Ledger(tmp_path / "paper_tables.json", {"split": "test", "subset": "standard", "episodes": 600,
                                                         "cut": {"name": "standard_cut10", "per_cell": 10, "episodes": 60}})
    for rid, success in rows.items():
        ledger.rows[rid] = {"name": rid, "table": 2, "job_id": 1, "state": "done", "run": 0,
                            "per_episode": pp.per_episode(episodes(success)), "table_cells": []}
    md = pt.markdown(ledger, list(pt.ROWS))
    assert "### Each row against FeudalNav, on the same episodes" in md
    row = next(line for line in md.splitlines() if line.startswith("| straight | matcher_orb | 30 |"))
    assert "+50.0 [" in row and "| 15 / 0 |" in row  # FeudalNav succeeds in half of them
    assert "| straight | mpm_rgbd_det | 30 | +0.0 [+0.0, +0.0] |" in md  # identical outcomes: an empty interval
    mpm = next(line for line in md.splitlines() if line.startswith("| the memory proxy map helps (Det worker, RGBD WayNet) | curved"))
    assert "| +12.9 |" in mpm and mpm.endswith("| holds | holds | no |")  # the paper's 28.30 -> 41.20; here +50
    learned = next(line for line in md.splitlines() if line.startswith("| goal detection") and "| straight |" in line)
    assert learned.endswith("| reversed | reversed | - |")  # here ORB succeeds everywhere: the claim turns round
    assert "| 3 frames help WayNet with the Det rule (MPM) | straight | +3.5 | not both rows run |" in md
    same = next(line for line in md.splitlines() if line.startswith("| the classifier worker beats the Det rule (MPM, RGBD) | straight"))
    assert same.endswith("| +0.0 [+0.0, +0.0] | +0.0 [+0.0, +0.0] | cannot tell | cannot tell | no |")
    rgb = next(line for line in md.splitlines() if line.startswith("| RGBD WayNet input beats RGB (no MPM, Det) | curved"))
    assert "| -0.2 |" in rgb and rgb.endswith("| differs | differs | no |")  # the paper: no difference; here RGB +50
    both = next(line for line in md.splitlines() if line.startswith("| the memory proxy map helps (Det worker, RGBD WayNet) | both"))
    assert "| +16.6 |" in both and "+50.0 [" in both and both.endswith("| holds | holds | no |")  # (20.4 + 12.9) / 2
    json.dumps(ledger.rows)  # what the ledger keeps is JSON


def test_table3_lift_is_paired_over_the_base_episodes() -> None:
    keys = [f"e{i}" for i in range(30)]
    base = pp.per_episode(episodes({k: float(i % 3 == 0) for i, k in enumerate(keys)}))
    failures = [k for k, v in base.items() if v[2] == 0.0]
    reruns = {k: [*base[k][:2], 1.0, 0.5] for k in failures[:5]}  # the partner recovers 5 of the 20 failures
    got = pp.lift(base, reruns)
    assert got["success"][0] == pytest.approx(100 * 5 / 30, abs=0.01)  # equal-sized difficulty cells of 10
    assert 0.0 <= got["success"][1] <= got["success"][0] <= got["success"][2]
    assert pp.lift(base, {}) == {"success": [0.0, 0.0, 0.0], "spl": [0.0, 0.0, 0.0]}

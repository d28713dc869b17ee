import math
from dataclasses import asdict

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.metrics import (
    DIFFICULTIES,
    cells_from_json,
    episode_diagnostics,
    episode_metrics,
    format_table,
    goal_trace,
    pooled_goal_auc,
    roc_auc,
    summarize,
    validate_goal_trace,
)


def _m(**kw):
    base = dict(
        length_shortest=4.0, path_length=5.0, euclidean_to_goal=0.5, geodesic_to_goal=0.6,
        geodesic_start_to_goal=4.0, num_steps=30, collisions=1, stopped=True,
    )
    base.update(kw)
    return episode_metrics(**base)


def test_success_and_spl_follow_nrns():
    m = _m()
    assert m.success == 1.0
    assert m.spl == pytest.approx(4.0 / 5.0)
    assert _m(euclidean_to_goal=1.01).success == 0.0
    assert _m(euclidean_to_goal=1.0).success == 1.0
    # reaching the step cap is a failure even when close to the goal
    assert _m(num_steps=500).success == 0.0
    assert _m(num_steps=499).success == 1.0


def test_spl_caps_at_one_when_path_shorter_than_shortest():
    assert _m(path_length=3.0).spl == 1.0


def test_soft_spl_habitat_definition():
    m = _m(euclidean_to_goal=2.0, geodesic_to_goal=2.0)
    assert m.success == 0.0
    assert m.soft_spl == pytest.approx((1 - 2.0 / 4.0) * 4.0 / 5.0)


def test_bad_inputs_name_the_field():
    with pytest.raises(ValueError, match="path_length"):
        _m(path_length=-1.0)
    with pytest.raises(ValueError, match="length_shortest"):
        _m(length_shortest=math.nan)


def test_summarize_average_is_mean_of_difficulty_cells():
    rows = []
    for diff, succ, n in (("easy", 1.0, 4), ("medium", 0.0, 1), ("hard", 1.0, 1)):
        for _ in range(n):
            rows.append(dict(curvature="straight", difficulty=diff, success=succ, spl=succ * 0.5,
                             soft_spl=0.1, distance_to_goal=1.0, num_steps=10, collisions=0))
    table = {(c.curvature, c.difficulty): c for c in summarize(rows)}
    assert table[("straight", "easy")].success == 100.0
    assert table[("straight", "average")].success == pytest.approx(200.0 / 3)
    assert table[("straight", "average")].episodes == 6
    assert ("curved", "average") not in table
    text = format_table(summarize(rows))
    assert "Straight" in text and "66.7" in text


def test_summarize_rejects_unknown_cells():
    with pytest.raises(ValueError, match="curvature"):
        summarize([dict(curvature="wiggly", difficulty="easy", success=1, spl=1, soft_spl=1,
                        distance_to_goal=0, num_steps=1, collisions=0)])


@given(
    l=st.floats(0.5, 20), p=st.floats(0, 100), d=st.floats(0, 20), steps=st.integers(0, 600),
)
def test_metric_ranges(l, p, d, steps):
    m = _m(length_shortest=l, path_length=p, euclidean_to_goal=d, geodesic_to_goal=d,
           geodesic_start_to_goal=l, num_steps=steps)
    assert 0.0 <= m.spl <= m.success <= 1.0
    assert 0.0 <= m.soft_spl <= 1.0


# ------------------------------------------------------------------------------------------ navigation diagnostics
def test_reach_and_closest_approach():
    # overshoot: the path passed 0.3 m from the goal but ended 2 m away: no success, a reach
    m = _m(euclidean_to_goal=2.0, geodesic_to_goal=2.0, min_euclidean_to_goal=0.3, stopped=False)
    assert (m.success, m.reach, m.min_euclidean_to_goal) == (0.0, 1.0, 0.3)
    assert _m(euclidean_to_goal=2.0, geodesic_to_goal=2.0, min_euclidean_to_goal=1.2).reach == 0.0
    assert _m(euclidean_to_goal=2.0, geodesic_to_goal=2.0, min_euclidean_to_goal=1.0).reach == 1.0  # 1.0 m is in
    # reach ignores the step cap; without a closest approach the final distance is it
    assert _m(num_steps=500).reach == 1.0 and _m(num_steps=500).success == 0.0
    assert _m(euclidean_to_goal=0.7).min_euclidean_to_goal == 0.7
    with pytest.raises(ValueError, match="min_euclidean_to_goal"):
        _m(euclidean_to_goal=0.5, min_euclidean_to_goal=0.8)
    with pytest.raises(ValueError, match="min_euclidean_to_goal"):
        _m(min_euclidean_to_goal=-0.1)


def test_roc_auc_known_values_and_single_class():
    assert roc_auc([0.1, 0.2, 0.8, 0.9], [0, 0, 1, 1]) == 1.0
    assert roc_auc([0.1, 0.2, 0.8, 0.9], [1, 1, 0, 0]) == 0.0
    assert roc_auc([0.5, 0.5, 0.5], [0, 1, 1]) == 0.5  # ties count one half
    assert roc_auc([0.3, 0.5, 0.5, 0.7], [0, 0, 1, 1]) == pytest.approx(0.875)
    assert math.isnan(roc_auc([0.1, 0.9], [1, 1]))
    assert math.isnan(roc_auc([0.1, 0.9], [0, 0]))
    assert math.isnan(roc_auc([], []))
    with pytest.raises(ValueError, match="labels"):
        roc_auc([0.1, 0.2], [1])
    with pytest.raises(ValueError, match="finite"):
        roc_auc([0.1, math.nan], [0, 1])


@pytest.mark.parametrize("seed", range(6))
def test_roc_auc_equals_sklearn_on_random_data_with_ties(seed):
    from sklearn.metrics import roc_auc_score

    rng = np.random.default_rng(seed)
    n = int(rng.integers(20, 400))
    labels = rng.random(n) < rng.uniform(0.1, 0.9)
    labels[:2] = [True, False]
    scores = np.round(rng.random(n) + 0.3 * labels, int(rng.integers(1, 3)))  # few decimals: many ties
    assert roc_auc(scores, labels) == pytest.approx(roc_auc_score(labels, scores), abs=1e-12)


@settings(max_examples=80, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 6), st.booleans()), min_size=0, max_size=60))
def test_roc_auc_property(pairs):
    from sklearn.metrics import roc_auc_score

    scores = np.array([p[0] / 6 for p in pairs], dtype=float)
    labels = np.array([p[1] for p in pairs], dtype=bool)
    auc = roc_auc(scores, labels)
    if labels.all() or not labels.any():
        assert math.isnan(auc)
        return
    assert 0.0 <= auc <= 1.0
    assert auc == pytest.approx(roc_auc_score(labels, scores), abs=1e-12)
    assert roc_auc(-scores, labels) == pytest.approx(1.0 - auc, abs=1e-12)  # reversing the ranking
    assert roc_auc(3 * scores + 1, labels) == pytest.approx(auc, abs=1e-12)  # rank based: monotone maps keep it


def test_goal_trace_rounds_flags_and_validates():
    trace = goal_trace([0.12345, None, 0.9876], [0.5, 1.0, 1.01])
    assert trace == {"confidence": [0.123, None, 0.988], "within": [1, 1, 0]}
    assert goal_trace([None, None], [0.5, 2.0]) is None  # no confidence at all: nothing stored
    assert goal_trace([math.nan], [0.5]) is None
    assert validate_goal_trace(trace) == trace and validate_goal_trace(None) is None
    for bad, text in (
        ({"confidence": [0.1]}, "exactly"),
        ({"confidence": [0.1, 0.2], "within": [1]}, "2 confidences but 1"),
        ({"confidence": ["x"], "within": [1]}, r"confidence\[0\]"),
        ({"confidence": [math.inf], "within": [1]}, r"confidence\[0\]"),
        ({"confidence": [0.1], "within": [2]}, r"within\[0\]"),
        ([1, 2], "object"),
    ):
        with pytest.raises(ValueError, match=text):
            validate_goal_trace(bad)


def _row(difficulty="easy", curvature="straight", *, stopped, final, closest=None, trace=None, success=None):
    closest = final if closest is None else closest
    return dict(curvature=curvature, difficulty=difficulty, success=float(final <= 1.0 and stopped) if success is None else success,
                spl=0.0, soft_spl=0.0, distance_to_goal=final, num_steps=10, collisions=0, stopped=stopped,
                euclidean_to_goal=final, reach=float(closest <= 1.0), min_euclidean_to_goal=closest, goal_trace=trace)


def test_stop_precision_and_false_stops_with_mixtures():
    rows = [
        _row("easy", stopped=True, final=0.4),  # a good stop
        _row("easy", stopped=True, final=2.5, closest=0.6),  # reached, then a false stop farther on
        _row("easy", stopped=True, final=3.0),  # a false stop, never near
        _row("easy", stopped=False, final=0.9),  # ran out of steps near the goal: no stop
        _row("medium", stopped=False, final=4.0, closest=1.5),  # never stopped, never near
        _row("medium", stopped=False, final=5.0),
        _row("hard", stopped=True, final=1.0),  # exactly 1 m: within
    ]
    table = {(c.curvature, c.difficulty): c for c in summarize(rows)}
    easy, medium, hard, avg = (table[("straight", d)] for d in ("easy", "medium", "hard", "average"))
    assert easy.stops == 3 and easy.stop_precision == pytest.approx(100 / 3) and easy.false_stop_rate == 50.0
    assert easy.reach == 75.0 and easy.min_euclidean_to_goal == pytest.approx((0.4 + 0.6 + 3.0 + 0.9) / 4)
    assert medium.stops == 0 and math.isnan(medium.stop_precision) and medium.false_stop_rate == 0.0 and medium.reach == 0.0
    assert hard.stop_precision == 100.0 and hard.false_stop_rate == 0.0
    # the average row: mean of the cells where a figure is defined (medium has no stop precision)
    assert avg.stop_precision == pytest.approx((100 / 3 + 100) / 2)
    assert avg.false_stop_rate == pytest.approx(50 / 3) and avg.reach == pytest.approx(175 / 3)
    assert avg.stops == 4 and math.isnan(avg.goal_auc) and avg.goal_steps == 0  # no confidences: no AUC
    text = format_table(summarize(rows))
    assert "Reach" in text and "StopPr" in text and "FStop" in text and "AUC" in text
    lines = text.splitlines()
    diag = lines[lines.index(next(line for line in lines if "Reach" in line)) + 3 :]
    assert diag[0].startswith("Straight") and "33.3" in diag[0] and "-" in diag[0]  # medium's stop precision: undefined
    assert "50.0" in diag[1] and diag[1].rstrip().endswith("-")  # false stops; AUC undefined


def test_goal_auc_pools_the_steps_of_a_cell_and_of_a_curvature():
    a = {"confidence": [0.9, 0.1, 0.8], "within": [1, 0, 0]}
    b = {"confidence": [0.2, None, 0.7], "within": [0, 1, 1]}  # a None confidence is left out
    c = {"confidence": [0.5, 0.5], "within": [1, 0]}
    rows = [_row("easy", stopped=False, final=3.0, trace=a), _row("easy", stopped=False, final=3.0, trace=b),
            _row("easy", stopped=False, final=3.0), _row("hard", stopped=False, final=3.0, trace=c)]
    table = {(x.curvature, x.difficulty): x for x in summarize(rows)}
    easy = table[("straight", "easy")]
    assert easy.goal_steps == 5 and easy.goal_auc == roc_auc([0.9, 0.1, 0.8, 0.2, 0.7], [1, 0, 0, 0, 1])
    assert easy.goal_auc != pytest.approx((roc_auc([0.9, 0.1, 0.8], [1, 0, 0]) + roc_auc([0.2, 0.7], [0, 1])) / 2)  # pooled, not averaged
    assert table[("straight", "hard")].goal_auc == 0.5
    avg = table[("straight", "average")]
    assert avg.goal_steps == 7 and avg.goal_auc == roc_auc([0.9, 0.1, 0.8, 0.2, 0.7, 0.5, 0.5], [1, 0, 0, 0, 1, 1, 0])
    assert pooled_goal_auc(rows) == (avg.goal_auc, 7)
    one_class = [_row("easy", stopped=False, final=3.0, trace={"confidence": [0.3, 0.4], "within": [0, 0]})]
    assert math.isnan(summarize(one_class)[0].goal_auc)
    assert "0.500" in format_table(summarize(rows), goal_auc=avg.goal_auc)
    assert "all 2 steps: - (one class only)" in format_table(summarize(one_class), goal_auc=pooled_goal_auc(one_class)[0])


def test_rows_without_diagnostics_stay_readable():
    """Rows stored before the diagnostics (no reach, no trace, stopped unknown) give NaN figures, not errors."""
    old = [dict(curvature="curved", difficulty="hard", success=1.0, spl=0.5, soft_spl=0.5, distance_to_goal=0.2,
                num_steps=10, collisions=0, reach=None, min_euclidean_to_goal=None, goal_trace=None)]
    cell = summarize(old)[0]
    assert cell.success == 100.0 and math.isnan(cell.reach) and math.isnan(cell.stop_precision) and math.isnan(cell.false_stop_rate)
    assert "Curved" in format_table(summarize(old))
    assert episode_diagnostics(old[0]) == {"reach": None, "min_euclidean_to_goal": None, "stop_precision": None,
                                           "false_stop_rate": None, "goal_auc": None, "goal_steps": 0}


def test_cells_from_json_round_trip():
    rows = [_row("easy", stopped=True, final=0.5, trace={"confidence": [0.9, 0.1], "within": [1, 0]}),
            _row("hard", curvature="curved", stopped=False, final=3.0)]
    summary = summarize(rows)
    as_json = [{k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in asdict(c).items()} for c in summary]
    back = cells_from_json(as_json)
    assert format_table(back) == format_table(summary)
    legacy = cells_from_json([{"curvature": "curved", "difficulty": "hard", "episodes": 1, "success": 100.0, "spl": None,
                               "soft_spl": 1.0, "distance_to_goal": 0.1, "num_steps": 3, "collisions": 0}])
    assert math.isnan(legacy[0].spl) and math.isnan(legacy[0].reach) and legacy[0].stops == 0


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.booleans(), st.floats(0.0, 6.0), st.floats(0.0, 1.0), st.sampled_from(DIFFICULTIES)), min_size=1, max_size=30))
def test_stop_figures_add_up(episodes):
    """Whatever the mixture: within-stops + false stops = stops, reach >= success, all figures in range."""
    rows = [_row(d, stopped=s, final=f, closest=f * c) for s, f, c, d in episodes]
    for cell in summarize(rows):
        if cell.difficulty == "average":
            continue
        members = [r for r in rows if r["difficulty"] == cell.difficulty]
        n, stops = len(members), sum(r["stopped"] for r in members)
        assert cell.stops == stops
        false_stops = cell.false_stop_rate * n / 100
        within = 0.0 if stops == 0 else cell.stop_precision * stops / 100
        assert within + false_stops == pytest.approx(stops)
        assert math.isnan(cell.stop_precision) == (stops == 0)
        assert 0.0 <= cell.false_stop_rate <= 100.0 and 0.0 <= cell.reach <= 100.0
        assert cell.reach >= cell.success - 1e-9

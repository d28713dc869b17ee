import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from services.metrics import episode_metrics, format_table, summarize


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

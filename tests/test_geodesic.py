"""Geodesic distances (scikit-fmm) and shortest paths on the navigable grid."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sim_worker.world.geodesic import distance_field, geodesic_at, geodesic_distance, path_length, sample_field, shortest_path
from sim_worker.world.navgrid import NavGrid
from tests.house_fixtures import apartment, closed_pocket_room, empty_room, wall_room


def test_empty_room_geodesic_equals_straight_line_within_2_percent() -> None:
    grid = NavGrid.from_house(empty_room(8.0, 6.0))
    rng = np.random.default_rng(0)
    checked = 0
    for _ in range(40):
        a, b = grid.sample_free(rng), grid.sample_free(rng)
        e = math.dist(a, b)
        if e < 0.5:
            continue
        d = geodesic_distance(grid, a, b)
        assert abs(d - e) <= 0.02 * e, (a, b, d, e)
        checked += 1
    assert checked >= 30


def test_field_is_zero_at_source_and_symmetric() -> None:
    grid = NavGrid.from_house(apartment())
    a, b = (1.0, 1.0), (10.5, 6.0)
    field = distance_field(grid, a)
    assert sample_field(grid, field, a) == pytest.approx(0.0, abs=grid.cell)
    assert geodesic_distance(grid, a, b) == pytest.approx(geodesic_distance(grid, b, a), rel=0.01)


def test_around_a_wall_is_longer_than_straight_line() -> None:
    grid = NavGrid.from_house(wall_room())
    a, b = (2.0, 1.0), (6.0, 1.0)
    d = geodesic_distance(grid, a, b)
    # round the free end of the wall at (4, 4.5): at least a -> wall end -> b
    lower = math.dist(a, (4.0, 4.5 + 0.15)) + math.dist((4.0, 4.5 + 0.15), b)
    assert d >= 0.98 * lower
    assert d <= 1.05 * lower
    assert d > 1.8 * math.dist(a, b)


def test_unreachable_is_inf_and_blocked_source_raises() -> None:
    grid = NavGrid.from_house(closed_pocket_room())
    assert geodesic_distance(grid, (1.0, 1.0), (3.75, 3.75)) == math.inf
    field = distance_field(grid, (1.0, 1.0))
    assert np.isinf(field[~grid.free]).all()
    assert np.isfinite(field[grid.free]).all()  # one connected region
    with pytest.raises(ValueError, match="not on free space"):
        distance_field(grid, (3.75, 3.75))


def test_max_distance_narrow_band_gives_the_same_values() -> None:
    grid = NavGrid.from_house(apartment())
    full = distance_field(grid, (1.0, 1.0))
    band = distance_field(grid, (1.0, 1.0), max_distance=4.0)
    near = np.isfinite(band)
    assert near.sum() > 1000
    np.testing.assert_array_equal(band[near], full[near])
    assert (full[grid.free & ~near] >= 3.99).all()


def test_shortest_path_is_free_and_as_long_as_the_geodesic() -> None:
    grid = NavGrid.from_house(apartment())
    a, b = (1.0, 1.0), (11.0, 6.0)
    path = shortest_path(grid, a, b)
    assert path.shape[1] == 2 and len(path) >= 3
    assert tuple(path[0]) == a and tuple(path[-1]) == b
    for p, q in zip(path[:-1], path[1:]):
        assert grid.segment_is_free(tuple(p), tuple(q))
    d = geodesic_distance(grid, a, b)
    assert d <= path_length(path) <= 1.03 * d


def test_shortest_path_unreachable_raises() -> None:
    grid = NavGrid.from_house(closed_pocket_room())
    with pytest.raises(ValueError):
        shortest_path(grid, (1.0, 1.0), (3.75, 3.75))


_APT = NavGrid.from_house(apartment())
_SOURCES = [(1.0, 1.0), (5.13, 2.27), (10.52, 6.04)]
_FIELDS = [distance_field(_APT, src) for src in _SOURCES]


@settings(max_examples=200, deadline=None)
@given(source=st.integers(0, len(_SOURCES) - 1), seed=st.integers(0, 2**32 - 1))
def test_geodesic_at_a_point_is_never_below_the_straight_line(source: int, seed: int) -> None:
    src, field = _SOURCES[source], _FIELDS[source]
    xy = _APT.sample_free(np.random.default_rng(seed))  # any sub-cell point, not a cell centre
    d = geodesic_at(_APT, field, src, xy)
    e = math.dist(src, xy)
    if not math.isfinite(sample_field(_APT, field, xy)):
        assert d == math.inf
        return
    assert d >= e
    assert d <= max(e, sample_field(_APT, field, xy))  # the bound only ever lifts FMM's value
    if _APT.segment_is_free(src, xy):
        assert d <= e + 0.02  # in sight: the straight line, to grid accuracy
    assert geodesic_distance(_APT, src, xy) == d

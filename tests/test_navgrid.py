"""The navigable grid: floor, inflation by the body radius, connectivity, coordinates, sampling."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim_worker.world.navgrid import NavGrid
from tests.house_fixtures import apartment, closed_pocket_room, empty_room, l_shaped_house, room_with_box


def test_empty_room_free_area_is_floor_minus_wall_and_body() -> None:
    grid = NavGrid.from_house(empty_room(8.0, 6.0), cell=0.05, radius=0.1)
    # walls are 0.1 m thick on the room edges: free space starts 0.05 + 0.1 m from each edge
    assert grid.free_area_m2 == pytest.approx((8.0 - 0.3) * (6.0 - 0.3), rel=0.01)
    assert grid.is_free(4.0, 3.0)
    assert grid.is_free(0.17, 3.0)
    assert not grid.is_free(0.12, 3.0)
    assert not grid.is_free(-1.0, 3.0)  # outside the grid
    assert not grid.is_free(100.0, 100.0)


def test_radius_inflates_obstacles() -> None:
    thin = NavGrid.from_house(room_with_box(), radius=0.0)
    fat = NavGrid.from_house(room_with_box(), radius=0.3)
    assert fat.free_area_m2 < thin.free_area_m2
    # a point 0.2 m off the box's long side: free for a point agent, blocked for a 0.3 m body
    c, s = math.cos(math.radians(30)), math.sin(math.radians(30))
    nx, ny = -s, c  # the box's local +y axis, its 1.0 m side is along it
    x, y = 3.0 + nx * (0.5 + 0.2), 3.0 + ny * (0.5 + 0.2)
    assert thin.is_free(x, y)
    assert not fat.is_free(x, y)
    assert not thin.is_free(3.0, 3.0)  # inside the box


def test_door_connects_rooms_and_closed_pocket_is_dropped() -> None:
    grid = NavGrid.from_house(l_shaped_house())
    assert grid.is_free(1.0, 1.5) and grid.is_free(4.5, 6.0)
    assert grid.is_free(4.5, 3.0)  # in the doorway
    assert not grid.is_free(2.0, 3.0)  # in the wall beside it
    pocket = NavGrid.from_house(closed_pocket_room())
    assert not pocket.is_free(3.75, 3.75)  # free floor, but enclosed: not the largest component
    assert pocket.is_free(1.0, 1.0)


def test_coordinates_round_trip() -> None:
    grid = NavGrid.from_house(apartment())
    for x, y in [(1.0, 1.0), (10.3, 5.7), (0.01, 0.02)]:
        i, j = grid.world_to_cell(x, y)
        cx, cy = grid.cell_to_world(i, j)
        assert abs(cx - x) <= grid.cell / 2 + 1e-9 and abs(cy - y) <= grid.cell / 2 + 1e-9
        assert grid.world_to_cell(cx, cy) == (i, j)
    pts = np.array([[1.0, 1.0], [50.0, 50.0], [6.0, 4.5]])
    assert grid.are_free(pts).tolist() == [grid.is_free(*p) for p in pts]


def test_sample_free_is_free_deterministic_and_spread() -> None:
    grid = NavGrid.from_house(apartment())
    a = [grid.sample_free(np.random.default_rng(3)) for _ in range(3)]
    assert a[0] == a[1] == a[2]
    rng = np.random.default_rng(0)
    pts = np.array([grid.sample_free(rng) for _ in range(2000)])
    assert grid.are_free(pts).all()
    # uniform over the free area: the corridor (y < 2) holds about its share of the free area
    corridor = float((grid.free[: grid.world_to_cell(0.0, 2.0)[0]]).sum()) / float(grid.free.sum())
    assert abs(float((pts[:, 1] < 2.0).mean()) - corridor) < 0.04


def test_bad_parameters_are_rejected() -> None:
    with pytest.raises(ValueError, match="cell"):
        NavGrid.from_house(empty_room(), cell=0.0)
    with pytest.raises(ValueError, match="radius"):
        NavGrid.from_house(empty_room(), radius=-0.1)

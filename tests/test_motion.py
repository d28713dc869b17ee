"""Actions on the grid: turns, forward moves that slide along obstacles, collisions, the follower."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.nav_types import FORWARD_STEP_M, Action, Pose
from sim_worker.world.follower import ShortestPathFollower, follow
from sim_worker.world.geodesic import geodesic_distance
from sim_worker.house.generator import generate_house
from sim_worker.world.motion import apply_action
from sim_worker.world.navgrid import NavGrid
from tests.house_fixtures import apartment, empty_room, l_shaped_house, room_with_box, wall_room

_GRIDS = {
    "empty": NavGrid.from_house(empty_room()),
    "box": NavGrid.from_house(room_with_box()),
    "apartment": NavGrid.from_house(apartment()),
    "lshape": NavGrid.from_house(l_shaped_house()),
    # a procedurally furnished house: clutter, door frames, rotated furniture
    "generated": NavGrid.from_house(generate_house("motion_test", 4242, "custom")),
}


def test_turns_change_yaw_only() -> None:
    grid = _GRIDS["empty"]
    p = Pose(4.0, 3.0, 0.0)
    left = apply_action(grid, p, Action.TURN_LEFT)
    right = apply_action(grid, p, Action.TURN_RIGHT)
    assert (left.pose.x, left.pose.y) == (4.0, 3.0) and left.pose.yaw == pytest.approx(math.radians(15))
    assert right.pose.yaw == pytest.approx(-math.radians(15))
    assert not left.collided and left.moved == 0.0
    assert apply_action(grid, p, Action.STOP).pose == p
    # 24 left turns come back to the start heading
    q = p
    for _ in range(24):
        q = apply_action(grid, q, "turn_left").pose
    assert math.cos(q.yaw) == pytest.approx(1.0) and math.sin(q.yaw) == pytest.approx(0.0, abs=1e-9)


def test_forward_in_open_space_moves_a_full_step() -> None:
    out = apply_action(_GRIDS["empty"], Pose(4.0, 3.0, math.radians(30)), Action.MOVE_FORWARD)
    assert not out.collided
    assert out.moved == pytest.approx(FORWARD_STEP_M)
    assert out.pose.x == pytest.approx(4.0 + FORWARD_STEP_M * math.cos(math.radians(30)))
    assert out.pose.y == pytest.approx(3.0 + FORWARD_STEP_M * math.sin(math.radians(30)))


def test_forward_into_wall_head_on_stops_short_and_counts_a_collision() -> None:
    grid = _GRIDS["empty"]  # free x < 8 - 0.15
    out = apply_action(grid, Pose(7.7, 3.0, 0.0), Action.MOVE_FORWARD)
    assert out.collided
    assert 0.0 <= out.moved < FORWARD_STEP_M
    assert out.pose.y == pytest.approx(3.0)
    assert grid.is_free(out.pose.x, out.pose.y)
    again = apply_action(grid, out.pose, Action.MOVE_FORWARD)
    assert again.collided and again.moved == pytest.approx(0.0, abs=grid.cell)


def test_forward_at_an_angle_slides_along_the_wall() -> None:
    grid = _GRIDS["empty"]
    yaw = math.radians(45)
    out = apply_action(grid, Pose(7.75, 3.0, yaw), Action.MOVE_FORWARD)
    assert out.collided
    assert grid.is_free(out.pose.x, out.pose.y)
    # blocked in x, it keeps moving along the wall in y by most of the step's y component
    assert out.pose.y - 3.0 > 0.8 * FORWARD_STEP_M * math.sin(yaw)
    assert out.pose.x <= 7.85
    assert out.pose.yaw == yaw  # sliding never turns the agent


def test_forward_into_a_corner_stops() -> None:
    grid = _GRIDS["empty"]
    p = Pose(7.8, 5.8, math.radians(45))
    out = apply_action(grid, p, Action.MOVE_FORWARD)
    assert out.collided and out.moved < 0.1
    assert grid.is_free(out.pose.x, out.pose.y)


def test_forward_from_a_blocked_pose_raises() -> None:
    with pytest.raises(ValueError, match="not on free space"):
        apply_action(_GRIDS["empty"], Pose(-1.0, 0.0, 0.0), Action.MOVE_FORWARD)


@settings(max_examples=60, deadline=None)
@given(
    house=st.sampled_from(sorted(_GRIDS)),
    seed=st.integers(0, 2**32 - 1),
    actions=st.lists(st.sampled_from([Action.MOVE_FORWARD, Action.TURN_LEFT, Action.TURN_RIGHT]), max_size=120),
)
def test_random_actions_never_leave_free_space(house: str, seed: int, actions: list[Action]) -> None:
    grid = _GRIDS[house]
    rng = np.random.default_rng(seed)
    x, y = grid.sample_free(rng)
    pose = Pose(x, y, float(rng.uniform(-math.pi, math.pi)))
    for a in actions:
        out = apply_action(grid, pose, a)
        assert grid.is_free(out.pose.x, out.pose.y), (pose, a, out)
        assert out.moved <= FORWARD_STEP_M + 1e-9
        assert out.moved == pytest.approx(math.hypot(out.pose.x - pose.x, out.pose.y - pose.y))
        if a != Action.MOVE_FORWARD:
            assert not out.collided
        pose = out.pose


@pytest.mark.parametrize("house", ["apartment", "box", "lshape", "generated"])
def test_follower_reaches_random_goals(house: str) -> None:
    grid = _GRIDS[house]
    rng = np.random.default_rng(5)
    for _ in range(15):
        a, b = grid.sample_free(rng), grid.sample_free(rng)
        start = Pose(a[0], a[1], float(rng.uniform(-math.pi, math.pi)))
        run = follow(grid, start, b)
        assert run.reached, (a, b)
        assert run.actions[-1] == Action.STOP
        assert len(run.poses) == len(run.actions) + 1
        assert run.final_pose.distance_to(b) <= FORWARD_STEP_M
        d = geodesic_distance(grid, a, b)
        # no detours: the geodesic (it stops up to one step short) plus a little for slides along clutter
        assert run.path_length <= 1.05 * d + 0.3
        assert all(grid.is_free(p.x, p.y) for p in run.poses)


def test_follower_goes_round_the_wall_and_turns_within_half_a_step() -> None:
    grid = NavGrid.from_house(wall_room())
    run = follow(grid, Pose(2.0, 1.0, math.pi), (6.0, 1.0))
    assert run.reached
    assert max(p.y for p in run.poses) > 4.5  # it went round the free end
    follower = ShortestPathFollower(grid, (6.0, 1.0))
    assert follower.next_action(Pose(6.0, 1.1, 0.0)) == Action.STOP
    # facing away from the next waypoint it turns; facing it (within 7.5 deg) it goes forward
    assert follower.next_action(Pose(2.0, 1.0, -math.pi / 2)) in (Action.TURN_LEFT, Action.TURN_RIGHT)


def test_follower_gives_up_at_max_steps() -> None:
    run = follow(_GRIDS["apartment"], Pose(1.0, 1.0, 0.0), (11.0, 6.0), max_steps=5)
    assert not run.reached and run.num_steps == 5

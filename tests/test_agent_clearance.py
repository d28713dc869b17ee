"""The clearance check (agent_worker.feudalnav.clearance) on depth images of known geometry."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agent_worker.feudalnav.clearance import BUMP_CHANGE_M, Clearance, corridor_obstacles
from services.nav_types import CAMERA_HEIGHT_M, FORWARD_STEP_M, HFOV_DEG, Action

W, H = 120, 90
F = (W / 2) / math.tan(math.radians(HFOV_DEG) / 2)
U = (np.arange(W) + 0.5 - W / 2) / F  # lateral metres per metre of depth, per column
V = (np.arange(H) + 0.5 - H / 2) / F  # downward metres per metre of depth, per row


def floor_only() -> np.ndarray:
    """Planar depth of an empty floor (rays at or above the horizon see nothing: the clip distance)."""
    z = np.where(V > 0, CAMERA_HEIGHT_M / np.maximum(V, 1e-9), 10.0)
    return np.repeat(np.minimum(z, 10.0)[:, None], W, axis=1).astype(np.float32)


def with_box(depth: np.ndarray, z: float, x_from: float, x_to: float, height: float = 2.0) -> np.ndarray:
    """A box face at planar depth z across lateral [x_from, x_to] m, from the floor up to `height`."""
    out = depth.copy()
    cols = (U * z >= x_from) & (U * z <= x_to)
    rows = CAMERA_HEIGHT_M - V * z <= height
    face = rows[:, None] & cols[None, :] & (out > z)
    out[face] = z
    return out


def test_empty_floor_is_clear() -> None:
    assert corridor_obstacles(floor_only(), 0.15).size == 0
    c = Clearance(0.15)
    assert c.check(Action.MOVE_FORWARD, floor_only(), 0.5) == Action.MOVE_FORWARD
    assert c.vetoes == 0


def test_wall_within_the_step_turns_toward_the_waypoint_side() -> None:
    wall = with_box(floor_only(), 0.3, -5.0, 5.0)
    c = Clearance(0.15)
    assert c.check(Action.MOVE_FORWARD, wall, 0.2) == Action.TURN_LEFT
    assert c.vetoes == 1
    c.reset()
    assert c.check(Action.MOVE_FORWARD, wall, 0.8) == Action.TURN_RIGHT


def test_wall_beyond_the_step_and_margin_is_clear() -> None:
    far = FORWARD_STEP_M + 0.15 + 0.1
    assert Clearance(0.15).check(Action.MOVE_FORWARD, with_box(floor_only(), far, -5.0, 5.0), 0.5) == \
        Action.MOVE_FORWARD


def test_obstacle_on_one_side_turns_away_from_it() -> None:
    right = with_box(floor_only(), 0.3, 0.08, 1.0)
    left = with_box(floor_only(), 0.3, -1.0, -0.08)
    assert Clearance(0.15).check(Action.MOVE_FORWARD, right, 0.9) == Action.TURN_LEFT
    assert Clearance(0.15).check(Action.MOVE_FORWARD, left, 0.1) == Action.TURN_RIGHT


def test_obstacle_outside_the_corridor_is_clear() -> None:
    beside = with_box(floor_only(), 0.3, 0.2, 1.0)
    assert Clearance(0.15).check(Action.MOVE_FORWARD, beside, 0.5) == Action.MOVE_FORWARD
    assert Clearance(0.25).check(Action.MOVE_FORWARD, beside, 0.5) == Action.TURN_LEFT


def test_off_and_turns_pass_through() -> None:
    wall = with_box(floor_only(), 0.2, -5.0, 5.0)
    assert Clearance(0.0).check(Action.MOVE_FORWARD, wall, 0.5) == Action.MOVE_FORWARD
    for action in (Action.TURN_LEFT, Action.TURN_RIGHT, Action.STOP):
        assert Clearance(0.15).check(action, wall, 0.5) == action


def test_negative_half_width_is_an_error() -> None:
    with pytest.raises(ValueError, match="half-width"):
        Clearance(-0.1)


@settings(max_examples=60, deadline=None)
@given(z=st.floats(0.12, 2.0), x0=st.floats(-1.0, 1.0), width=st.floats(0.02, 1.0), half=st.floats(0.05, 0.4))
def test_turned_aside_exactly_when_a_box_face_enters_the_corridor(z: float, x0: float, width: float,
                                                                  half: float) -> None:
    depth = with_box(floor_only(), z, x0, x0 + width)
    xs = corridor_obstacles(depth, half)
    in_reach = z <= FORWARD_STEP_M + half
    visible_cols = (U * z >= x0) & (U * z <= x0 + width) & (np.abs(U * z) < half)
    assert bool(xs.size) == (in_reach and bool(visible_cols.any()))
    assert np.all(np.abs(xs) < half)


def test_the_turn_goes_on_until_the_corridor_is_clear_then_moves_forward() -> None:
    wall = with_box(floor_only(), 0.3, 0.0, 5.0)  # right half blocked
    c = Clearance(0.15, max_turns=6)
    assert c.check(Action.MOVE_FORWARD, wall, 0.5) == Action.TURN_LEFT
    # the worker would turn back toward its waypoint: the turn under way holds while the corridor is blocked
    assert c.check(Action.TURN_RIGHT, wall, 0.9) == Action.TURN_LEFT
    assert c.check(Action.TURN_RIGHT, floor_only(), 0.9) == Action.MOVE_FORWARD
    assert c.check(Action.TURN_RIGHT, floor_only(), 0.9) == Action.TURN_RIGHT  # the worker has its say again
    assert c.vetoes == 1


def test_the_turn_gives_up_after_max_turns_and_cancel_ends_it() -> None:
    wall = with_box(floor_only(), 0.2, -5.0, 5.0)
    c = Clearance(0.15, max_turns=2, bump_turns=1)
    assert c.check(Action.MOVE_FORWARD, wall, 0.2) == Action.TURN_LEFT
    assert c.check(Action.MOVE_FORWARD, wall, 0.2) == Action.TURN_LEFT
    assert c.check(Action.TURN_RIGHT, wall, 0.2) == Action.TURN_RIGHT  # gave up: the worker's action
    assert c.check(Action.MOVE_FORWARD, wall, 0.2) == Action.TURN_LEFT  # a new veto
    c.cancel()
    assert c.check(Action.TURN_RIGHT, wall, 0.2) == Action.TURN_RIGHT
    with pytest.raises(ValueError, match="max_turns"):
        Clearance(0.15, max_turns=0)


def test_a_bump_turns_toward_the_waypoint_for_at_least_bump_turns_though_the_view_is_clear() -> None:
    clear = floor_only()  # an obstacle below the camera's view: the corridor looks clear
    c = Clearance(0.15, bump_turns=3)
    assert c.check(Action.MOVE_FORWARD, clear, 0.8, last_change=BUMP_CHANGE_M / 2) == Action.TURN_RIGHT
    assert c.check(Action.MOVE_FORWARD, clear, 0.8) == Action.TURN_RIGHT
    assert c.check(Action.MOVE_FORWARD, clear, 0.8) == Action.TURN_RIGHT
    assert c.check(Action.TURN_LEFT, clear, 0.8) == Action.MOVE_FORWARD  # three turns made and clear: on
    assert (c.vetoes, c.bump_vetoes) == (1, 1)
    # a forward move that changed the view as a full step does is no bump; bump_turns 0 ignores bumps
    assert Clearance(0.15).check(Action.MOVE_FORWARD, clear, 0.8, last_change=0.2) == Action.MOVE_FORWARD
    assert Clearance(0.15, bump_turns=0).check(Action.MOVE_FORWARD, clear, 0.8, last_change=0.0) == \
        Action.MOVE_FORWARD


def test_a_bump_with_the_waypoint_ahead_turns_to_the_freer_side() -> None:
    right_open = with_box(floor_only(), 1.0, -5.0, -0.05)  # the left of the view is near, the right far
    assert Clearance(0.15).check(Action.MOVE_FORWARD, right_open, 0.5, last_change=0.0) == Action.TURN_RIGHT
    with pytest.raises(ValueError, match="bump_turns"):
        Clearance(0.15, max_turns=2, bump_turns=3)


def test_near_the_estimated_goal_the_hierarchy_moves_as_it_likes() -> None:
    wall = with_box(floor_only(), 0.3, -5.0, 5.0)
    c = Clearance(0.15, near_goal_m=1.5)
    assert c.check(Action.MOVE_FORWARD, wall, 0.5, goal_m=1.0) == Action.MOVE_FORWARD
    assert c.check(Action.MOVE_FORWARD, wall, 0.5, goal_m=2.0) == Action.TURN_RIGHT
    # a turn under way ends where the estimate comes near
    assert c.check(Action.MOVE_FORWARD, wall, 0.5, goal_m=1.2) == Action.MOVE_FORWARD
    assert c.check(Action.TURN_LEFT, wall, 0.5) == Action.TURN_LEFT
    assert c.vetoes == 1


def test_blocked_reports_the_corridor_without_starting_a_turn() -> None:
    wall = with_box(floor_only(), 0.3, -5.0, 5.0)
    c = Clearance(0.15)
    assert c.blocked(wall) and not c.blocked(floor_only())
    assert c.vetoes == 0 and c.check(Action.TURN_LEFT, wall, 0.5) == Action.TURN_LEFT
    assert not Clearance(0.0).blocked(wall)


def test_near_goal_bumps_turn_where_the_corridor_check_is_off() -> None:
    wall = with_box(floor_only(), 0.3, -5.0, 5.0)
    c = Clearance(0.15, near_goal_bumps=True)
    assert c.check(Action.MOVE_FORWARD, wall, 0.5, goal_m=1.0) == Action.MOVE_FORWARD  # no corridor veto near the goal
    assert c.check(Action.MOVE_FORWARD, wall, 0.8, last_change=0.0, goal_m=1.0) == Action.TURN_RIGHT  # a bump
    assert [c.check(Action.MOVE_FORWARD, wall, 0.8, goal_m=1.0) for _ in range(3)] == \
        [Action.TURN_RIGHT, Action.TURN_RIGHT, Action.MOVE_FORWARD]  # bump_turns 3, then on (the corridor unchecked)
    assert Clearance(0.15).check(Action.MOVE_FORWARD, wall, 0.8, last_change=0.0, goal_m=1.0) == Action.MOVE_FORWARD


def test_a_stall_counts_as_a_bump_only_when_enabled() -> None:
    clear = floor_only()
    # the frame changed as much as a full step's does (a slide), but the move's forward part was 2 cm
    assert Clearance(0.15).check(Action.MOVE_FORWARD, clear, 0.8, last_change=0.2, progress=lambda: 0.02) == \
        Action.MOVE_FORWARD
    c = Clearance(0.15, stall_m=0.08)
    assert c.check(Action.MOVE_FORWARD, clear, 0.8, last_change=0.2, progress=lambda: 0.02) == Action.TURN_RIGHT
    assert c.bump_vetoes == 1
    # a full step's forward part, or none known, is no stall
    for progress in (0.25, None):
        assert Clearance(0.15, stall_m=0.08).check(Action.MOVE_FORWARD, clear, 0.8, last_change=0.2,
                                                   progress=lambda: progress) == Action.MOVE_FORWARD
    def never() -> float:
        raise AssertionError("the frames' progress was read without stall_m")

    assert Clearance(0.15).check(Action.MOVE_FORWARD, clear, 0.8, last_change=0.2, progress=never) == \
        Action.MOVE_FORWARD  # off: the per-step cost is not paid
    with pytest.raises(ValueError, match="stall"):
        Clearance(0.15, stall_m=-0.1)

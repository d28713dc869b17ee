"""The escape from blocked moves and turning in place (agent_worker.feudalnav.unstuck) on hand-made depth frames."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agent_worker.feudalnav.unstuck import Unstuck, ahead_depth, forward_progress, freer_side
from services.nav_types import Action


def frame(ahead: float = 3.0, left: float = 3.0, right: float = 3.0) -> np.ndarray:
    d = np.full((9, 12), ahead, np.float32)
    d[:, :4], d[:, 8:] = left, right
    return d


def step(u: Unstuck, depth: np.ndarray, hierarchy: Action) -> Action:
    u.observe(depth)
    action = u.override(depth) or hierarchy
    u.record(action)
    return action


def test_blocked_forward_moves_start_an_escape_toward_the_freer_side() -> None:
    u = Unstuck(window=4, min_turns=2, max_turns=6, forward_steps=2)
    wall = frame(ahead=3.0, left=0.5, right=4.0)  # the view looks clear, the move is blocked: it never changes
    taken = [step(u, wall, Action.MOVE_FORWARD) for _ in range(5)]
    assert taken[:3] == [Action.MOVE_FORWARD] * 3  # the hierarchy decides until the window is full
    assert taken[3:] == [Action.TURN_RIGHT] * 2  # the right third is freer; at least min_turns turns
    assert u.escapes == 1 and u.bumps == 3


def test_escape_turns_until_clear_then_moves_forward_then_hands_back() -> None:
    u = Unstuck(window=3, min_turns=2, max_turns=6, forward_steps=2)
    spin = [frame(ahead=2.0 + 0.1 * k, left=1.0, right=0.5) for k in range(20)]  # turning changes nothing ahead
    out = [step(u, spin[k], Action.TURN_LEFT if k % 2 else Action.TURN_RIGHT) for k in range(2)]
    assert out == [Action.TURN_RIGHT, Action.TURN_LEFT]  # dithering in place; the third step fills the window
    esc = [step(u, spin[2 + k], Action.TURN_RIGHT) for k in range(5)]
    # 2 turns to the freer (left) side, then forward 2 (each changes the view), then the hierarchy again
    assert esc[:2] == [Action.TURN_LEFT, Action.TURN_LEFT]
    assert esc[2:4] == [Action.MOVE_FORWARD, Action.MOVE_FORWARD]
    assert esc[4] == Action.TURN_RIGHT and not u.active
    assert u.escapes == 1


def test_a_move_blocked_during_the_escape_turns_again_the_same_way() -> None:
    u = Unstuck(window=2, min_turns=1, max_turns=4, forward_steps=3)
    same = frame(ahead=3.0, left=4.0, right=1.0)
    acts = [step(u, same, Action.MOVE_FORWARD) for _ in range(4)]
    # a blocked forward fills the window of 2: turn left once (min_turns 1), forward (blocked: same view), turn again
    assert acts == [Action.MOVE_FORWARD, Action.TURN_LEFT, Action.MOVE_FORWARD, Action.TURN_LEFT]
    assert u.bumps == 2 and u.escapes == 1


def test_moving_agents_are_left_alone_and_zero_window_is_off() -> None:
    u = Unstuck(window=3)
    for k in range(30):
        u.observe(frame(ahead=2.0 + 0.05 * (k % 7)))
        assert u.override(frame()) is None
        u.record(Action.MOVE_FORWARD)
    off = Unstuck(window=0)
    for _ in range(30):
        assert step(off, frame(), Action.TURN_LEFT) == Action.TURN_LEFT
    assert off.escapes == 0


def test_stop_ends_an_escape_and_reset_forgets_it() -> None:
    u = Unstuck(window=2, min_turns=3, max_turns=6)
    for _ in range(3):
        step(u, frame(left=5.0), Action.MOVE_FORWARD)
    assert u.active
    u.record(Action.STOP)
    assert not u.active
    u.reset()
    assert (u.escapes, u.bumps) == (0, 0)


def test_bad_settings_are_named() -> None:
    with pytest.raises(ValueError, match="max_turns"):
        Unstuck(min_turns=5, max_turns=2)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.sampled_from([Action.MOVE_FORWARD, Action.TURN_LEFT, Action.TURN_RIGHT]), min_size=1, max_size=60),
       st.integers(0, 10_000))
def test_escape_actions_are_moves_and_escapes_are_bounded(hier: list[Action], seed: int) -> None:
    rng = np.random.default_rng(seed)
    u = Unstuck(window=4)
    for h in hier:
        a = step(u, rng.uniform(0.1, 5.0, (6, 9)).astype(np.float32) if rng.random() < 0.5 else frame(), h)
        assert a in (Action.MOVE_FORWARD, Action.TURN_LEFT, Action.TURN_RIGHT)
    assert u.escapes <= len(hier) // 4 + 1


def test_window_helpers() -> None:
    assert ahead_depth(frame(ahead=2.0, left=9.0, right=9.0)) == pytest.approx(
        float(frame(ahead=2.0, left=9.0, right=9.0)[2:, 3:7].mean()))
    assert freer_side(frame(left=1.0, right=2.0)) == Action.TURN_RIGHT
    assert freer_side(frame(left=2.0, right=2.0)) == Action.TURN_LEFT


def test_last_change_is_the_mean_depth_change_of_a_forward_move_only() -> None:
    u = Unstuck(window=4)
    a, b = frame(ahead=2.0, left=1.0, right=1.0), frame(ahead=1.0, left=1.0, right=1.0)
    step(u, a, Action.TURN_LEFT)
    assert u.last_change is None  # no forward move before the first frame
    step(u, b, Action.MOVE_FORWARD)  # the turn before changed the view: still no forward move to measure
    assert u.last_change is None
    u.observe(a)
    assert u.last_change == pytest.approx(float(np.abs(a - b).mean()))
    u.reset()
    assert u.last_change is None


def test_a_blocked_corridor_keeps_the_escape_turning() -> None:
    u = Unstuck(window=2, min_turns=1, max_turns=5, forward_steps=2)
    clear = frame(ahead=3.0, left=4.0, right=1.0)

    def blocked_step(depth: np.ndarray, corridor_blocked: bool) -> Action:
        u.observe(depth)
        action = u.override(depth, corridor_blocked) or Action.MOVE_FORWARD
        u.record(action)
        return action

    assert [blocked_step(clear, False) for _ in range(2)] == [Action.MOVE_FORWARD, Action.TURN_LEFT]  # escape
    assert blocked_step(clear, True) == Action.TURN_LEFT  # min_turns made and the view clear, the corridor not
    assert blocked_step(clear, False) == Action.MOVE_FORWARD
    # forward phase: the move changed the view, but the next step's corridor is blocked: turn again
    assert blocked_step(frame(ahead=2.75, left=4.0, right=1.0), True) == Action.TURN_LEFT


def test_forward_progress_is_the_drop_of_the_central_depth() -> None:
    rng = np.random.default_rng(0)
    scene = rng.uniform(1.0, 6.0, (90, 120)).astype(np.float32)
    assert forward_progress(scene, scene - 0.25) == pytest.approx(0.25)
    assert forward_progress(scene, scene) == pytest.approx(0.0)  # blocked, or a slide that changed only the sides
    slid = scene.copy()
    slid[:, :30] -= 0.5  # the near wall beside the body shifted in the view
    assert forward_progress(scene, slid) == pytest.approx(0.0)
    # a patch nearer than a step, or at the sensor's range, tells nothing
    assert forward_progress(np.full((90, 120), 0.2, np.float32), np.full((90, 120), 0.1, np.float32)) is None
    assert forward_progress(np.full((90, 120), 10.0, np.float32), np.full((90, 120), 10.0, np.float32)) is None


def test_progress_is_measured_for_forward_moves_only() -> None:
    u = Unstuck(window=4)
    a = np.full((90, 120), 3.0, np.float32)
    step(u, a, Action.TURN_LEFT)
    step(u, a, Action.MOVE_FORWARD)
    assert u.progress() is None  # the turn before
    u.observe(a - 0.25)
    assert u.progress() == pytest.approx(0.25)


def slide(scene: np.ndarray, k: int) -> np.ndarray:
    """The view after a slide along an obstacle: the sides shift (a view that changed), the centre comes 2 cm nearer."""
    out = scene - 0.02
    out[:, :30] -= 0.3 * ((k % 2) * 2 - 1)
    return out


def test_with_stall_m_a_slide_that_changes_the_view_counts_as_blocked_and_starts_the_escape() -> None:
    rng = np.random.default_rng(1)
    scene = rng.uniform(2.0, 6.0, (90, 120)).astype(np.float32)
    frames = [slide(scene, k) - 0.02 * k for k in range(8)]
    for stall_m, escapes in ((0.0, 0), (0.08, 1)):
        u = Unstuck(window=4, min_turns=2, max_turns=6, forward_steps=2, stall_m=stall_m)
        taken = [step(u, f, Action.MOVE_FORWARD) for f in frames]
        assert u.escapes == escapes, (stall_m, taken)
        # the moves after the first, up to the escape's first turn; none is a bump (homing reads those)
        assert u.bumps == 0 and u.stalls == (0 if stall_m == 0 else 4)
        if stall_m:
            assert u.bumped is False and taken[4] in (Action.TURN_LEFT, Action.TURN_RIGHT)
            assert u.progress() is None  # the last action was the escape's turn


def test_with_stall_m_a_full_step_still_moves_and_an_unreadable_patch_leaves_it_to_the_change() -> None:
    u = Unstuck(window=2, stall_m=0.08)
    scene = np.full((90, 120), 3.0, np.float32)
    step(u, scene, Action.MOVE_FORWARD)
    u.observe(scene - 0.25)
    assert not u.bumped and u.progress() == pytest.approx(0.25)
    near = np.full((90, 120), 0.2, np.float32)  # the centre nearer than a step: no forward part to read
    step(u, near, Action.MOVE_FORWARD)
    u.observe(near - 0.1)
    assert not u.bumped and u.progress() is None
    with pytest.raises(ValueError, match="stall_m"):
        Unstuck(stall_m=-0.1)


def test_with_stall_m_a_slide_during_the_escape_turns_again() -> None:
    rng = np.random.default_rng(2)
    scene = rng.uniform(2.0, 6.0, (90, 120)).astype(np.float32)
    views = [scene, slide(scene, 1), slide(scene, 1), slide(scene, 2) - 0.02]  # a turn leaves the view as it was
    u = Unstuck(window=2, min_turns=1, max_turns=4, forward_steps=3, stall_m=0.08)
    taken = [step(u, v, Action.MOVE_FORWARD) for v in views]
    turn = taken[1]
    # the hierarchy's move slides: the window of 2 is full, the escape turns once, moves, slides again: turns again
    assert turn in (Action.TURN_LEFT, Action.TURN_RIGHT)
    assert taken == [Action.MOVE_FORWARD, turn, Action.MOVE_FORWARD, turn]
    assert u.escapes == 1 and u.stalls == 2 and u.bumps == 0


def test_near_the_goal_a_stall_counts_as_a_move() -> None:
    rng = np.random.default_rng(3)
    scene = rng.uniform(2.0, 6.0, (90, 120)).astype(np.float32)
    u = Unstuck(window=2, stall_m=0.08)
    views = [scene, slide(scene, 1), slide(scene, 2) - 0.02]
    taken = []
    for v in views:
        u.observe(v)
        taken.append(u.override(v, near_goal=True) or Action.MOVE_FORWARD)
        u.record(taken[-1])
    assert taken == [Action.MOVE_FORWARD] * 3 and u.escapes == 0

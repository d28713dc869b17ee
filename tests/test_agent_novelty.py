"""Seeking the unvisited (agent_worker.feudalnav.novelty): visit memory, per-bin novelty, WayNet's weighted decode."""

from __future__ import annotations

import math

import numpy as np
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from agent_worker.feudalnav.novelty import VisitMemory
from agent_worker.nn.waynet import X_BINS, WayNet, WayNetVariant

H, W = 90, 120


def _walked(memory: VisitMemory, start: float, end: float) -> None:
    """Poses every 0.25 m along the x axis from ``start`` to ``end``."""
    for x in np.arange(start, end + 1e-9, 0.25):
        memory.visit((float(x), 0.0, 0.0))


def test_off_gives_ones_and_remembers_nothing() -> None:
    m = VisitMemory(gain=0.0)
    _walked(m, -3.0, 0.0)
    w = m.weights((0.0, 0.0, math.pi), np.full((H, W), 10.0, np.float32), X_BINS)
    assert w.shape == (X_BINS,) and np.all(w == 1.0)
    assert not m._cells


def test_looking_back_along_the_walked_path_is_not_novel_and_ahead_is() -> None:
    m = VisitMemory(gain=2.0)
    _walked(m, -3.0, 0.0)
    depth = np.full((H, W), 10.0, np.float32)
    centre = X_BINS // 2
    back = m.novelty((0.0, 0.0, math.pi), depth, X_BINS)
    ahead = m.novelty((0.0, 0.0, 0.0), depth, X_BINS)
    assert back[centre] < 0.5 and ahead[centre] == 1.0
    # the border bins look 60 deg aside, away from the path's 0.75 m band beyond the first metres
    assert back[0] > back[centre] and back[-1] > back[centre]
    w = m.weights((0.0, 0.0, 0.0), depth, X_BINS)
    assert w[centre] == 3.0


def test_a_wall_nearer_than_near_m_gives_no_bonus() -> None:
    m = VisitMemory(gain=1.0)
    m.visit((0.0, 0.0, 0.0))
    depth = np.full((H, W), 10.0, np.float32)
    depth[:, : W // 2] = 0.6  # a wall on the left half of the view
    nov = m.novelty((0.0, 0.0, 0.0), depth, X_BINS)
    assert np.all(nov[: X_BINS // 2 - 1] == 0.0) and np.all(nov[X_BINS // 2 + 1:] == 1.0)


def test_reset_forgets() -> None:
    m = VisitMemory(gain=1.0)
    _walked(m, 0.0, 4.0)
    m.reset()
    assert np.all(m.novelty((0.0, 0.0, 0.0), np.full((H, W), 10.0, np.float32), X_BINS) == 1.0)


@settings(max_examples=60, deadline=None)
@given(poses=st.lists(st.tuples(st.floats(-5, 5), st.floats(-5, 5), st.floats(-math.pi, math.pi)), max_size=30),
       at=st.tuples(st.floats(-5, 5), st.floats(-5, 5), st.floats(-math.pi, math.pi)),
       wall=st.floats(0.05, 12.0), gain=st.floats(0.0, 4.0))
def test_novelty_in_0_1_and_weights_in_1_1_plus_gain(poses, at, wall, gain) -> None:
    m = VisitMemory(gain=gain)
    for p in poses:
        m.visit(p)
    depth = np.full((H, W), wall, np.float32)
    w = m.weights(at, depth, X_BINS)
    assert w.shape == (X_BINS,) and np.all(w >= 1.0) and np.all(w <= 1.0 + gain + 1e-6)
    if gain > 0:
        nov = m.novelty(at, depth, X_BINS)
        assert np.all((nov >= 0) & (nov <= 1))


def test_decode_takes_the_weighted_mode() -> None:
    net = WayNet(WayNetVariant.from_name("rgbd_mpm"), 8, head="bins", image_size=(64, 48))
    logits = torch.full((1, net.nx + net.ny), -5.0)
    logits[0, 2] = logits[0, net.nx - 3] = 3.0  # two equal x modes, left and right
    logits[0, net.nx + net.ny // 2] = 3.0
    right = torch.ones(1, net.nx)
    right[0, net.nx // 2:] = 2.0
    left = torch.flip(right, [1])
    assert net.decode(logits, x_weights=right)[0, 0] > 0.5
    assert net.decode(logits, x_weights=left)[0, 0] < 0.5
    # with the side hysteresis of a previous waypoint on the left, the weights must outweigh it
    prev = torch.tensor([0.1])
    assert net.decode(logits, prev, 1.0)[0, 0] < 0.5
    strong = torch.ones(1, net.nx)
    strong[0, net.nx // 2:] = 4.0
    assert net.decode(logits, prev, 1.0, right)[0, 0] < 0.5  # 2 against 2: the first mode, on the left
    assert net.decode(logits, prev, 1.0, strong)[0, 0] > 0.5

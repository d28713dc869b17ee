"""The example's policy, in numpy alone: a random walk that steers away from what is close ahead.

Deterministic given the episode's seed and the observations, so that the same policy run in process and behind
the bus makes the same moves (tests/test_remote_agent.py checks it).
"""

from __future__ import annotations

import numpy as np

STOP, FORWARD, LEFT, RIGHT = 0, 1, 2, 3


class DepthWalker:
    """Forward while the way ahead is clear, a turn toward the freer side when it is not; stops at random."""

    def __init__(self, stop_probability: float = 0.02, clearance_m: float = 0.6) -> None:
        self.stop_probability = stop_probability
        self.clearance_m = clearance_m
        self._rng = np.random.default_rng(0)

    def reset(self, seed: int) -> None:
        self._rng = np.random.default_rng(seed)

    def act(self, depth: np.ndarray) -> int:
        """The action for one depth image (H x W float32 metres)."""
        if self._rng.random() < self.stop_probability:
            return STOP
        h, w = depth.shape
        band = depth[int(0.4 * h) : int(0.6 * h) + 1]
        ahead = float(np.percentile(band[:, w // 4 : 3 * w // 4], 20))
        if ahead >= self.clearance_m and self._rng.random() < 0.85:
            return FORWARD
        left, right = float(band[:, : w // 3].mean()), float(band[:, 2 * w // 3 :].mean())
        return LEFT if left > right else RIGHT

"""A depth-based wall follower: an example of an agent that lives outside the feudalnav tree.

It keeps a wall on one side (the right by default): it turns away when the way ahead is closer than
`wall_distance_m`, turns toward its side when that side opens up, and otherwise walks forward. It stops when the
view looks like the goal image: the correlation of the two images, grey and shrunk to 16 x 12, reaches
`similarity`. It never sees a map or the ground truth, only the RGB-D observations.

Registered by this package's pyproject.toml in the entry-point group `feudalnav.agents`; everything it uses of
feudalnav is in `services.agents`.
"""

from __future__ import annotations

import numpy as np

from services.agents import Action, Capabilities, Observation, OptionSpec

SIDES = ("left", "right")


def thumbnail(observation: Observation, size: tuple[int, int] = (12, 16)) -> np.ndarray:
    """The image in grey, block-averaged to `size` (rows, columns), zero mean and unit norm."""
    grey = observation.rgb.astype(np.float32).mean(axis=2)
    rows, cols = size
    h, w = grey.shape
    if h < rows or w < cols:  # a tiny camera: sample instead of averaging
        grey = grey[np.linspace(0, h - 1, rows).astype(int)][:, np.linspace(0, w - 1, cols).astype(int)]
        h, w = rows, cols
    grey = grey[: h - h % rows, : w - w % cols]
    small = grey.reshape(rows, grey.shape[0] // rows, cols, grey.shape[1] // cols).mean(axis=(1, 3))
    small -= small.mean()
    norm = float(np.linalg.norm(small))
    return small / norm if norm > 1e-6 else small


class WallFollower:
    """depth-based wall follower that stops when the view correlates with the goal image"""

    capabilities = Capabilities(observes=True, goal_confidence=True)
    options = (
        OptionSpec("similarity", float, 0.9, "stop once the view's correlation with the goal image reaches this",
                   minimum=0.0, maximum=1.0),
        OptionSpec("side", str, "right", "the side the wall is kept on", choices=SIDES),
        OptionSpec("wall_distance_m", float, 0.6, "turn away when the way ahead is closer than this (m)",
                   minimum=0.0, exclusive_minimum=True),
    )

    def __init__(self, similarity: float = 0.9, side: str = "right", wall_distance_m: float = 0.6) -> None:
        if side not in SIDES:
            raise ValueError(f"side must be one of {SIDES}, got {side!r}")
        self.similarity = similarity
        self.side = side
        self.wall_distance_m = wall_distance_m
        self.last_goal_confidence: float | None = None
        self._goal = np.zeros((12, 16), np.float32)
        self._since_side_turn = 0
        self._last: tuple[Action, np.ndarray] | None = None

    def reset(self, goal: Observation, *, seed: int) -> None:
        self._goal = thumbnail(goal)
        self._since_side_turn = 0
        self._last = None
        self.last_goal_confidence = None

    def act(self, observation: Observation) -> Action:
        action = self._choose(observation)
        self._last = (action, observation.depth)
        return action

    def _choose(self, observation: Observation) -> Action:
        score = float((thumbnail(observation) * self._goal).sum())
        self.last_goal_confidence = max(0.0, score)
        if score >= self.similarity:
            return Action.STOP
        depth = observation.depth
        h, w = depth.shape
        band = depth[int(0.4 * h) : int(0.6 * h) + 1]  # the rows that look level, at the camera's height
        ahead = float(np.percentile(band[:, w // 4 : 3 * w // 4], 20))
        side_cols = band[:, int(0.8 * w) :] if self.side == "right" else band[:, : int(0.2 * w) + 1]
        beside = float(np.median(side_cols))
        toward = Action.TURN_RIGHT if self.side == "right" else Action.TURN_LEFT
        away = Action.TURN_LEFT if self.side == "right" else Action.TURN_RIGHT
        self._since_side_turn += 1
        # a step forward that changed nothing in view: the body is against something the band does not show
        stuck = self._last is not None and self._last[0] == Action.MOVE_FORWARD and np.array_equal(self._last[1], depth)
        if stuck or ahead < self.wall_distance_m:
            return away
        if beside > 3.0 * self.wall_distance_m and self._since_side_turn > 4:  # an opening on the wall's side
            self._since_side_turn = 0
            return toward
        return Action.MOVE_FORWARD

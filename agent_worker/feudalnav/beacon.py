"""A landmark the human partner pointed the agent toward, as a place to go (a deviation from the paper, kept because
val said so: agent README, "Human feedback that counts"; option feedback_beacon, on by default).

In the paper a "toward" click on a landmark removes its points from the MPM, so that WayNet's exploration drifts
back there. Most of FeudalNav's failures here are stop decisions near the goal (it passed within 1 m and went on),
which a freed MPM region does not undo: the agent may never turn back. With the beacon, the click also makes the
node's dead-reckoned position the waypoint's target while no goal estimate steers (agent_worker.feudalnav.homing),
until the agent is within ``reach_m`` of it (then it turns in place once, as LookAround does where the goal
estimate says it has arrived, so the stop rule sees the place from every side) or ``max_steps`` have passed.
The node is placed where the landmark graph the partner looks at shows it relative to the agent (the graph counts
a blocked forward move as made, agent_worker.feudalnav.landmarks), then followed in the goal estimate's frame, which
takes blocked moves back, so the way there does not drift further.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field


@dataclass
class Beacon:
    enabled: bool = True
    reach_m: float = 0.5
    max_steps: int = 80
    target: tuple[float, float] | None = field(default=None, init=False)
    node_id: int | None = field(default=None, init=False)
    steps: int = field(default=0, init=False)
    arrivals: int = field(default=0, init=False)  # targets reached this episode (diagnostics)
    arrived: bool = field(default=False, init=False)  # the last steer() reached the target

    def reset(self) -> None:
        self.target, self.node_id, self.steps, self.arrivals, self.arrived = None, None, 0, 0, False

    def point_to(self, node_id: int, position_m: tuple[float, float], graph_pose: tuple[float, float, float],
                 pose: tuple[float, float, float] | None = None) -> None:
        """A "toward" click on a node at ``position_m`` of the landmark graph, whose own dead-reckoned pose is
        ``graph_pose``: go there (replacing an earlier target). The node is placed relative to the agent as the
        graph shows it, then held in the frame of ``pose`` (default: the graph's), the pose the agent steers by,
        which may take back blocked moves that the graph counts as made."""
        if not self.enabled:
            return
        pose = graph_pose if pose is None else pose
        dx, dy = position_m[0] - graph_pose[0], position_m[1] - graph_pose[1]
        turn = pose[2] - graph_pose[2]
        c, s = math.cos(turn), math.sin(turn)
        self.target = (pose[0] + c * dx - s * dy, pose[1] + s * dx + c * dy)
        self.node_id, self.steps = node_id, 0

    def leave(self, node_id: int) -> None:
        """An "away" click: a target on that node is dropped."""
        if node_id == self.node_id:
            self.target, self.node_id = None, None

    def steer(self, pose: tuple[float, float, float]) -> tuple[float, float] | None:
        """(distance m, bearing rad, + = left) of the target from the dead-reckoned pose, or None when there is
        none. A target within ``reach_m`` is reached (``arrived`` is True for this step) and dropped, as is one
        older than ``max_steps``."""
        self.arrived = False
        if self.target is None:
            return None
        self.steps += 1
        dx, dy = self.target[0] - pose[0], self.target[1] - pose[1]
        dist = math.hypot(dx, dy)
        if dist < self.reach_m or self.steps > self.max_steps:
            self.arrived = dist < self.reach_m
            self.arrivals += int(self.arrived)
            self.target, self.node_id = None, None
            return None
        b = math.atan2(dy, dx) - pose[2]
        return dist, math.atan2(math.sin(b), math.cos(b))

"""The landmark graph shown to a human partner (the paper's human-feedback section, REFERENCE.md section 2).

Nodes come from the memory proxy map: a step whose MPM position lies farther than ``new_node_px`` map pixels
from every node starts a new landmark (a new cluster in the MPM). A node's position is the robot's dead-reckoned
pose at that moment, integrated from the agent's own (noise-free) actions from (0, 0), heading +x; a blocked
forward move is counted as made, as in the paper, so positions drift where the agent slid along walls. An edge
joins the node the agent was at to the one it reaches next. ``toward`` / ``away`` feedback on node N edits the
MPM around N's latent position (see FeudalNavAgent.intervene).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from services.nav_types import Action

FORWARD_M = 0.25
TURN_RAD = math.radians(15.0)


def dead_reckon(pose: tuple[float, float, float], action: Action) -> tuple[float, float, float]:
    """(x, y, yaw) after ``action``, as commanded (a blocked forward move counts as made)."""
    x, y, yaw = pose
    if action == Action.MOVE_FORWARD:
        return x + FORWARD_M * math.cos(yaw), y + FORWARD_M * math.sin(yaw), yaw
    if action == Action.TURN_LEFT:
        return x, y, yaw + TURN_RAD
    if action == Action.TURN_RIGHT:
        return x, y, yaw - TURN_RAD
    return pose


@dataclass(frozen=True)
class Landmark:
    node_id: int
    position_m: tuple[float, float]  # dead-reckoned, in the episode's start frame
    latent_xy: tuple[float, float]  # where it sits in the MPM (imitator coordinates)
    step: int  # the step that created it


@dataclass
class LandmarkGraph:
    px_per_unit: float  # MPM pixels per latent unit (MpmConfig.px_per_unit)
    new_node_px: float = 3.0
    nodes: list[Landmark] = field(default_factory=list)
    edges: list[tuple[int, int]] = field(default_factory=list)
    current: int | None = None
    pose: tuple[float, float, float] = (0.0, 0.0, 0.0)  # dead-reckoned x, y, yaw
    steps: int = 0

    def reset(self) -> None:
        self.nodes, self.edges, self.current = [], [], None
        self.pose, self.steps = (0.0, 0.0, 0.0), 0

    def advance(self, action: Action) -> None:
        """Dead reckoning: apply the action the agent just chose (stop changes nothing)."""
        self.pose = dead_reckon(self.pose, action)

    def observe(self, latent_xy: tuple[float, float]) -> Landmark | None:
        """The step's MPM position: returns the new landmark if this step made one."""
        self.steps += 1
        near, near_px = None, math.inf
        for n in self.nodes:
            d = math.dist(n.latent_xy, latent_xy) * self.px_per_unit
            if d < near_px:
                near, near_px = n.node_id, d
        made = None
        if near is None or near_px > self.new_node_px:
            made = Landmark(len(self.nodes), (self.pose[0], self.pose[1]), latent_xy, self.steps - 1)
            self.nodes.append(made)
            near = made.node_id
        if self.current is not None and near != self.current and (self.current, near) not in self.edges \
                and (near, self.current) not in self.edges:
            self.edges.append((self.current, near))
        self.current = near
        return made

    def node(self, node_id: int) -> Landmark:
        if not 0 <= node_id < len(self.nodes):
            raise ValueError(f"node_id {node_id}: the landmark graph has nodes 0..{len(self.nodes) - 1}"
                             if self.nodes else f"node_id {node_id}: the landmark graph is still empty")
        return self.nodes[node_id]

    def to_dict(self) -> dict[str, Any]:
        return {"nodes": [{"node_id": n.node_id, "position_m": list(n.position_m), "latent_xy": list(n.latent_xy),
                           "step": n.step} for n in self.nodes],
                "edges": [list(e) for e in self.edges], "current": self.current,
                "pose": list(self.pose)}

"""Low-level worker: a four-layer PReLU MLP over separate projections of the depth map and the waypoint."""

from __future__ import annotations

import torch
from torch import nn

from services.nav_types import Action

# class index -> action; STOP is decided by the goal matcher, never by the worker
WORKER_ACTIONS: tuple[Action, ...] = (Action.MOVE_FORWARD, Action.TURN_LEFT, Action.TURN_RIGHT)
# waypoint scaling inside the net: "pm1" maps the normalised [0, 1] waypoint to [-1, 1] (format 2);
# "centred" is format 1's waypoint - 0.5, kept so that old checkpoints still load
WAYPOINT_SCALES = {"pm1": 2.0, "centred": 1.0}


def action_to_class(action: Action) -> int:
    """-1 for actions the worker does not predict (STOP)."""
    return WORKER_ACTIONS.index(action) if action in WORKER_ACTIONS else -1


class WorkerNet(nn.Module):
    """depth (B, dh, dw) in [0, 1] (metres / 10), waypoint (B, 2) normalised to [0, 1] -> logits (B, 3)."""

    def __init__(self, depth_size: tuple[int, int] = (16, 12), hidden: int = 128, waypoint_scale: str = "pm1") -> None:
        super().__init__()
        if waypoint_scale not in WAYPOINT_SCALES:
            raise ValueError(f"waypoint_scale must be one of {sorted(WAYPOINT_SCALES)}, got {waypoint_scale!r}")
        self.depth_size = depth_size  # (W, H)
        self.waypoint_scale = waypoint_scale
        n = depth_size[0] * depth_size[1]
        self.depth_head = nn.Sequential(nn.Linear(n, hidden), nn.PReLU())
        self.waypoint_head = nn.Sequential(nn.Linear(2, hidden // 4), nn.PReLU(), nn.Linear(hidden // 4, hidden // 4),
                                           nn.PReLU())
        width = hidden + hidden // 4
        self.trunk = nn.Sequential(
            nn.Linear(width, hidden), nn.PReLU(),
            nn.Linear(hidden, hidden), nn.PReLU(),
            nn.Linear(hidden, hidden // 2), nn.PReLU(),
            nn.Linear(hidden // 2, len(WORKER_ACTIONS)),
        )

    def forward(self, depth: torch.Tensor, waypoint: torch.Tensor) -> torch.Tensor:
        d = self.depth_head(depth.flatten(1))
        w = self.waypoint_head((waypoint - 0.5) * WAYPOINT_SCALES[self.waypoint_scale])
        return self.trunk(torch.cat([d, w], dim=1))

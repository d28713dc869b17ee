"""The behaviour-cloning baseline's network: the paper's "BC w/ ResNet + GRU" (Table 1).

A ResNet-18 (agent_worker.nn.resnet, the project's one) reads the current RGB-D view together with the goal image,
a GRU carries the episode, and a linear head gives 4 action logits in services.nav_types.Action order (stop,
forward, left, right). Two ways to show the goal to the ResNet (``input``):
- ``siamese``: the same ResNet-18 (4 channels) encodes the view and, once per episode, the goal; the GRU input is
  a projection of [view, goal, view * goal] features;
- ``concat``: one ResNet-18 over 8 channels, the view's RGB-D stacked on the goal's RGB-D, every step.
"""

from __future__ import annotations

import torch
from torch import nn

from agent_worker.nn.resnet import ResNet18

BC_INPUTS = ("siamese", "concat")
from agent_worker.nn.checkpoints import BC_CONFIG, BC_WEIGHTS  # noqa: E402,F401  (what `feudalnav train`, stage bc, writes)
BC_FORMAT = 1
N_ACTIONS = 4  # services.nav_types.Action: STOP, MOVE_FORWARD, TURN_LEFT, TURN_RIGHT


class BCNet(nn.Module):
    """views (B, T, 4, H, W) + goal (B, 4, H, W) -> logits (B, T, 4); ``step`` does one time step for acting."""

    def __init__(self, input: str = "siamese", width: int = 32, hidden: int = 128) -> None:
        super().__init__()
        if input not in BC_INPUTS:
            raise ValueError(f"BC input must be one of {BC_INPUTS}, got {input!r}")
        self.input, self.width, self.hidden = input, width, hidden
        self.backbone = ResNet18(8 if input == "concat" else 4, 0, width)
        feat = self.backbone.feature_dim * (3 if input == "siamese" else 1)
        self.proj = nn.Sequential(nn.Linear(feat, hidden), nn.ReLU(inplace=True))
        self.gru = nn.GRU(hidden, hidden, batch_first=True)
        self.head = nn.Linear(hidden, N_ACTIONS)

    def goal_code(self, goal: torch.Tensor) -> torch.Tensor:
        """What a step needs of the goal, computed once per episode: its features (siamese) or the image (concat)."""
        return self.backbone.features(goal) if self.input == "siamese" else goal

    def _embed(self, views: torch.Tensor, goal_code: torch.Tensor) -> torch.Tensor:
        """views (N, 4, H, W), goal_code of the same N rows -> (N, hidden)."""
        if self.input == "concat":
            return self.proj(self.backbone.features(torch.cat([views, goal_code], dim=1)))
        f = self.backbone.features(views)
        return self.proj(torch.cat([f, goal_code, f * goal_code], dim=1))

    def forward(self, views: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        b, t = views.shape[:2]
        code = self.goal_code(goal)
        code = code[:, None].expand(b, t, *code.shape[1:]).reshape(b * t, *code.shape[1:])
        z = self._embed(views.reshape(b * t, *views.shape[2:]), code).reshape(b, t, -1)
        out, _ = self.gru(z)
        return self.head(out)

    def step(self, views: torch.Tensor, goal_code: torch.Tensor, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """One step for B episodes: views (B, 4, H, W), their goal codes, hidden (B, hidden) -> logits (B, 4), hidden."""
        z = self._embed(views, goal_code)
        out, h_new = self.gru(z[:, None], h[None])
        return self.head(out[:, 0]), h_new[0]

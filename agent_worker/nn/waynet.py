"""WayNet: ResNet-18 regressing the human click pixel from RGB-D (+ history) and the memory proxy map crop.

Input channels by variant (the paper's 7 = RGB 3 + depth 1 + MPM 3):
- ``rgbd`` + MPM: 7; ``rgb`` + MPM: 6; ``rgbd`` without MPM ("no MPM" ablation): 4;
- ``3rgbd`` (the current and two previous RGB-D frames) + MPM: 15, without MPM 12.
The MPM is 3 channels (agent_worker.mpm.render_crop): visit density, recency-weighted density, and the current
position's marker; the paper feeds a rendered (3-channel) map image.
Output: (x, y) of the waypoint, normalised to [0, 1] by the image width and height (sigmoid).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from agent_worker.nn.resnet import ResNet18

MPM_CHANNELS = 3
INPUTS = ("rgb", "rgbd", "3rgbd")


@dataclass(frozen=True)
class WayNetVariant:
    inputs: str = "rgbd"  # one of INPUTS
    mpm: bool = True

    def __post_init__(self) -> None:
        if self.inputs not in INPUTS:
            raise ValueError(f"waynet inputs must be one of {INPUTS}, got {self.inputs!r}")

    @property
    def name(self) -> str:
        return f"{self.inputs}_{'mpm' if self.mpm else 'nompm'}"

    @classmethod
    def from_name(cls, name: str) -> "WayNetVariant":
        inputs, _, m = name.partition("_")
        if m not in ("mpm", "nompm"):
            raise ValueError(f"waynet variant name must be <{'|'.join(INPUTS)}>_<mpm|nompm>, got {name!r}")
        return cls(inputs, m == "mpm")

    @property
    def frames(self) -> int:
        return 3 if self.inputs == "3rgbd" else 1

    @property
    def image_channels(self) -> int:
        return {"rgb": 3, "rgbd": 4, "3rgbd": 12}[self.inputs]

    @property
    def in_channels(self) -> int:
        return self.image_channels + (MPM_CHANNELS if self.mpm else 0)


class WayNet(nn.Module):
    def __init__(self, variant: WayNetVariant = WayNetVariant(), width: int = 64) -> None:
        super().__init__()
        self.variant = variant
        self.backbone = ResNet18(variant.in_channels, 2, width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, in_channels, H, W) -> (B, 2) in [0, 1]."""
        return torch.sigmoid(self.backbone(x))

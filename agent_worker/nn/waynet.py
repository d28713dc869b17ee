"""WayNet: ResNet-18 predicting the human click pixel from RGB-D (+ history) and the memory proxy map crop.

Input channels by variant (the paper's 7 = RGB 3 + depth 1 + MPM 3):
- ``rgbd`` + MPM: 7; ``rgb`` + MPM: 6; ``rgbd`` without MPM ("no MPM" ablation): 4;
- ``3rgbd`` (the current and two previous RGB-D frames) + MPM: 15, without MPM 12.
The MPM is 3 channels (agent_worker.perception.mpm.render_crop): visit density, recency-weighted density, and the current
position's marker; the paper feeds a rendered (3-channel) map image.

Heads (``head``):
- ``bins`` (format 2, the default): the last ResNet-18 feature map, flattened (not average-pooled, so that the head
  sees *where* things are), -> ``nx`` logits over x bins and ``ny`` over y bins of the image. Trained with
  cross-entropy against Gaussian-smoothed bin targets; decoded as the most likely bin refined by the
  probability-weighted mean of it and its two neighbours. Clicks are often two-sided (turn left or right toward an
  unseen target): a mode, unlike a regressed mean, lands on one of the sides rather than between them.
- ``regression`` (format 1): average-pooled features -> 2 sigmoid outputs.
``forward`` always returns (B, 2) waypoints normalised to [0, 1] by the image width and height.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from agent_worker.nn.resnet import ResNet18

MPM_CHANNELS = 3
INPUTS = ("rgb", "rgbd", "3rgbd")
HEADS = ("bins", "regression")
X_BINS, Y_BINS = 32, 24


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


def feature_grid(image_size: tuple[int, int]) -> tuple[int, int]:
    """(W, H) of ResNet-18's last feature map for an input of image_size = (W, H) (stride 32, ceil)."""
    w, h = image_size
    for _ in range(5):
        w, h = (w + 1) // 2, (h + 1) // 2
    return w, h


def bin_targets(xy: torch.Tensor, nx: int = X_BINS, ny: int = Y_BINS, sigma: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
    """Normalised clicks (B, 2) -> Gaussian-smoothed target distributions over the x bins and the y bins."""
    out = []
    for t, n in ((xy[:, 0], nx), (xy[:, 1], ny)):
        centres = (torch.arange(n, dtype=xy.dtype, device=xy.device) + 0.5) / n
        g = torch.exp(-0.5 * ((t[:, None] - centres[None]) * n / sigma) ** 2)
        out.append(g / g.sum(1, keepdim=True))
    return out[0], out[1]


def side_weights(n: int, prev: torch.Tensor, hysteresis: torch.Tensor | float, dead_zone: float = 0.1) -> torch.Tensor:
    """(B, n) weights that favour the bins on the side of the previous waypoint ``prev`` (B,) in [0, 1].

    The bins head is often bimodal, one mode at each border ("turn toward a target out of view" is clicked at
    either side), and a mode that flips between frames makes the worker turn left, right, left. Weighting the
    previous side by 1 + hysteresis means the other side must be that much more likely before the agent turns
    back; a previous waypoint within ``dead_zone`` of the centre favours no side.
    """
    centres = (torch.arange(n, dtype=prev.dtype, device=prev.device) + 0.5) / n
    side = torch.sign(prev - 0.5) * (torch.abs(prev - 0.5) > dead_zone)
    same = torch.sign(centres[None] - 0.5) == side[:, None]
    h = torch.as_tensor(hysteresis, dtype=prev.dtype).reshape(-1, 1)
    return 1.0 + h * same.to(prev.dtype)


def _decode_axis(logits: torch.Tensor, weights: torch.Tensor | None = None) -> torch.Tensor:
    """Most likely bin (after ``weights``, if any), refined by the probability-weighted mean over it and its
    neighbours -> [0, 1]."""
    n = logits.shape[1]
    p = logits.softmax(1)
    k = (p if weights is None else p * weights).argmax(1, keepdim=True)
    idx = (k + torch.arange(-1, 2, device=logits.device)[None]).clamp(0, n - 1)  # (B, 3), edges repeat
    w = p.gather(1, idx)
    w = torch.where(torch.cat([torch.ones_like(k, dtype=torch.bool), idx[:, 1:] != idx[:, :-1]], 1), w,
                    torch.zeros_like(w))
    return ((w * (idx.to(p.dtype) + 0.5)).sum(1) / w.sum(1).clamp_min(1e-12)) / n


class WayNet(nn.Module):
    def __init__(self, variant: WayNetVariant = WayNetVariant(), width: int = 64, *, head: str = "bins",
                 image_size: tuple[int, int] = (128, 96), nx: int = X_BINS, ny: int = Y_BINS) -> None:
        super().__init__()
        if head not in HEADS:
            raise ValueError(f"waynet head must be one of {HEADS}, got {head!r}")
        self.variant, self.head_kind, self.nx, self.ny = variant, head, nx, ny
        if head == "regression":
            self.backbone = ResNet18(variant.in_channels, 2, width)
        else:
            self.backbone = ResNet18(variant.in_channels, 0, width)
            gw, gh = feature_grid(image_size)
            self.grid = (gw, gh)
            self.bins_head = nn.Sequential(nn.Flatten(1), nn.Dropout(0.2),
                                           nn.Linear(self.backbone.feature_dim * gw * gh, nx + ny))

    def logits(self, x: torch.Tensor) -> torch.Tensor:
        """Raw head output: (B, nx + ny) bin logits (``bins``) or (B, 2) pre-sigmoid (``regression``)."""
        if self.head_kind == "regression":
            return self.backbone(x)
        b = self.backbone
        if x.shape[1] != b.in_channels:
            raise ValueError(f"WayNet expects {b.in_channels} input channels, got {x.shape[1]}")
        f = b.layers(b.stem(x))
        if tuple(f.shape[-1:-3:-1]) != self.grid:
            f = F.adaptive_avg_pool2d(f, (self.grid[1], self.grid[0]))
        return self.bins_head(f)

    def decode(self, logits: torch.Tensor, prev_x: torch.Tensor | None = None,
               hysteresis: torch.Tensor | float = 0.0, x_weights: torch.Tensor | None = None) -> torch.Tensor:
        """Waypoints (B, 2) in [0, 1]; with ``prev_x`` (B,) the x mode keeps to the previous side (side_weights;
        a previous x of 0.5 favours no side); ``x_weights`` (B, nx) also weight the x bins' choice."""
        if self.head_kind == "regression":
            return torch.sigmoid(logits)
        w = side_weights(self.nx, prev_x, hysteresis) if prev_x is not None else None
        if x_weights is not None:
            w = x_weights if w is None else w * x_weights
        return torch.stack([_decode_axis(logits[:, : self.nx], w), _decode_axis(logits[:, self.nx :])], dim=1)

    def loss(self, logits: torch.Tensor, target: torch.Tensor, sigma: float = 1.0) -> torch.Tensor:
        """Training loss against normalised clicks (B, 2)."""
        if self.head_kind == "regression":
            return F.smooth_l1_loss(torch.sigmoid(logits), target, beta=0.05)
        tx, ty = bin_targets(target, self.nx, self.ny, sigma)
        lx, ly = logits[:, : self.nx], logits[:, self.nx :]
        return -(tx * lx.log_softmax(1)).sum(1).mean() - (ty * ly.log_softmax(1)).sum(1).mean()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, in_channels, H, W) -> (B, 2) in [0, 1]."""
        return self.decode(self.logits(x))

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

import numpy as np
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


def side_weights(n: int, prev: np.ndarray, hysteresis: np.ndarray | float, dead_zone: float = 0.1) -> np.ndarray:
    """(B, n) weights that favour the bins on the side of the previous waypoint ``prev`` (B,) in [0, 1].

    The bins head is often bimodal, one mode at each border ("turn toward a target out of view" is clicked at
    either side), and a mode that flips between frames makes the worker turn left, right, left. Weighting the
    previous side by 1 + hysteresis means the other side must be that much more likely before the agent turns
    back; a previous waypoint within ``dead_zone`` of the centre favours no side.
    """
    centres = (np.arange(n, dtype=prev.dtype) + 0.5) / n
    side = np.sign(prev - 0.5) * (np.abs(prev - 0.5) > dead_zone)
    same = np.sign(centres[None] - 0.5) == side[:, None]
    h = np.asarray(hysteresis, dtype=prev.dtype).reshape(-1, 1)
    return 1.0 + h * same.astype(prev.dtype)


def _decode_axis(logits: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Most likely bin (after ``weights``, if any), refined by the probability-weighted mean over it and its
    neighbours -> [0, 1]. NumPy but for the softmax: on the agent's few bins torch's per-op dispatch costs more than
    the work; torch's softmax keeps the probabilities (and so the waypoints) bit for bit what they were."""
    n = logits.shape[1]
    p = torch.from_numpy(np.ascontiguousarray(logits)).softmax(1).numpy()
    k = (p if weights is None else p * weights).argmax(1)[:, None]
    idx = np.clip(k + np.arange(-1, 2)[None], 0, n - 1)  # (B, 3), edges repeat
    w = np.take_along_axis(p, idx, 1)
    w = np.where(np.concatenate([np.ones_like(k, dtype=bool), idx[:, 1:] != idx[:, :-1]], 1), w, 0)
    return ((w * (idx.astype(p.dtype) + 0.5)).sum(1) / np.maximum(w.sum(1), 1e-12)) / n


def decode_bins(logits: np.ndarray, nx: int, prev_x: np.ndarray | None = None,
                hysteresis: np.ndarray | float = 0.0, x_weights: np.ndarray | None = None) -> np.ndarray:
    """Waypoints (B, 2) in [0, 1] from the bins head's logits (B, nx + ny); with ``prev_x`` (B,) the x mode keeps to
    the previous side (side_weights; a previous x of 0.5 favours no side); ``x_weights`` (B, nx) also weight the x
    bins' choice."""
    logits = np.asarray(logits, dtype=np.float32)
    w = side_weights(nx, np.asarray(prev_x, dtype=np.float32), hysteresis) if prev_x is not None else None
    if x_weights is not None:
        w = x_weights if w is None else w * x_weights
    out = np.stack([_decode_axis(logits[:, :nx], w), _decode_axis(logits[:, nx:])], axis=1)
    return out.astype(np.float32, copy=False)


def _numpy(t: torch.Tensor | np.ndarray | float | None) -> np.ndarray | float | None:
    return t.detach().cpu().numpy() if isinstance(t, torch.Tensor) else t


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

    def decode(self, logits: torch.Tensor | np.ndarray, prev_x: torch.Tensor | np.ndarray | None = None,
               hysteresis: torch.Tensor | np.ndarray | float = 0.0,
               x_weights: torch.Tensor | np.ndarray | None = None) -> torch.Tensor:
        """Waypoints (B, 2) in [0, 1]; with ``prev_x`` (B,) the x mode keeps to the previous side (side_weights;
        a previous x of 0.5 favours no side); ``x_weights`` (B, nx) also weight the x bins' choice."""
        if self.head_kind == "regression":
            return torch.sigmoid(torch.as_tensor(logits))
        out = decode_bins(_numpy(logits), self.nx, _numpy(prev_x), _numpy(hysteresis),  # type: ignore[arg-type]
                          _numpy(x_weights))  # type: ignore[arg-type]
        return torch.from_numpy(out)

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

"""The learned goal matcher: a head over the SMoG encoder's features of (current view, goal view).

The paper recognises the goal with SuperGlue keypoints; its weights cannot be had here, and ORB on 120x90 views
of procedural textures does not separate near from far (REPORT.md). The encoder's latent space already knows
roughly where a view was taken (the plain cosine of two embeddings ranks views within 1 m of the goal above views
1.5-6 m away), so a small head over features the agent computes anyway sharpens that into three outputs:

- ``stop``: P(the goal pose is within 1 m and 30 deg of heading of the current pose); alpha_m applies to it;
- ``near``: P(the goal point is in line of sight within 3 m and inside the field of view); alpha_k applies;
- ``x``: where the goal point lies across the current image (normalised, 0 = left border), the waypoint that
  replaces WayNet's when ``near`` is confident, as the matched keypoints' mean does in the paper;
- ``range`` (heads trained since the homing rule; older heads have three outputs): the log of the distance (m) to
  the goal point when it is in sight, which with ``x`` places the goal in the agent's dead-reckoned frame
  (agent_worker.feudalnav.homing).

Per view the head reads the L2-normalised 128-d embedding, the last ResNet-18 feature map (C x 3 x 4 at 128x96)
and an 8 x 6 grid of depth. Per pair it compares them: embedding product and difference, cell-by-cell cosine of
the two feature maps (aligned views), each view's pooled feature against the other's cells (where in one view the
other is seen), and the two depth grids (how far the walls in sight are: what tells 1 m from 2 m facing the same
way). The goal's features are computed once per episode, the current view's come with the encoder's forward pass.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from agent_worker.nn.smog import Encoder

DEPTH_GRID = (8, 6)  # (W, H) cells of the depth summary
OUTPUTS = ("stop", "near", "x", "range")


@dataclass
class ViewFeatures:
    """What the head needs of one batch of views."""

    emb: torch.Tensor  # (B, 128), L2-normalised (the encoder's output)
    cells: torch.Tensor  # (B, C, K) feature-map cells, each L2-normalised over C
    pooled: torch.Tensor  # (B, C) mean of the map, L2-normalised
    depth: torch.Tensor  # (B, 48) depth / DEPTH_MAX_M, area-averaged

    def parts(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        return self.emb, self.cells, self.pooled, self.depth

    def index(self, idx: torch.Tensor) -> "ViewFeatures":
        return ViewFeatures(self.emb[idx], self.cells[idx], self.pooled[idx], self.depth[idx])

    @staticmethod
    def cat(parts: list["ViewFeatures"]) -> "ViewFeatures":
        return ViewFeatures(*(torch.cat([getattr(p, n) for p in parts]) for n in ("emb", "cells", "pooled", "depth")))


def encode_views(encoder: Encoder, rgbd: torch.Tensor) -> ViewFeatures:
    """(B, 4, H, W) RGB-D in [0, 1] (depth / DEPTH_MAX_M) -> the embedding and what the goal head reads."""
    b = encoder.backbone
    fmap = b.layers(b.stem(rgbd[:, :3]))
    emb = F.normalize(encoder.projection(b.pool(fmap).flatten(1)), dim=1)
    return view_features(emb, fmap, rgbd[:, 3])


def view_features(emb: torch.Tensor, fmap: torch.Tensor, depth: torch.Tensor) -> ViewFeatures:
    cells = F.normalize(fmap.flatten(2), dim=1)
    pooled = F.normalize(fmap.mean((2, 3)), dim=1)
    d = F.adaptive_avg_pool2d(depth[:, None].float(), (DEPTH_GRID[1], DEPTH_GRID[0])).flatten(1)
    return ViewFeatures(emb, cells, pooled, d)


PAIRINGS = ("basic", "cross")


def pair_features(cur: ViewFeatures, goal: ViewFeatures, pairing: str = "basic") -> torch.Tensor:
    """``basic``: per-cell and pooled comparisons; ``cross`` adds every current cell's cosine with every goal cell
    (K x K): where each part of the goal view appears in the current one, and so how much smaller it looks (the
    scale change between 1 m and 1.5 m from the goal pose that the aligned cells alone hardly show)."""
    ec, eg = cur.emb, goal.emb
    cos = (ec * eg).sum(1, keepdim=True)
    aligned = (cur.cells * goal.cells).sum(1)  # (B, K)
    goal_in_cur = (cur.cells * goal.pooled[:, :, None]).sum(1)
    cur_in_goal = (goal.cells * cur.pooled[:, :, None]).sum(1)
    parts = [ec * eg, (ec - eg).abs(), cos, aligned, goal_in_cur, cur_in_goal,
             cur.depth, goal.depth, cur.depth - goal.depth]
    if pairing == "cross":
        parts.append(torch.bmm(cur.cells.transpose(1, 2), goal.cells).flatten(1))  # (B, K * K)
    return torch.cat(parts, dim=1)


def pair_dim(emb_dim: int, cells: int, pairing: str = "basic") -> int:
    depth = DEPTH_GRID[0] * DEPTH_GRID[1]
    return 2 * emb_dim + 1 + 3 * cells + 3 * depth + (cells * cells if pairing == "cross" else 0)


class GoalNet(nn.Module):
    """Pair features -> (stop logit, near logit, x logit[, log range])."""

    def __init__(self, emb_dim: int = 128, cells: int = 12, hidden: int = 256, dropout: float = 0.1,
                 outputs: int = len(OUTPUTS), pairing: str = "basic") -> None:
        super().__init__()
        if outputs not in (3, len(OUTPUTS)):
            raise ValueError(f"a goal head has 3 (stop, near, x) or {len(OUTPUTS)} outputs {OUTPUTS}, got {outputs}")
        if pairing not in PAIRINGS:
            raise ValueError(f"pairing must be one of {PAIRINGS}, got {pairing!r}")
        self.emb_dim, self.cells, self.hidden, self.outputs, self.pairing = emb_dim, cells, hidden, outputs, pairing
        d = pair_dim(emb_dim, cells, pairing)
        self.net = nn.Sequential(
            nn.BatchNorm1d(d), nn.Linear(d, hidden), nn.ReLU(inplace=True), nn.Dropout(dropout),
            nn.Linear(hidden, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, outputs),
        )
        # more heads of the same shape over the same pair features (an ensemble: goal_matcher.json's "members");
        # the outputs are the mean of every head's
        self.members = nn.ModuleList()

    def forward(self, cur: ViewFeatures, goal: ViewFeatures) -> torch.Tensor:
        f = pair_features(cur, goal, self.pairing)
        out = self.net(f)
        if len(self.members):
            out = torch.stack([out, *(m(f) for m in self.members)]).mean(0)
        return out

    @staticmethod
    def decode(out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """-> P(stop), P(near), x in [0, 1], range to the goal point in m (NaN for a 3-output head)."""
        rng = torch.exp(out[:, 3].clamp(-3.0, 3.0)) if out.shape[1] > 3 else torch.full_like(out[:, 0], float("nan"))
        return torch.sigmoid(out[:, 0]), torch.sigmoid(out[:, 1]), torch.sigmoid(out[:, 2]), rng


# ---- the files of a trained goal matcher, beside the checkpoint it belongs to --------------------------------
GOAL_MATCHER_FILE = "goal_matcher.pt"
GOAL_MATCHER_CONFIG = "goal_matcher.json"


def _half(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {k: v.half() if v.is_floating_point() else v for k, v in state.items()}


def save_goal_matcher(net: GoalNet, out: Path, *, alpha_m: float, alpha_k: float, report: dict[str, Any]) -> None:
    """The head's weights and config into ``out``; an ensemble's members each into a file of their own beside it."""
    state = net.state_dict()
    torch.save(_half({k: v for k, v in state.items() if not k.startswith("members.")}), out / GOAL_MATCHER_FILE)
    members = [f"goal_matcher_m{n}.pt" for n in range(1, len(net.members) + 1)]
    for name, member in zip(members, net.members):
        torch.save(_half({f"net.{k}": v for k, v in member.state_dict().items()}), out / name)
    # members of an ensemble saved here before, which this head replaces: no config lists them, yet they would count
    # in the folder's digest (its ONNX cache key)
    for stale in out.glob("goal_matcher_m*.pt"):
        if re.fullmatch(r"goal_matcher_m\d+\.pt", stale.name) and stale.name not in members:
            stale.unlink()
    cfg = {"emb_dim": net.emb_dim, "cells": net.cells, "hidden": net.hidden, "outputs": net.outputs, "pairing": net.pairing,
           "alpha_m": alpha_m, "alpha_k": alpha_k, **({"members": members} if members else {}), "report": report}
    (out / GOAL_MATCHER_CONFIG).write_text(json.dumps(cfg, indent=1, default=float) + "\n")


def _load_state(net: GoalNet, w_path: Path) -> None:
    state = torch.load(w_path, map_location="cpu", weights_only=True)
    net.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in state.items()})


def load_goal_matcher(path: Path) -> tuple[GoalNet, dict[str, Any]]:
    """The head of ``path``; where its config lists "members" (weight files beside it, heads of the same shape
    trained apart), an ensemble that averages their outputs with the first head's."""
    cfg_path, w_path = path / GOAL_MATCHER_CONFIG, path / GOAL_MATCHER_FILE
    if not cfg_path.is_file() or not w_path.is_file():
        raise FileNotFoundError(f"{path} has no learned goal matcher ({GOAL_MATCHER_FILE}, {GOAL_MATCHER_CONFIG}): run "
                                f"`feudalnav train-goal --checkpoint {path} --views DIR`, or use matcher=orb")
    cfg = json.loads(cfg_path.read_text())
    try:
        net = GoalNet(int(cfg["emb_dim"]), int(cfg["cells"]), int(cfg["hidden"]), outputs=int(cfg.get("outputs", 3)),
                      pairing=str(cfg.get("pairing", "basic")))
        alpha = {"alpha_m": float(cfg["alpha_m"]), "alpha_k": float(cfg["alpha_k"])}
    except (KeyError, TypeError, ValueError) as err:
        raise ValueError(f"{cfg_path}: not a goal-matcher config ({err})") from None
    _load_state(net, w_path)
    members = cfg.get("members", [])
    if not isinstance(members, list) or not all(isinstance(m, str) and m and "/" not in m for m in members):
        raise ValueError(f"{cfg_path}: \"members\" must be a list of weight file names beside it, got {members!r}")
    for name in members:
        if not (path / name).is_file():
            raise FileNotFoundError(f"{cfg_path} lists the member {name}, which {path} does not have")
        member = GoalNet(net.emb_dim, net.cells, net.hidden, outputs=net.outputs, pairing=net.pairing)
        _load_state(member, path / name)
        net.members.append(member.net)
    net.eval()
    return net, alpha

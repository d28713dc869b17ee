"""SMoG (synchronous momentum grouping, Pang et al. 2022) with same-cluster positives, and an InfoNCE baseline.

A batch holds two views of each of B clusters: two different frames of the same keypoint cluster (not two
augmentations of one image). The online branch (backbone -> projection -> prediction) is trained to predict,
for view a, what the momentum branch (an EMA copy of backbone -> projection) says about view b:
- instance phase (first ``instance_epochs``): InfoNCE between online predictions and momentum keys, the other
  clusters of the batch being negatives;
- group phase: the momentum keys are assigned to their nearest group feature; the online prediction must
  classify into that group (softmax over group features / temperature); after each step the group features move
  towards the mean of their assigned keys by momentum (``group_momentum``), synchronously with learning. The
  groups start from k-means of the momentum keys seen so far (a memory bank), and are re-seeded from it every
  ``reset_every`` epochs, as in the paper's recipe.
The exported feature is the L2-normalised 128-d online projection.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from agent_worker.nn.resnet import ResNet18

FEATURE_DIM = 128


def _mlp(cin: int, hidden: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(cin, hidden), nn.BatchNorm1d(hidden), nn.ReLU(inplace=True), nn.Linear(hidden, cout))


class Encoder(nn.Module):
    """ResNet-18 + projection: images (B, C, H, W) -> L2-normalised (B, 128). What the agent runs."""

    def __init__(self, in_channels: int = 3, width: int = 64, dim: int = FEATURE_DIM) -> None:
        super().__init__()
        self.backbone = ResNet18(in_channels, 0, width)
        self.projection = _mlp(self.backbone.feature_dim, 2 * dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.normalize(self.projection(self.backbone(x)), dim=1)

    def raw(self, x: torch.Tensor) -> torch.Tensor:
        return self.projection(self.backbone(x))


@dataclass(frozen=True)
class SMoGConfig:
    n_groups: int = 64
    temperature: float = 0.1
    momentum: float = 0.99  # EMA of the momentum encoder
    group_momentum: float = 0.99
    instance_epochs: int = 1
    reset_every: int = 5  # epochs between k-means re-seeding of the groups
    bank_size: int = 4096


def info_nce(q: torch.Tensor, k: torch.Tensor, temperature: float) -> torch.Tensor:
    """q, k (B, D) normalised; row i of k is q_i's positive, the other rows its negatives."""
    logits = q @ k.t() / temperature
    return F.cross_entropy(logits, torch.arange(q.shape[0], device=q.device))


class SMoG(nn.Module):
    def __init__(self, encoder: Encoder, config: SMoGConfig = SMoGConfig()) -> None:
        super().__init__()
        self.config = config
        self.encoder = encoder
        dim = encoder.projection[-1].out_features
        self.prediction = _mlp(dim, 2 * dim, dim)
        self.momentum_encoder = copy.deepcopy(encoder)
        for p in self.momentum_encoder.parameters():
            p.requires_grad_(False)
        self.register_buffer("groups", F.normalize(torch.randn(config.n_groups, dim), dim=1))
        # fixed-size ring buffer (fixed so that checkpoints reload into a fresh model)
        self.register_buffer("bank", torch.zeros(config.bank_size, dim))
        self.register_buffer("bank_count", torch.zeros((), dtype=torch.long))
        self.groups_ready = False

    @torch.no_grad()
    def momentum_update(self) -> None:
        m = self.config.momentum
        for po, pm in zip(self.encoder.parameters(), self.momentum_encoder.parameters()):
            pm.mul_(m).add_(po.detach(), alpha=1 - m)
        for bo, bm in zip(self.encoder.buffers(), self.momentum_encoder.buffers()):
            bm.copy_(bo)

    @torch.no_grad()
    def _push_bank(self, k: torch.Tensor) -> None:
        k = k.detach()[: self.config.bank_size]
        self.bank.copy_(torch.roll(self.bank, k.shape[0], dims=0))
        self.bank[: k.shape[0]] = k
        self.bank_count.add_(k.shape[0]).clamp_(max=self.config.bank_size)

    @torch.no_grad()
    def reset_groups(self, seed: int = 0) -> None:
        """k-means of the memory bank seeds the group features (random features if the bank is too small)."""
        from sklearn.cluster import KMeans

        n = self.config.n_groups
        filled = int(self.bank_count)
        if filled < n:
            return
        km = KMeans(n_clusters=n, n_init=1, max_iter=50, random_state=seed).fit(self.bank[:filled].cpu().numpy())
        self.groups.copy_(F.normalize(torch.from_numpy(km.cluster_centers_.astype(np.float32)), dim=1))
        self.groups_ready = True

    def _predict(self, x: torch.Tensor) -> torch.Tensor:
        return F.normalize(self.prediction(self.encoder.raw(x)), dim=1)

    @torch.no_grad()
    def _keys(self, x: torch.Tensor) -> torch.Tensor:
        return F.normalize(self.momentum_encoder.raw(x), dim=1)

    def loss(self, view_a: torch.Tensor, view_b: torch.Tensor, group_phase: bool) -> torch.Tensor:
        """Symmetric loss on a batch of same-cluster pairs; updates the group features when in group phase."""
        qa, qb = self._predict(view_a), self._predict(view_b)
        ka, kb = self._keys(view_a), self._keys(view_b)
        self._push_bank(torch.cat([ka, kb]))
        t = self.config.temperature
        if not (group_phase and self.groups_ready):
            return 0.5 * (info_nce(qa, kb, t) + info_nce(qb, ka, t))
        with torch.no_grad():
            assign_a = (ka @ self.groups.t()).argmax(dim=1)
            assign_b = (kb @ self.groups.t()).argmax(dim=1)
        groups = self.groups.clone()
        loss = 0.5 * (F.cross_entropy(qa @ groups.t() / t, assign_b) + F.cross_entropy(qb @ groups.t() / t, assign_a))
        self._update_groups(torch.cat([ka, kb]), torch.cat([assign_a, assign_b]))
        return loss

    @torch.no_grad()
    def _update_groups(self, keys: torch.Tensor, assign: torch.Tensor) -> None:
        beta = self.config.group_momentum
        n = self.groups.shape[0]
        sums = torch.zeros_like(self.groups).index_add_(0, assign, keys)
        counts = torch.bincount(assign, minlength=n).float().unsqueeze(1)
        hit = counts.squeeze(1) > 0
        means = sums[hit] / counts[hit]
        self.groups[hit] = F.normalize(beta * self.groups[hit] + (1 - beta) * means, dim=1)


class Contrastive(nn.Module):
    """Plain InfoNCE (SimCLR-style, one encoder, both directions) with the same same-cluster positives."""

    def __init__(self, encoder: Encoder, temperature: float = 0.1) -> None:
        super().__init__()
        self.encoder = encoder
        self.temperature = temperature

    def loss(self, view_a: torch.Tensor, view_b: torch.Tensor, group_phase: bool = False) -> torch.Tensor:
        za, zb = self.encoder(view_a), self.encoder(view_b)
        z = torch.cat([za, zb])
        b = za.shape[0]
        logits = z @ z.t() / self.temperature
        logits.fill_diagonal_(float("-inf"))
        target = torch.cat([torch.arange(b, 2 * b), torch.arange(0, b)]).to(z.device)
        return F.cross_entropy(logits, target)

    def momentum_update(self) -> None:
        """No momentum branch: keeps the training loop uniform."""

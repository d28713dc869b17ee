"""Isomap 2-D embedding of the training features, and the two-layer ReLU MLP that imitates it.

Isomap gives different coordinates on every fit and cannot embed new points cheaply, so a small MLP learns
the map 128-d feature -> 2-D; at inference only the MLP runs. The 2-D targets are standardised (zero mean,
unit variance per axis over the training set) so the MPM can put a fixed scale on them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn


class Imitator(nn.Module):
    """128 -> hidden -> 2, ReLU between (the paper's two-layer MLP)."""

    def __init__(self, in_dim: int = 128, hidden: int = 256) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(in_dim, hidden), nn.ReLU(), nn.Linear(hidden, 2))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


@dataclass(frozen=True)
class IsomapFit:
    embedding: np.ndarray  # (N, 2) standardised coordinates of every input feature
    fit_indices: np.ndarray  # which inputs Isomap was fitted on (the rest were transformed)


def isomap_embed(features: np.ndarray, *, n_neighbors: int = 10, max_fit: int = 2500, seed: int = 0) -> IsomapFit:
    """Fit Isomap on at most ``max_fit`` features (its cost is quadratic) and transform the others in chunks."""
    from sklearn.manifold import Isomap

    n = len(features)
    if n < 4:
        raise ValueError(f"isomap needs at least 4 features, got {n}")
    rng = np.random.default_rng(seed)
    fit_idx = np.sort(rng.choice(n, size=min(n, max_fit), replace=False))
    iso = Isomap(n_neighbors=min(n_neighbors, len(fit_idx) - 1), n_components=2)
    emb = np.zeros((n, 2), dtype=np.float64)
    emb[fit_idx] = iso.fit_transform(features[fit_idx])
    rest = np.setdiff1d(np.arange(n), fit_idx)
    for s in range(0, len(rest), 4000):
        chunk = rest[s : s + 4000]
        emb[chunk] = iso.transform(features[chunk])
    emb = (emb - emb.mean(axis=0)) / (emb.std(axis=0) + 1e-8)
    return IsomapFit(emb.astype(np.float32), fit_idx)


def train_imitator(features: np.ndarray, targets: np.ndarray, *, epochs: int, batch_size: int = 32,
                   lr: float = 1e-3, hidden: int = 256, seed: int = 0) -> tuple[Imitator, list[float]]:
    """Returns the imitator and its mean MSE per epoch."""
    torch.manual_seed(seed)
    model = Imitator(features.shape[1], hidden)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    x = torch.from_numpy(features.astype(np.float32))
    y = torch.from_numpy(targets.astype(np.float32))
    losses: list[float] = []
    g = torch.Generator().manual_seed(seed)
    for _ in range(epochs):
        perm = torch.randperm(len(x), generator=g)
        total = 0.0
        for s in range(0, len(x), batch_size):
            idx = perm[s : s + batch_size]
            loss = nn.functional.mse_loss(model(x[idx]), y[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += loss.item() * len(idx)
        losses.append(total / len(x))
    return model.eval(), losses

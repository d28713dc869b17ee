"""FeudalNav's networks as functions of arrays, on the inference backend the agent chose (agent_worker.nn.backends):
one call per step batch for the view (encoder features and the isomap imitator's 2-D point), one for WayNet's
logits, one for the goal head, one for the classifier worker. What they compute is the torch modules' own; the
wrappers below only fuse and flatten them into the tensors an exported graph can take and give."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from agent_worker.nn.backends import Net, compile_net, export_key
from agent_worker.nn.checkpoints import feudalnav_digest
from agent_worker.nn.goalnet import GoalNet, ViewFeatures, encode_views
from agent_worker.nn.int8 import read_ranges
from agent_worker.nn.smog import Encoder
from agent_worker.nn.waynet import WayNet
from agent_worker.nn.worker import WorkerNet
from agent_worker.perception.isomap import Imitator

VIEW_OUTPUTS = ("emb", "cells", "pooled", "depth", "latent")


class ViewNet(nn.Module):
    """(B, 4, H, W) RGB-D -> the view's features (goalnet.ViewFeatures' four) and its imitator point (B, 2)."""

    def __init__(self, encoder: Encoder, imitator: Imitator) -> None:
        super().__init__()
        self.encoder, self.imitator = encoder, imitator

    def forward(self, rgbd: torch.Tensor) -> tuple[torch.Tensor, ...]:
        v = encode_views(self.encoder, rgbd)
        return v.emb, v.cells, v.pooled, v.depth, self.imitator(v.emb)


class WayNetLogits(nn.Module):
    def __init__(self, waynet: WayNet) -> None:
        super().__init__()
        self.waynet = waynet

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.waynet.logits(x)


class GoalHead(nn.Module):
    """The goal head over the current and the goal view's features, four tensors each."""

    def __init__(self, goal_net: GoalNet) -> None:
        super().__init__()
        self.goal_net = goal_net

    def forward(self, *t: torch.Tensor) -> torch.Tensor:
        return self.goal_net(ViewFeatures(*t[:4]), ViewFeatures(*t[4:]))


@dataclass(frozen=True)
class Networks:
    backend: str
    view: Net
    waynet: Net
    goal: Net | None
    worker: Net | None

    def views(self, rgbd: np.ndarray) -> tuple[ViewFeatures, np.ndarray]:
        """The features of a batch of views (as torch tensors, for the goal head's pairing) and their 2-D points."""
        emb, cells, pooled, depth, latent = self.view(rgbd)
        return ViewFeatures(*(torch.from_numpy(a) for a in (emb, cells, pooled, depth))), latent


def build_networks(encoder: Encoder, imitator: Imitator, waynet: WayNet, goal_net: GoalNet | None,
                   worker: WorkerNet | None, *, image_size: tuple[int, int], depth_grid: tuple[int, int],
                   weights: Path, variant: str, backend: str, threads: int = 0) -> Networks:
    """``weights``: the checkpoint folder, whose digest names the exports and whose int8 ranges onnx-int8 reads
    (neither is read for torch)."""
    w, h = image_size
    key = export_key(feudalnav_digest(str(weights)) or str(weights), variant, f"{w}x{h}", f"depth={depth_grid}") \
        if backend != "torch" else ""
    ranges = read_ranges(weights) if backend == "onnx-int8" else {}

    def net(module: nn.Module, examples: list[np.ndarray], name: str, outputs: tuple[str, ...]) -> Net:
        return compile_net(module.eval(), examples, backend=backend, key=key, name=name, outputs=outputs, threads=threads,
                           int8_ranges=ranges.get(name))

    rgbd = np.zeros((1, 4, h, w), np.float32)
    view = net(ViewNet(encoder, imitator), [rgbd], "view", VIEW_OUTPUTS)
    way_in = np.zeros((1, waynet.backbone.in_channels, h, w), np.float32)
    way = net(WayNetLogits(waynet), [way_in], f"waynet_{variant}", ("logits",))
    goal = None
    if goal_net is not None:
        feats = _example_features(encoder, rgbd)
        goal = net(GoalHead(goal_net), feats + feats, "goal_head", ("out",))
    work = None
    if worker is not None:
        work = net(worker, [np.zeros((1, depth_grid[1], depth_grid[0]), np.float32), np.full((1, 2), 0.5, np.float32)],
                   "worker", ("logits",))
    return Networks(backend, view, way, goal, work)


def _example_features(encoder: Encoder, rgbd: np.ndarray) -> list[np.ndarray]:
    """Goal-head inputs of the right shapes: the encoder's features of ``rgbd``."""
    with torch.no_grad():
        v = encode_views(encoder, torch.from_numpy(rgbd))
    return [t.numpy() for t in (v.emb, v.cells, v.pooled, v.depth)]

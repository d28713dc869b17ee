"""What a training run is configured by and what it records: presets and the resumable state.

A small module of its own (no torch, no trainer) so that the report (agent_worker/training/report.py) can use it
without importing the trainer. The manifest of exported weights is agent_worker/nn/manifest.py (the agent reads it).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from agent_worker.perception.mpm import MpmConfig

WORK = "_work"
# stages whose state format changed with FORMAT_VERSION 2; their markers and checkpoints carry the version so that
# --resume of a run begun by older code redoes exactly these (the earlier stages' state is unchanged)
STAGE_VERSION = 2


def versioned(stage: str) -> str:
    return f"{stage}_v{STAGE_VERSION}"


@dataclass(frozen=True)
class Preset:
    name: str
    image_size: tuple[int, int]  # (W, H) every network sees
    width: int  # ResNet-18 first-stage channels (64 = the paper's)
    frame_stride: int  # keep every k-th frame of each trajectory
    max_train_frames: int
    max_val_frames: int
    match_side: int  # matcher's longest image side
    calib_pairs: int
    smog_epochs: int
    smog_batch: int
    contrastive_epochs: int
    n_groups: int
    lr: float
    isomap_max_fit: int
    imitator_epochs: int
    waynet_variants: tuple[str, ...]
    waynet_epochs: int
    waynet_batch: int
    worker_epochs: int
    worker_batch: int
    mpm: MpmConfig = field(default_factory=MpmConfig)
    depth_grid: tuple[int, int] = (16, 12)
    figure5_pairs: int = 3000
    # torch threads; 0 = torch's default. OpenMP threads spin-wait, so on a shared or busy CPU one thread can
    # be many times faster than two
    threads: int = 0
    # epochs of the ablation WayNets (every variant after the first); None = waynet_epochs
    waynet_ablation_epochs: int | None = None
    waynet_head: str = "bins"  # bins | regression (agent_worker.nn.waynet)
    waynet_lr: float = 1e-3  # peak of the one-cycle schedule (warm-up then cosine decay)
    waynet_flip: bool = True  # mirror half of each batch (image, depth, MPM crop, click x)
    worker_lr: float = 3e-3  # peak of the one-cycle schedule
    worker_min_steps: int = 4000  # the worker is cheap: at least this many optimiser steps whatever worker_epochs
    goal_epochs: int = 12  # the learned goal matcher's head (agent_worker.training.goal)
    # the behaviour-cloning baseline (agent_worker.training.bc, stage ``bc``): its own frames, every bc_stride-th step
    # of the first bc_max_frames_per_traj of each trajectory, at bc_image_size; GRU windows of bc_seq_len steps
    bc_input: str = "concat"  # concat | siamese (agent_worker.nn.bcnet); concat: bench/bc_input.py compares them
    bc_image_size: tuple[int, int] = (64, 48)
    bc_width: int = 32
    bc_hidden: int = 256
    bc_stride: int = 1
    bc_max_frames_per_traj: int = 240
    bc_seq_len: int = 32
    bc_batch: int = 8  # windows per optimiser step
    bc_epochs: int = 6
    bc_lr: float = 1e-3  # peak of the one-cycle schedule


PRESETS: dict[str, Preset] = {
    # CI: seconds per stage on the synthetic fixture
    "tiny": Preset(
        name="tiny", image_size=(64, 48), width=8, frame_stride=1, max_train_frames=400, max_val_frames=200,
        match_side=320, calib_pairs=400, smog_epochs=2, smog_batch=16, contrastive_epochs=2, n_groups=16, lr=1e-3,
        isomap_max_fit=400, imitator_epochs=60, waynet_variants=("rgbd_mpm",), waynet_epochs=2, waynet_batch=16,
        worker_epochs=15, worker_batch=64, mpm=MpmConfig(grid=128, crop=24, px_per_unit=16.0), threads=1,
        worker_min_steps=100, goal_epochs=2, bc_width=8, bc_hidden=32, bc_seq_len=8, bc_batch=4, bc_epochs=2,
    ),
    # default weights: sized for the 2-hour training budget on 2 CPU cores (the report gives each stage's time)
    "full": Preset(
        name="full", image_size=(128, 96), width=32, frame_stride=3, max_train_frames=12000, max_val_frames=2500,
        match_side=320, calib_pairs=4000, smog_epochs=8, smog_batch=16, contrastive_epochs=4, n_groups=128, lr=3e-4,
        isomap_max_fit=2500, imitator_epochs=300,
        waynet_variants=("rgbd_mpm", "rgbd_nompm", "rgb_mpm", "3rgbd_mpm", "rgb_nompm", "3rgbd_nompm"), waynet_epochs=6, waynet_batch=16,
        worker_epochs=10, worker_batch=128, waynet_ablation_epochs=3,
    ),
}


class TimeBudgetExceeded(RuntimeError):
    """Training stopped at a checkpoint because --max-minutes ran out; rerun with --resume to continue."""


@dataclass
class TrainState:
    preset: str
    done: list[str] = field(default_factory=list)
    seconds: dict[str, float] = field(default_factory=dict)
    metrics: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def load(cls, path: Path) -> TrainState:
        return cls(**json.loads(path.read_text()))

    def save(self, path: Path) -> None:
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(asdict(self), indent=1, default=float))
        tmp.replace(path)

"""The networks and settings of one checkpoint folder, loaded once and shared by every agent built from it."""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import torch

from agent_worker.feudalnav.networks import Networks, build_networks
from agent_worker.nn.goalnet import GoalNet, load_goal_matcher
from agent_worker.nn.manifest import MANIFEST, WeightsManifest
from agent_worker.nn.smog import Encoder
from agent_worker.nn.waynet import X_BINS, Y_BINS, WayNet, WayNetVariant
from agent_worker.nn.worker import WorkerNet
from agent_worker.perception.isomap import Imitator
from agent_worker.perception.matching import Calibration
from agent_worker.perception.mpm import MpmConfig
from services.agent_options import DEFAULT_BACKEND


@dataclass
class Models:
    """Networks and settings loaded from one checkpoint folder (shared across agents)."""

    path: Path
    manifest: WeightsManifest
    encoder: Encoder
    imitator: Imitator
    waynet: WayNet
    worker: WorkerNet | None
    calibration: Calibration
    nets: Networks  # the networks above on the chosen backend (feudalnav.networks): what the agent runs
    goal_net: GoalNet | None = None
    goal_alpha: dict[str, float] = field(default_factory=dict)  # thresholds stored with the goal matcher

    @property
    def image_size(self) -> tuple[int, int]:
        return self.manifest.image_size

    @property
    def mpm_config(self) -> MpmConfig:
        return self.manifest.mpm


def load_state(model: torch.nn.Module, path: Path) -> None:
    if not path.is_file():
        raise FileNotFoundError(f"{path} is missing: the checkpoint is incomplete, rerun `feudalnav train`")
    state = torch.load(path, map_location="cpu", weights_only=True)
    model.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in state.items()})
    model.eval()
    # inference only: torch 2.13's CPU max pooling and convolutions are slower on NCHW than on channels-last
    model.to(memory_format=torch.channels_last)


@lru_cache(maxsize=8)
def load_models(path: Path, variant_name: str, need_worker: bool, need_goal_net: bool = False, backend: str = DEFAULT_BACKEND,
                threads: int = 0) -> Models:
    manifest_path = path / MANIFEST
    if not manifest_path.is_file():
        raise FileNotFoundError(
            f"no FeudalNav weights at {path} (missing {MANIFEST}): run `feudalnav train --preset full "
            f"--demos DIR --out {path}` first, or pass checkpoint=<folder written by feudalnav train>"
        )
    manifest = WeightsManifest.load(manifest_path)
    if variant_name not in manifest.waynet_variants:
        raise ValueError(f"checkpoint {path} has no WayNet variant {variant_name!r}; it holds "
                         f"{list(manifest.waynet_variants)} (train a preset that includes it)")
    enc = Encoder(3, manifest.width)
    load_state(enc, path / "encoder.pt")
    imitator = Imitator(128, manifest.imitator_hidden)
    load_state(imitator, path / "imitator.pt")
    # format 1 checkpoints (no "waynet_head"/"worker_waypoint"): regression WayNet, worker waypoint - 0.5
    head = manifest.waynet_head
    waynet = WayNet(WayNetVariant.from_name(variant_name), manifest.width, head=head["kind"], image_size=manifest.image_size,
                    nx=int(head.get("x_bins", X_BINS)), ny=int(head.get("y_bins", Y_BINS)))
    load_state(waynet, path / f"waynet_{variant_name}.pt")
    worker = None
    if need_worker:
        worker = WorkerNet(manifest.depth_grid, waypoint_scale=manifest.worker_waypoint)
        load_state(worker, path / "worker.pt")
    cal_path = path / "matcher_calibration.json"
    cal = Calibration.load(cal_path) if cal_path.is_file() else Calibration()
    goal_net, goal_alpha = load_goal_matcher(path) if need_goal_net else (None, {})
    nets = build_networks(enc, imitator, waynet, goal_net, worker, image_size=manifest.image_size,
                          depth_grid=manifest.depth_grid, weights=path, variant=variant_name, backend=backend,
                          threads=threads)
    return Models(path, manifest, enc, imitator, waynet, worker, cal, nets, goal_net, goal_alpha)

"""`feudalnav train`: demonstrations (LAVN layout) -> every FeudalNav network, resumable stage by stage.

Stages, each marked done in ``<out>/_work/state.json`` (epoch loops also checkpoint after every epoch):
  index      read the demonstrations, split environments into train/val, decode frames at the preset size
  clusters   ORB features, matcher calibration against true locations, per-environment clusters (alpha_c)
  smog       SMoG on same-cluster pairs; then the plain contrastive baseline (stage ``contrastive``)
  features   128-d features of every frame; isomap of the train features; the imitator; Figure-5 evaluation
  mpm        memory proxy map crops along every trajectory (imitator positions, in demonstration order)
  waynet_*   one stage per WayNet variant of the preset
  worker     the low-level classifier (human actions from depth + the human click, teacher-forced)
  goal_matcher  the learned goal head on demonstration frames
  bc         the behaviour-cloning baseline (ResNet-18 + GRU, its own frames; agent_worker/training/bc.py), bc.pt + bc.json
  export     fp16 weights, manifest.json, matcher calibration, REPORT.md and plots into ``<out>``

The WayNet, worker and export stages carry a version (``STAGE_VERSION``) in their stage names and checkpoint file
names: a run started by older code resumes into the current ones, redoing only those stages.

The stages live in four modules (agent_worker/training/base.py: state, bookkeeping, index; train_encoders.py:
clusters, encoders, features, Figure 5, MPM; train_policy.py: WayNet, worker, goal matcher; train_bc.py: the BC
baseline) joined by Trainer;
presets, the state and the weights manifest in agent_worker/training/config.py.
"""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import torch

from agent_worker.nn.goalnet import GOAL_MATCHER_CONFIG, GOAL_MATCHER_FILE
from agent_worker.perception.isomap import Imitator
from agent_worker.perception.matching import Calibration
from agent_worker.nn.waynet import X_BINS, Y_BINS, WayNetVariant
from agent_worker.nn.manifest import FORMAT_VERSION, MANIFEST, WeightsManifest
from agent_worker.nn.worker import WorkerNet
from agent_worker.training.report import write_bc_section, write_report, write_waynet_added_section
from agent_worker.training.base import fp16_state, seed_all
from agent_worker.training.bc import BcStages
from agent_worker.training.config import PRESETS, STAGE_VERSION, WORK, Preset, TimeBudgetExceeded, TrainState, versioned
from agent_worker.training.encoders import EncoderStages
from agent_worker.training.policy import PolicyStages


ONLY_STAGES = ("bc", "waynet")  # stages `feudalnav train --only` runs into an existing checkpoint


class Trainer(EncoderStages, PolicyStages, BcStages):
    """Every stage of a training run, in order, each resumable (agent_worker.training.base.TrainerBase)."""

    def run(self, only: str | None = None) -> Path:
        """Every stage; ``only="bc"``: the index and the BC baseline alone, added to the checkpoint already in
        ``out`` (its FeudalNav weights and REPORT.md kept; REPORT.md gains or renews its BC section);
        ``only="waynet"``: add_waynet_variants."""
        seed_all(self.seed)
        self._drop_superseded()
        if only is not None:
            if only not in ONLY_STAGES:
                raise ValueError(f"--only: unknown stage {only!r}, expected one of {ONLY_STAGES}")
            if only == "waynet":
                return self.add_waynet_variants()
            self._stage("index", self.stage_index)
            self._stage("bc", self.stage_bc)
            write_bc_section(self.out / "REPORT.md", self.state.metrics.get("bc", {}))
            return self.out
        self._stage("index", self.stage_index)
        self._stage("clusters", self.stage_clusters)
        self._stage("smog", lambda: self.stage_encoder("smog"))
        self._stage("contrastive", lambda: self.stage_encoder("contrastive"))
        self._stage("features", self.stage_features)
        self._stage(versioned("figure5"), self.stage_figure5)
        self._stage("mpm", self.stage_mpm)
        for v in self.p.waynet_variants:
            self._stage(versioned(f"waynet_{v}"), lambda v=v: self.stage_waynet(WayNetVariant.from_name(v)))
        self._stage(versioned("worker"), self.stage_worker)
        self._stage("goal_matcher", self.stage_goal_matcher)
        self._stage("bc", self.stage_bc)
        self._stage(versioned("export"), self.stage_export)
        return self.out

    def add_waynet_variants(self) -> Path:
        """``only="waynet"``: the preset's no-MPM WayNet variants that the checkpoint in ``out`` lacks, trained from
        the index alone and added to it (weights, manifest, a REPORT.md section); its other weights are kept. MPM
        variants need the memory proxy map of a full run, so a missing one is an error."""
        manifest = WeightsManifest.load(self.out / MANIFEST)
        if (manifest.preset, manifest.image_size) != (self.p.name, self.p.image_size):
            raise ValueError(f"--only waynet: the checkpoint in {self.out} is of preset {manifest.preset!r} at "
                             f"{manifest.image_size}, not {self.p.name!r} at {self.p.image_size}: give its --preset")
        missing = [v for v in self.p.waynet_variants if v not in manifest.waynet_variants]
        need_map = [v for v in missing if WayNetVariant.from_name(v).mpm]
        if need_map:
            raise ValueError(f"--only waynet trains no-MPM variants; the checkpoint lacks {need_map}, which read the "
                             "memory proxy map: train the whole preset (without --only) for those")
        self._stage("index", self.stage_index)
        for v in missing:
            self._stage(versioned(f"waynet_{v}"), lambda v=v: self.stage_waynet(WayNetVariant.from_name(v)))
            self._export_waynet(v)
        if missing:
            manifest = dataclasses.replace(manifest, waynet_variants=(*manifest.waynet_variants, *missing))
            manifest.save(self.out / MANIFEST)
        wn = self.state.metrics.get("waynet", {})
        write_waynet_added_section(self.out / "REPORT.md", wn, {v: self.state.seconds.get(versioned(f"waynet_{v}"))
                                                                 for v in wn})
        return self.out

    def _export_waynet(self, v: str) -> None:
        net = self._new_waynet(WayNetVariant.from_name(v))
        net.load_state_dict(torch.load(self.work / f"{versioned('waynet_' + v)}.pt"))
        torch.save(fp16_state(net), self.out / f"waynet_{v}.pt")

    def stage_export(self) -> None:
        p = self.p
        enc = self._new_encoder()
        enc.load_state_dict(torch.load(self.work / "smog_encoder.pt"))
        torch.save(fp16_state(enc), self.out / "encoder.pt")
        imitator = Imitator()
        imitator.load_state_dict(torch.load(self.work / "imitator.pt"))
        torch.save(fp16_state(imitator), self.out / "imitator.pt")
        for v in p.waynet_variants:
            self._export_waynet(v)
        worker = WorkerNet(p.depth_grid)
        worker.load_state_dict(torch.load(self.work / f"{versioned('worker')}.pt"))
        torch.save(fp16_state(worker), self.out / "worker.pt")
        cal = Calibration.load(self.work / "matcher_calibration.json")
        cal.save(self.out / "matcher_calibration.json")
        for name in (GOAL_MATCHER_FILE, GOAL_MATCHER_CONFIG):
            shutil.copyfile(self.work / name, self.out / name)
        WeightsManifest(
            format_version=FORMAT_VERSION, preset=p.name, image_size=p.image_size, width=p.width,
            match_side=p.match_side, mpm=p.mpm, depth_grid=p.depth_grid, waynet_variants=p.waynet_variants,
            imitator_hidden=imitator.net[0].out_features, frame_stride=p.frame_stride, seed=self.seed,
            waynet_head={"kind": p.waynet_head, "x_bins": X_BINS, "y_bins": Y_BINS}, worker_waypoint="pm1",
        ).save(self.out / MANIFEST)
        write_report(self.out, p, self.state)
        self.state.metrics["weights_mb"] = sum(f.stat().st_size for f in self.out.glob("*.pt")) / 2**20


def train(preset: str, demos: Path, out: Path, *, resume: bool = False, seed: int = 0,
          max_minutes: float | None = None, progress: bool = True, threads: int | None = None,
          only: str | None = None) -> Path:
    """Run (or continue) every stage, or ``only`` one (Trainer.run); returns the output folder that
    make_agent(checkpoint=...) loads."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}: expected one of {sorted(PRESETS)}")
    if only is not None and not (Path(out) / MANIFEST).is_file():
        raise FileNotFoundError(f"--only {only} adds to a trained checkpoint, and {out} has no {MANIFEST}: train it "
                                "first (without --only) or copy one there")
    t = Trainer(PRESETS[preset], demos, out, resume=resume, seed=seed, max_minutes=max_minutes, progress=progress,
                threads=threads)
    return t.run(only)


__all__ = ["FORMAT_VERSION", "MANIFEST", "ONLY_STAGES", "PRESETS", "STAGE_VERSION", "WORK", "Preset", "TimeBudgetExceeded", "TrainState",
           "Trainer", "WeightsManifest", "train", "versioned"]

"""`feudalnav train`: demonstrations (LAVN layout) -> every FeudalNav network, resumable stage by stage.

Stages, each marked done in ``<out>/_work/state.json`` (epoch loops also checkpoint after every epoch):
  index      read the demonstrations, split environments into train/val, decode frames at the preset size
  clusters   ORB features, matcher calibration against true locations, per-environment clusters (alpha_c)
  smog       SMoG on same-cluster pairs; then the plain contrastive baseline (stage ``contrastive``)
  features   128-d features of every frame; isomap of the train features; the imitator; Figure-5 evaluation
  mpm        memory proxy map crops along every trajectory (imitator positions, in demonstration order)
  waynet_*   one stage per WayNet variant of the preset
  worker     the low-level classifier (human actions from depth + the human click, teacher-forced)
  export     fp16 weights, manifest.json, matcher calibration, REPORT.md and plots into ``<out>``

The WayNet, worker and export stages carry a version (``STAGE_VERSION``) in their stage names and checkpoint file
names: a run started by older code resumes into the current ones, redoing only those stages.
"""

from __future__ import annotations

import json
import logging
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from agent_worker.clusters import (
    ALPHA_C,
    CLUSTER_MAX_YAW_DEG,
    CLUSTER_RADIUS_M,
    CLUSTER_SHORTLIST,
    build_clusters,
    thumbnail_descriptor,
)
from agent_worker.det import det_action
from agent_worker.goal_training import GOAL_MATCHER_CONFIG, GOAL_MATCHER_FILE
from agent_worker.isomap import Imitator, isomap_embed, train_imitator
from agent_worker.lavn import Frame, FrameCache, FrameRef, Trajectory, read_demonstrations, split_envs
from agent_worker.matching import Calibration, Matcher, fit_calibration, sample_calibration_pairs
from agent_worker.mpm import MemoryProxyMap, MpmConfig
from agent_worker.nn.smog import Contrastive, Encoder, SMoG, SMoGConfig
from agent_worker.nn.waynet import X_BINS, Y_BINS, WayNet, WayNetVariant
from agent_worker.nn.worker import WorkerNet, action_to_class
from services.nav_types import DEPTH_MAX_M

log = logging.getLogger(__name__)

MANIFEST = "manifest.json"
# 2: WayNet bins head over the flattened last feature map (manifest "waynet_head"), worker waypoint in [-1, 1]
FORMAT_VERSION = 2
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
    # be many times faster than two (measured here: 1.8 s vs 13 s per WayNet step under load)
    threads: int = 0
    # epochs of the ablation WayNets (every variant after the first); None = waynet_epochs
    waynet_ablation_epochs: int | None = None
    waynet_head: str = "bins"  # bins | regression (agent_worker.nn.waynet)
    waynet_lr: float = 1e-3  # peak of the one-cycle schedule (warm-up then cosine decay)
    waynet_flip: bool = True  # mirror half of each batch (image, depth, MPM crop, click x)
    worker_lr: float = 3e-3  # peak of the one-cycle schedule
    worker_min_steps: int = 4000  # the worker is cheap: at least this many optimiser steps whatever worker_epochs
    goal_epochs: int = 12  # the learned goal matcher's head (agent_worker.goal_training)


PRESETS: dict[str, Preset] = {
    # CI: seconds per stage on the synthetic fixture
    "tiny": Preset("tiny", (64, 48), 8, 1, 400, 200, 320, 400, 2, 16, 2, 16, 1e-3, 400, 60,
                   ("rgbd_mpm",), 2, 16, 15, 64, mpm=MpmConfig(grid=128, crop=24, px_per_unit=16.0), threads=1,
                   worker_min_steps=100, goal_epochs=2),
    # default weights: sized for about 1.5 h on 2 CPU cores (see the report for measured stage times)
    "full": Preset("full", (128, 96), 32, 3, 12000, 2500, 320, 4000, 8, 16, 4, 128, 3e-4, 2500, 300,
                   ("rgbd_mpm", "rgbd_nompm", "rgb_mpm", "3rgbd_mpm"), 6, 16, 10, 128,
                   waynet_ablation_epochs=3),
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
    def load(cls, path: Path) -> "TrainState":
        return cls(**json.loads(path.read_text()))

    def save(self, path: Path) -> None:
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(asdict(self), indent=1, default=float))
        tmp.replace(path)


@dataclass
class Data:
    """What every stage after ``index`` works on."""

    trajectories: list[Trajectory]
    train_envs: list[str]
    val_envs: list[str]
    cache: FrameCache  # train frames first, then val frames, each in trajectory order
    is_val: np.ndarray  # (N,) bool

    def traj_name(self, k: int) -> str:
        return self.trajectories[self.cache.refs[k].traj].name

    def env(self, k: int) -> str:
        return self.trajectories[self.cache.refs[k].traj].env_name

    def frame(self, k: int) -> Frame:
        r = self.cache.refs[k]
        return self.trajectories[r.traj].frames[r.frame]


def _select(trajs: Sequence[Trajectory], idx: Sequence[int], stride: int, cap: int) -> list[FrameRef]:
    refs = [FrameRef(i, j) for i in idx for j in range(0, len(trajs[i].frames), stride)]
    if len(refs) > cap:  # thin evenly rather than dropping whole trajectories
        keep = np.linspace(0, len(refs) - 1, cap).round().astype(int)
        refs = [refs[k] for k in np.unique(keep)]
    return refs


def _seed_all(seed: int) -> None:
    torch.manual_seed(seed)
    np.random.seed(seed)


def _fp16_state(model: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: (v.half() if v.is_floating_point() else v) for k, v in model.state_dict().items()}


class Trainer:
    def __init__(self, preset: Preset, demos: Path, out: Path, *, resume: bool = False, seed: int = 0,
                 max_minutes: float | None = None, progress: bool = True, threads: int | None = None) -> None:
        self.p, self.demos, self.out, self.seed = preset, Path(demos), Path(out), seed
        self.work = self.out / WORK
        self.work.mkdir(parents=True, exist_ok=True)
        self.state_path = self.work / "state.json"
        self.progress = progress
        self.deadline = None if max_minutes is None else time.monotonic() + 60 * max_minutes
        if resume and self.state_path.is_file():
            self.state = TrainState.load(self.state_path)
            if self.state.preset != preset.name:
                raise ValueError(f"{self.state_path}: was trained with preset {self.state.preset!r}, "
                                 f"not {preset.name!r}; use another --out or drop --resume")
        else:
            for f in self.work.glob("*"):
                f.unlink()
            self.state = TrainState(preset.name)
        self.data: Data | None = None
        n_threads = preset.threads if threads is None else threads
        if n_threads > 0:
            torch.set_num_threads(n_threads)

    # ---- bookkeeping -------------------------------------------------------------------------------------
    def _check_time(self) -> None:
        if self.deadline is not None and time.monotonic() > self.deadline:
            self.state.save(self.state_path)
            raise TimeBudgetExceeded(f"time budget reached; continue with --resume (done: {self.state.done})")

    def _stage(self, name: str, fn: Callable[[], None]) -> None:
        if name in self.state.done:
            return
        self._check_time()
        t0 = time.monotonic()
        log.info("stage %s", name)
        fn()
        self.state.seconds[name] = self.state.seconds.get(name, 0.0) + time.monotonic() - t0
        self.state.done.append(name)
        self.state.save(self.state_path)

    def _drop_superseded(self) -> None:
        """Forget the markers (and times) of WayNet/worker/export stages done by older code: they are redone."""
        current = {versioned(f"waynet_{v}") for v in self.p.waynet_variants} | {versioned("worker"), versioned("export")}
        stale = [n for n in self.state.done if (n.startswith("waynet_") or n.startswith("worker") or
                                                n.startswith("export")) and n not in current]
        if not stale:
            return
        log.info("redoing stages from an older format: %s", stale)
        superseded = self.state.metrics.setdefault("superseded_stage_seconds", {})
        for n in stale:
            self.state.done.remove(n)
            superseded[n] = self.state.seconds.pop(n, 0.0)
        self.state.save(self.state_path)

    def run(self) -> Path:
        _seed_all(self.seed)
        self._drop_superseded()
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
        self._stage(versioned("export"), self.stage_export)
        return self.out

    # ---- data -------------------------------------------------------------------------------------------
    def stage_index(self) -> None:
        trajs = read_demonstrations(self.demos)
        train_envs, val_envs = split_envs(trajs)
        tr_idx = [i for i, t in enumerate(trajs) if t.env_name in train_envs]
        va_idx = [i for i, t in enumerate(trajs) if t.env_name in val_envs]
        tr = _select(trajs, tr_idx, self.p.frame_stride, self.p.max_train_frames)
        va = _select(trajs, va_idx, self.p.frame_stride, self.p.max_val_frames)
        cache = FrameCache.decode(trajs, tr + va, self.p.image_size, progress=self.progress)
        cache.save(self.work / "frames.npz")
        (self.work / "split.json").write_text(json.dumps({"train": train_envs, "val": val_envs, "n_train": len(tr)}))
        self.state.metrics["data"] = {"trajectories": len(trajs), "frames_total": sum(len(t.frames) for t in trajs),
                                      "train_envs": len(train_envs), "val_envs": len(val_envs),
                                      "train_frames_used": len(tr), "val_frames_used": len(va)}

    def _data(self) -> Data:
        if self.data is None:
            trajs = read_demonstrations(self.demos)
            split = json.loads((self.work / "split.json").read_text())
            cache = FrameCache.load(self.work / "frames.npz")
            is_val = np.zeros(len(cache), bool)
            is_val[split["n_train"] :] = True
            self.data = Data(trajs, split["train"], split["val"], cache, is_val)
        return self.data

    # ---- clusters ---------------------------------------------------------------------------------------
    def stage_clusters(self) -> None:
        d = self._data()
        matcher = Matcher(max_side=self.p.match_side)
        train = np.flatnonzero(~d.is_val)
        feats, thumbs = [], []
        for k in tqdm(train, desc="keypoints", disable=not self.progress, leave=False):
            rgb = d.frame(int(k)).load_rgb()
            feats.append(matcher.features(rgb))
            thumbs.append(thumbnail_descriptor(rgb))
        locs = np.asarray([d.frame(int(k)).location for k in train])
        yaws = np.asarray([d.frame(int(k)).yaw for k in train])
        traj_ids = [d.cache.refs[int(k)].traj for k in train]
        # one sample of matched pairs, two fits: the 1 m / 45 deg confidence of goal matching and stopping
        # (alpha_k, alpha_m), and the looser one whose alpha_c gives clusters of the paper's size
        cal, cluster_cal, table, cluster_table = Calibration(), Calibration(), [], []
        try:
            pairs = sample_calibration_pairs(feats, locs, yaws, traj_ids, matcher, n_pairs=self.p.calib_pairs,
                                             seed=self.seed)
            rep = fit_calibration(pairs)
            crep = fit_calibration(pairs, radius_m=CLUSTER_RADIUS_M, max_yaw_deg=CLUSTER_MAX_YAW_DEG)
            cal, table, cluster_cal, cluster_table = rep.calibration, rep.table, crep.calibration, crep.table
        except ValueError as err:  # too little data to fit: keep the documented defaults
            log.warning("matcher calibration skipped: %s", err)
        cal.save(self.work / "matcher_calibration.json")
        cluster_cal.save(self.work / "cluster_calibration.json")
        cmatcher = Matcher(cluster_cal, max_side=self.p.match_side)
        with tqdm(total=len(train), desc="clusters", disable=not self.progress, leave=False) as bar:
            res = build_clusters(feats, [d.env(int(k)) for k in train], [d.traj_name(int(k)) for k in train],
                                 cmatcher, alpha_c=ALPHA_C, descriptors=np.stack(thumbs),
                                 shortlist=CLUSTER_SHORTLIST, progress=bar.update)
        np.save(self.work / "clusters.npy", res.labels)
        self.state.metrics["matcher"] = {"calibration": asdict(cal), "distance_table": table,
                                         "cluster_calibration": asdict(cluster_cal),
                                         "cluster_distance_table": cluster_table}
        sizes = np.bincount(res.labels)
        self.state.metrics["clusters"] = {**res.summary(), "per_trajectory": res.per_trajectory,
                                          "alpha_c": ALPHA_C, "shortlist": CLUSTER_SHORTLIST,
                                          "frames_in_multi_member_clusters": float((sizes[res.labels] >= 2).mean())}

    # ---- encoders ---------------------------------------------------------------------------------------
    def _pairs(self, labels: np.ndarray, rng: np.random.Generator, batch: int) -> list[tuple[np.ndarray, np.ndarray]]:
        """An epoch of batches: each batch takes two different frames from each of ``batch`` distinct clusters."""
        members = [np.flatnonzero(labels == c) for c in range(int(labels.max()) + 1)]
        multi = [m for m in members if len(m) >= 2]
        pool = multi if len(multi) >= 2 else [m for m in members if len(m)]
        n_batches = max(1, len(labels) // (2 * batch))
        out = []
        for _ in range(n_batches):
            cs = rng.choice(len(pool), size=min(batch, len(pool)), replace=False)
            a, b = [], []
            for c in cs:
                m = pool[c]
                i, j = rng.choice(len(m), size=2, replace=len(m) < 2)
                a.append(m[i])
                b.append(m[j])
            out.append((np.asarray(a), np.asarray(b)))
        return out

    def _images(self, idx: np.ndarray) -> torch.Tensor:
        d = self._data()
        return torch.from_numpy(d.cache.rgb[idx].astype(np.float32) / 255.0)

    def _new_encoder(self) -> Encoder:
        torch.manual_seed(self.seed)
        return Encoder(3, self.p.width)

    def stage_encoder(self, kind: str) -> None:
        labels = np.load(self.work / "clusters.npy")
        enc = self._new_encoder()
        model: SMoG | Contrastive
        if kind == "smog":
            model = SMoG(enc, SMoGConfig(n_groups=min(self.p.n_groups, max(2, int(labels.max()) + 1)),
                                         instance_epochs=1, reset_every=5))
            epochs = self.p.smog_epochs
        else:
            model = Contrastive(enc)
            epochs = self.p.contrastive_epochs
        opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=self.p.lr)
        ck = self.work / f"{kind}.ckpt"
        start, losses = 0, []
        if ck.is_file():
            s = torch.load(ck, weights_only=False)
            model.load_state_dict(s["model"])
            opt.load_state_dict(s["opt"])
            start, losses = s["epoch"], s["losses"]
            if kind == "smog":
                model.groups_ready = s["groups_ready"]  # type: ignore[union-attr]
        rng = np.random.default_rng(self.seed + 17)
        for _ in range(start):  # replay the sampler so a resumed run sees the same batches
            self._pairs(labels, rng, self.p.smog_batch)
        model.train()
        for epoch in range(start, epochs):
            self._check_time()
            if isinstance(model, SMoG) and epoch >= model.config.instance_epochs and (
                not model.groups_ready or (epoch - model.config.instance_epochs) % model.config.reset_every == 0
            ):
                model.reset_groups(self.seed + epoch)
            group_phase = isinstance(model, SMoG) and epoch >= model.config.instance_epochs
            total, n = 0.0, 0
            batches = self._pairs(labels, rng, self.p.smog_batch)
            for a, b in tqdm(batches, desc=f"{kind} {epoch + 1}/{epochs}", disable=not self.progress, leave=False):
                loss = model.loss(self._images(a), self._images(b), group_phase)
                opt.zero_grad()
                loss.backward()
                opt.step()
                model.momentum_update()
                total += loss.item()
                n += 1
            losses.append(total / max(n, 1))
            torch.save({"model": model.state_dict(), "opt": opt.state_dict(), "epoch": epoch + 1, "losses": losses,
                        "groups_ready": getattr(model, "groups_ready", False)}, ck)
        torch.save(enc.state_dict(), self.work / f"{kind}_encoder.pt")
        self.state.metrics.setdefault("losses", {})[kind] = losses

    # ---- features, isomap, imitator, figure 5 ----------------------------------------------------------
    @torch.no_grad()
    def _encode(self, enc: Encoder, frames: np.ndarray | None = None) -> np.ndarray:
        """128-d features of ``frames`` (cache indices; default all), row k for frames[k]."""
        enc.eval()
        frames = np.arange(len(self._data().cache)) if frames is None else np.asarray(frames)
        out = np.zeros((len(frames), 128), np.float32)
        for s in range(0, len(frames), 128):
            out[s : s + 128] = enc(self._images(frames[s : s + 128])).numpy()
        return out

    def stage_features(self) -> None:
        d = self._data()
        feats = {"smog": self._encode(self._encoder("smog"))}
        np.save(self.work / "features.npy", feats["smog"])
        train = np.flatnonzero(~d.is_val)
        iso = isomap_embed(feats["smog"][train], max_fit=self.p.isomap_max_fit, seed=self.seed)
        imitator, im_losses = train_imitator(feats["smog"][train], iso.embedding, epochs=self.p.imitator_epochs,
                                             seed=self.seed)
        torch.save(imitator.state_dict(), self.work / "imitator.pt")
        with torch.no_grad():
            pos = imitator(torch.from_numpy(feats["smog"])).numpy()
        np.save(self.work / "latent2d.npy", pos)
        np.save(self.work / "isomap_train.npy", iso.embedding)
        self.state.metrics.setdefault("losses", {})["imitator"] = im_losses

    def _encoder(self, kind: str) -> Encoder:
        enc = self._new_encoder()
        if kind != "untrained":
            enc.load_state_dict(torch.load(self.work / f"{kind}_encoder.pt"))
        return enc

    def stage_figure5(self) -> None:
        d = self._data()
        pool = np.flatnonzero(d.is_val) if d.is_val.any() else np.arange(len(d.cache))
        feats = {kind: self._encode(self._encoder(kind), pool) for kind in ("smog", "contrastive", "untrained")}
        self.state.metrics["figure5"] = self._figure5(pool, feats)

    def _figure5(self, pool: np.ndarray, feats: dict[str, np.ndarray]) -> dict[str, Any]:
        """Latent distance vs true distance between views of the same trajectory (held-out envs if any).

        ``feats[kind][k]`` is the feature of frame ``pool[k]``. True distance: the geodesic between the two views
        where the demonstrations carry one (sim_worker/demo_geodesics.py), else the Euclidean distance."""
        from scipy.stats import pearsonr, spearmanr

        d = self._data()
        trajs = np.asarray([d.cache.refs[k].traj for k in pool])
        rng = np.random.default_rng(self.seed + 5)
        pa, pb = [], []
        for _ in range(self.p.figure5_pairs * 3):
            i, j = rng.choice(len(pool), size=2, replace=False)
            if trajs[i] == trajs[j]:
                pa.append(pool[i])
                pb.append(pool[j])
            if len(pa) >= self.p.figure5_pairs:
                break
        if len(pa) < 3:
            return {"pairs": 0}
        a, b = np.asarray(pa), np.asarray(pb)
        locs = np.asarray([d.frame(k).location for k in range(len(d.cache))])
        euclid = np.linalg.norm(locs[a] - locs[b], axis=1)
        geo = [d.trajectories[d.cache.refs[i].traj].geodesic(d.cache.refs[i].frame, d.cache.refs[j].frame)
               for i, j in zip(a, b)]
        has_geo = np.asarray([g is not None and np.isfinite(g) for g in geo])
        geodesic = bool(has_geo.all())
        if geodesic:
            true = np.asarray(geo, dtype=np.float64)
        else:
            true = euclid
        row = {int(k): r for r, k in enumerate(pool)}
        ia, ib = np.asarray([row[int(k)] for k in a]), np.asarray([row[int(k)] for k in b])
        out: dict[str, Any] = {"pairs": len(a), "source": "val" if d.is_val.any() else "train",
                               "distance": "geodesic" if geodesic else "euclidean",
                               "geodesic_coverage": float(has_geo.mean()),
                               "true_dist": true.tolist(), "models": {}}
        for kind, f in feats.items():
            lat = np.linalg.norm(f[ia] - f[ib], axis=1)
            out["models"][kind] = {"pearson": float(pearsonr(lat, true)[0]), "spearman": float(spearmanr(lat, true)[0]),
                                   "latent_dist": lat.tolist()}
        return out

    # ---- memory proxy maps ------------------------------------------------------------------------------
    def stage_mpm(self) -> None:
        d = self._data()
        pos = np.load(self.work / "latent2d.npy")
        c = self.p.mpm
        crops = np.zeros((len(d.cache), 3, c.crop, c.crop), np.uint8)
        mpm = MemoryProxyMap(c)
        prev_traj = None
        for k, ref in enumerate(d.cache.refs):
            if ref.traj != prev_traj:
                mpm.reset()
                prev_traj = ref.traj
            # each kept frame stands for frame_stride executed steps: stamp it that many times
            for _ in range(self.p.frame_stride):
                mpm.add((float(pos[k, 0]), float(pos[k, 1])))
            crops[k] = (mpm.render_crop() * 255).round().astype(np.uint8)
        np.save(self.work / "mpm_crops.npy", crops)

    # ---- WayNet -----------------------------------------------------------------------------------------
    def _clicks(self) -> tuple[np.ndarray, np.ndarray]:
        d = self._data()
        clicks = np.zeros((len(d.cache), 2), np.float32)
        has = np.zeros(len(d.cache), bool)
        for k in range(len(d.cache)):
            cp = d.frame(k).click_point
            if cp is not None:
                w, h = d.cache.image_sizes[k]
                clicks[k] = (cp[0] / w, cp[1] / h)
                has[k] = True
        return np.clip(clicks, 0, 1), has

    def _history(self) -> np.ndarray:
        """(N, 3) cache indices of the frame, the previous one and the one before, within its trajectory."""
        d = self._data()
        hist = np.zeros((len(d.cache), 3), np.int64)
        for k, ref in enumerate(d.cache.refs):
            prev = [k]
            for _ in range(2):
                j = prev[-1] - 1
                prev.append(j if j >= 0 and d.cache.refs[j].traj == ref.traj else prev[-1])
            hist[k] = prev
        return hist

    def waynet_input(self, variant: WayNetVariant, idx: np.ndarray, crops: np.ndarray, hist: np.ndarray) -> torch.Tensor:
        import cv2

        d = self._data()
        w, h = self.p.image_size
        parts = []
        if variant.inputs == "rgb":
            parts.append(d.cache.rgbd(idx)[:, :3])
        elif variant.inputs == "rgbd":
            parts.append(d.cache.rgbd(idx))
        else:
            parts += [d.cache.rgbd(hist[idx, t]) for t in range(3)]
        if variant.mpm:
            m = crops[idx].astype(np.float32) / 255.0
            m = np.stack([np.stack([cv2.resize(ch, (w, h), interpolation=cv2.INTER_LINEAR) for ch in x]) for x in m])
            parts.append(m)
        return torch.from_numpy(np.concatenate(parts, axis=1))

    def _new_waynet(self, variant: WayNetVariant) -> WayNet:
        return WayNet(variant, self.p.width, head=self.p.waynet_head, image_size=self.p.image_size)

    @staticmethod
    def _flip(x: torch.Tensor, y: torch.Tensor, widths: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mirror the masked samples left-right: every image channel (RGB, depth, MPM crop) and the click x
        (pixel column c of a W-wide image -> W - 1 - c, i.e. x -> 1 - x - 1/W normalised)."""
        x = torch.where(mask[:, None, None, None], x.flip(3), x)
        y = y.clone()
        y[:, 0] = torch.where(mask, (1 - y[:, 0] - 1 / widths).clamp(0, 1), y[:, 0])
        return x, y

    def stage_waynet(self, variant: WayNetVariant) -> None:
        d = self._data()
        crops = np.load(self.work / "mpm_crops.npy")
        clicks, has = self._clicks()
        hist = self._history()
        train = np.flatnonzero(~d.is_val & has)
        val = np.flatnonzero(d.is_val & has)
        if len(train) == 0:
            raise ValueError("no training frames with a click_point: WayNet cannot be trained")
        torch.manual_seed(self.seed)
        net = self._new_waynet(variant)
        if self.p.waynet_head == "regression":
            with torch.no_grad():  # start at the mean training click so that a short schedule refines it
                mean = torch.from_numpy(clicks[train].mean(axis=0)).clamp(0.02, 0.98)
                net.backbone.head.bias.copy_(torch.log(mean / (1 - mean)))
                net.backbone.head.weight.mul_(0.1)
        opt = torch.optim.AdamW(net.parameters(), lr=self.p.waynet_lr, weight_decay=1e-4)
        epochs = self.p.waynet_epochs
        if variant.name != self.p.waynet_variants[0] and self.p.waynet_ablation_epochs is not None:
            epochs = self.p.waynet_ablation_epochs
        batches_per_epoch = sum(1 for s in range(0, len(train), self.p.waynet_batch)
                                if len(train) - s >= 2)  # BatchNorm needs two samples
        sched = torch.optim.lr_scheduler.OneCycleLR(opt, self.p.waynet_lr, total_steps=max(1, epochs * batches_per_epoch),
                                                    pct_start=0.15)
        ck = self.work / f"{versioned('waynet_' + variant.name)}.ckpt"
        start, losses, curve = 0, [], []
        if ck.is_file():
            s = torch.load(ck, weights_only=False)
            net.load_state_dict(s["model"])
            opt.load_state_dict(s["opt"])
            sched.load_state_dict(s["sched"])
            start, losses, curve = s["epoch"], s["losses"], s.get("val_median_px", [])
        eval_idx = val if len(val) else train
        rng = np.random.default_rng(self.seed + 3)
        flip_gen = torch.Generator().manual_seed(self.seed + 4)
        for _ in range(start):  # replay the samplers so a resumed run sees the same batches
            perm = rng.permutation(train)
            for s0 in range(0, len(perm), self.p.waynet_batch):
                torch.rand(len(perm[s0 : s0 + self.p.waynet_batch]), generator=flip_gen)
        y_all = torch.from_numpy(clicks)
        widths = torch.from_numpy(d.cache.image_sizes[:, 0].astype(np.float32))
        for epoch in range(start, epochs):
            self._check_time()
            net.train()
            perm = rng.permutation(train)
            total, n = 0.0, 0
            batches = [perm[s : s + self.p.waynet_batch] for s in range(0, len(perm), self.p.waynet_batch)]
            for b in tqdm(batches, desc=f"waynet {variant.name} {epoch + 1}/{epochs}",
                          disable=not self.progress, leave=False):
                mask = torch.rand(len(b), generator=flip_gen) < 0.5
                if len(b) < 2:
                    continue  # BatchNorm needs two samples
                x, y = self.waynet_input(variant, b, crops, hist), y_all[b]
                if self.p.waynet_flip:
                    x, y = self._flip(x, y, widths[b], mask)
                loss = net.loss(net.logits(x), y)
                opt.zero_grad()
                loss.backward()
                opt.step()
                sched.step()
                total += loss.item()
                n += 1
            losses.append(total / max(n, 1))
            # tracked for the report only: the exported weights are the last epoch's, never picked on val
            curve.append(self._eval_waynet(net, variant, eval_idx, crops, hist, clicks, train)["median_px"])
            torch.save({"model": net.state_dict(), "opt": opt.state_dict(), "sched": sched.state_dict(),
                        "epoch": epoch + 1, "losses": losses, "val_median_px": curve}, ck)
        torch.save(net.state_dict(), self.work / f"{versioned('waynet_' + variant.name)}.pt")
        ev = self._eval_waynet(net, variant, eval_idx, crops, hist, clicks, train)
        ev["median_px_per_epoch"] = curve
        ev["head"] = self.p.waynet_head
        self.state.metrics.setdefault("losses", {})[f"waynet_{variant.name}"] = losses
        self.state.metrics.setdefault("waynet", {})[variant.name] = ev

    @torch.no_grad()
    def _predict_waynet(self, net: WayNet, variant: WayNetVariant, idx: np.ndarray, crops: np.ndarray,
                        hist: np.ndarray) -> np.ndarray:
        net.eval()
        if len(idx) == 0:
            return np.zeros((0, 2), np.float32)
        return np.concatenate([net(self.waynet_input(variant, idx[s : s + 64], crops, hist)).numpy()
                               for s in range(0, len(idx), 64)])

    @torch.no_grad()
    def _eval_waynet(self, net: WayNet, variant: WayNetVariant, idx: np.ndarray, crops: np.ndarray,
                     hist: np.ndarray, clicks: np.ndarray, train: np.ndarray) -> dict[str, Any]:
        d = self._data()
        preds = self._predict_waynet(net, variant, idx, crops, hist)
        sizes = d.cache.image_sizes[idx]
        err = np.linalg.norm((preds - clicks[idx]) * sizes, axis=1)
        mean_click = clicks[train].mean(axis=0)
        base = np.linalg.norm((mean_click[None] - clicks[idx]) * sizes, axis=1)
        # does the waypoint say the same thing to the Det rule as the human click (turn left/right, forward)?
        w, h = self.p.image_size
        agree = np.mean([det_action((preds[j, 0] * w, preds[j, 1] * h), d.cache.depth[k].astype(np.float32), w, h)
                         == det_action((clicks[k, 0] * w, clicks[k, 1] * h), d.cache.depth[k].astype(np.float32), w, h)
                         for j, k in enumerate(idx)]) if len(idx) else float("nan")
        return {"frames": len(idx), "held_out": bool(d.is_val.any()), "median_px": float(np.median(err)),
                "mean_px": float(err.mean()), "median_x_px": float(np.median(np.abs(preds[:, 0] - clicks[idx, 0])
                                                                            * sizes[:, 0])),
                "baseline_mean_click_median_px": float(np.median(base)), "det_agreement": float(agree),
                "image_size": [float(x) for x in np.median(sizes, axis=0)]}

    # ---- worker -----------------------------------------------------------------------------------------
    def _worker_inputs(self, idx: np.ndarray) -> torch.Tensor:
        import cv2

        d = self._data()
        dw = np.stack([cv2.resize(d.cache.depth[k].astype(np.float32), self.p.depth_grid, interpolation=cv2.INTER_AREA)
                       for k in idx]) / DEPTH_MAX_M
        return torch.from_numpy(dw.astype(np.float32))

    def stage_worker(self) -> None:
        d = self._data()
        clicks, has = self._clicks()
        labels = np.asarray([action_to_class(d.frame(k).action) for k in range(len(d.cache))])
        ok = has & (labels >= 0)
        train = np.flatnonzero(~d.is_val & ok)
        val = np.flatnonzero(d.is_val & ok)
        if len(val) == 0:
            val = train
        torch.manual_seed(self.seed)
        net = WorkerNet(self.p.depth_grid)
        depth_all = self._worker_inputs(np.arange(len(d.cache)))
        y = torch.from_numpy(labels)
        wp = torch.from_numpy(clicks)  # teacher forcing: the human click is the waypoint input
        # the action is a nearly deterministic function of (click, depth): plain cross-entropy (class weights
        # trade accuracy for balance), and enough steps for the MLP to learn the rule's sharp thresholds
        per_epoch = max(1, -(-len(train) // self.p.worker_batch))
        epochs = max(self.p.worker_epochs, -(-self.p.worker_min_steps // per_epoch))
        opt = torch.optim.Adam(net.parameters(), lr=self.p.worker_lr)
        sched = torch.optim.lr_scheduler.OneCycleLR(opt, self.p.worker_lr, total_steps=epochs * per_epoch)
        rng = np.random.default_rng(self.seed + 9)
        losses = []
        for _ in range(epochs):
            net.train()
            perm = rng.permutation(train)
            total, n = 0.0, 0
            for s in range(0, len(perm), self.p.worker_batch):
                b = perm[s : s + self.p.worker_batch]
                loss = F.cross_entropy(net(depth_all[b], wp[b]), y[b])
                opt.zero_grad()
                loss.backward()
                opt.step()
                sched.step()
                total += loss.item()
                n += 1
            losses.append(total / max(n, 1))
        torch.save(net.state_dict(), self.work / f"{versioned('worker')}.pt")
        net.eval()
        w, h = self.p.image_size

        def accuracies(points: np.ndarray) -> tuple[float, float]:
            with torch.no_grad():
                pred = net(depth_all[val], torch.from_numpy(points.astype(np.float32))).argmax(1).numpy()
            det = np.asarray([action_to_class(det_action((points[j, 0] * w, points[j, 1] * h),
                                                         d.cache.depth[k].astype(np.float32), w, h))
                              for j, k in enumerate(val)])
            return float((pred == labels[val]).mean()), float((det == labels[val]).mean())

        acc, det_acc = accuracies(clicks[val])
        majority = int(np.bincount(labels[train], minlength=3).argmax())
        metrics: dict[str, Any] = {
            "frames": len(val), "held_out": bool(d.is_val.any()), "epochs": epochs, "steps": epochs * per_epoch,
            "accuracy": acc, "det_rule_accuracy": det_acc,
            "majority_accuracy": float((labels[val] == majority).mean()),
        }
        # the same, with the waypoint WayNet (the preset's first variant) predicts instead of the human click
        first = WayNetVariant.from_name(self.p.waynet_variants[0])
        wn_path = self.work / f"{versioned('waynet_' + first.name)}.pt"
        if wn_path.is_file():
            wn = self._new_waynet(first)
            wn.load_state_dict(torch.load(wn_path))
            pred_wp = self._predict_waynet(wn, first, val, np.load(self.work / "mpm_crops.npy"), self._history())
            metrics["waynet_variant"] = first.name
            metrics["accuracy_waynet_waypoint"], metrics["det_rule_accuracy_waynet_waypoint"] = accuracies(pred_wp)
        self.state.metrics.setdefault("losses", {})["worker"] = losses
        self.state.metrics["worker"] = metrics

    # ---- export -----------------------------------------------------------------------------------------
    def stage_goal_matcher(self) -> None:
        """The learned goal matcher on the frozen SMoG encoder, from pairs of demonstration frames with known poses
        (train environments; judged on the held-out ones). The default weights train it on the sim side's goal views
        instead (`feudalnav train-goal`), which match the evaluation camera and the protocol's goals."""
        from agent_worker.goal_training import (GoalTrainConfig, group_features, groups_from_frames, judge,
                                                lavn_floor_pose, make_pairs, save_goal_matcher, train_goalnet)

        d = self._data()
        poses = np.array([lavn_floor_pose(d.frame(k).location, d.frame(k).yaw) for k in range(len(d.cache))])
        envs = [d.env(k) for k in range(len(d.cache))]
        trajs = [d.cache.refs[k].traj for k in range(len(d.cache))]

        def geo(a: int, b: int) -> float | None:
            ra, rb = d.cache.refs[a], d.cache.refs[b]
            return d.trajectories[ra.traj].geodesic(ra.frame, rb.frame) if ra.traj == rb.traj else None

        rgbd = d.cache.rgbd(np.arange(len(d.cache)))
        enc = self._encoder("smog")
        out: dict[str, Any] = {}
        for part, mask in (("train", ~d.is_val), ("val", d.is_val)):
            idx = np.flatnonzero(mask)
            groups = groups_from_frames(rgbd[idx], poses[idx], [envs[i] for i in idx], [trajs[i] for i in idx],
                                        lambda a, b, idx=idx: geo(int(idx[a]), int(idx[b])))
            feats, offsets = group_features(enc, groups)
            out[part] = (feats, make_pairs(groups, offsets))
        feats, pairs = out["train"]
        net, losses = train_goalnet(feats, pairs, GoalTrainConfig(epochs=self.p.goal_epochs, seed=self.seed))
        report: dict[str, Any] = {"source": "demonstration frames", "pairs_train": len(pairs), "losses": losses}
        vfeats, vpairs = out["val"]
        if len(vpairs):
            j = judge(net, vfeats, vpairs, 0.5)
            report.update(auc_val=j["auc"], near_auc_val=j["near_auc"], x_median_px_val=j["x_median_px"])
        save_goal_matcher(net, self.work, alpha_m=0.5, alpha_k=0.5, report=report)
        self.state.metrics["goal_matcher"] = report

    def stage_export(self) -> None:
        from agent_worker.report import write_report

        p = self.p
        enc = self._new_encoder()
        enc.load_state_dict(torch.load(self.work / "smog_encoder.pt"))
        torch.save(_fp16_state(enc), self.out / "encoder.pt")
        imitator = Imitator()
        imitator.load_state_dict(torch.load(self.work / "imitator.pt"))
        torch.save(_fp16_state(imitator), self.out / "imitator.pt")
        for v in p.waynet_variants:
            net = self._new_waynet(WayNetVariant.from_name(v))
            net.load_state_dict(torch.load(self.work / f"{versioned('waynet_' + v)}.pt"))
            torch.save(_fp16_state(net), self.out / f"waynet_{v}.pt")
        worker = WorkerNet(p.depth_grid)
        worker.load_state_dict(torch.load(self.work / f"{versioned('worker')}.pt"))
        torch.save(_fp16_state(worker), self.out / "worker.pt")
        cal = Calibration.load(self.work / "matcher_calibration.json")
        cal.save(self.out / "matcher_calibration.json")
        for name in (GOAL_MATCHER_FILE, GOAL_MATCHER_CONFIG):
            shutil.copyfile(self.work / name, self.out / name)
        manifest = {
            "format_version": FORMAT_VERSION, "preset": p.name, "image_size": list(p.image_size), "width": p.width,
            "match_side": p.match_side, "mpm": asdict(p.mpm), "depth_grid": list(p.depth_grid),
            "waynet_variants": list(p.waynet_variants), "imitator_hidden": imitator.net[0].out_features,
            "frame_stride": p.frame_stride, "seed": self.seed,
            "waynet_head": {"kind": p.waynet_head, "x_bins": X_BINS, "y_bins": Y_BINS},
            "worker_waypoint": "pm1",
        }
        (self.out / MANIFEST).write_text(json.dumps(manifest, indent=2))
        write_report(self.out, p, self.state)
        self.state.metrics["weights_mb"] = sum(f.stat().st_size for f in self.out.glob("*.pt")) / 2**20


def train(preset: str, demos: Path, out: Path, *, resume: bool = False, seed: int = 0,
          max_minutes: float | None = None, progress: bool = True, threads: int | None = None) -> Path:
    """Run (or continue) every stage; returns the output folder that make_agent(checkpoint=...) loads."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}: expected one of {sorted(PRESETS)}")
    t = Trainer(PRESETS[preset], demos, out, resume=resume, seed=seed, max_minutes=max_minutes, progress=progress,
                threads=threads)
    return t.run()


"""The trainer's base: the output folder and resumable state, stage bookkeeping and the time budget, the frame
index every stage reads (stage ``index``), and the encoder helpers that several stages share."""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from agent_worker.data.lavn import Frame, FrameCache, FrameRef, Trajectory, read_demonstrations, split_envs
from agent_worker.nn.smog import Encoder
from agent_worker.nn.waynet import WayNet, WayNetVariant
from agent_worker.training.config import WORK, Preset, TimeBudgetExceeded, TrainState, versioned

log = logging.getLogger("agent_worker.training.pipeline")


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


def select_frames(trajs: Sequence[Trajectory], idx: Sequence[int], stride: int, cap: int) -> list[FrameRef]:
    refs = [FrameRef(i, j) for i in idx for j in range(0, len(trajs[i].frames), stride)]
    if len(refs) > cap:  # thin evenly rather than dropping whole trajectories
        keep = np.linspace(0, len(refs) - 1, cap).round().astype(int)
        refs = [refs[k] for k in np.unique(keep)]
    return refs


def seed_all(seed: int) -> None:
    torch.manual_seed(seed)
    np.random.seed(seed)


def fp16_state(model: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: (v.half() if v.is_floating_point() else v) for k, v in model.state_dict().items()}


def optimizer_step(loss: torch.Tensor, opt: torch.optim.Optimizer, sched: Any = None) -> float:
    """One step of `opt` (and of `sched`, if any) down `loss`; returns the loss's value."""
    opt.zero_grad()
    loss.backward()
    opt.step()
    if sched is not None:
        sched.step()
    return float(loss.item())


def save_epoch(path: Path, model: torch.nn.Module, opt: torch.optim.Optimizer, sched: Any, epoch: int,
               **extra: Any) -> None:
    """An epoch loop's checkpoint: model, optimiser (and schedule) state, the epochs done and ``extra`` (curves)."""
    state = {"model": model.state_dict(), "opt": opt.state_dict(), "epoch": epoch, **extra}
    if sched is not None:
        state["sched"] = sched.state_dict()
    torch.save(state, path)


def resume_epoch(path: Path, model: torch.nn.Module, opt: torch.optim.Optimizer, sched: Any = None) -> dict[str, Any]:
    """Load what save_epoch wrote into model, opt (and sched); returns its dict ({"epoch": 0} when none yet)."""
    if not path.is_file():
        return {"epoch": 0}
    state = torch.load(path, weights_only=False)
    model.load_state_dict(state["model"])
    opt.load_state_dict(state["opt"])
    if sched is not None:
        sched.load_state_dict(state["sched"])
    return state


class TrainerBase:
    """State, bookkeeping and shared helpers; the stages come from the mixins that agent_worker.training.pipeline.Trainer joins."""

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

    # ---- data -------------------------------------------------------------------------------------------
    def stage_index(self) -> None:
        trajs = read_demonstrations(self.demos)
        train_envs, val_envs = split_envs(trajs)
        tr_idx = [i for i, t in enumerate(trajs) if t.env_name in train_envs]
        va_idx = [i for i, t in enumerate(trajs) if t.env_name in val_envs]
        tr = select_frames(trajs, tr_idx, self.p.frame_stride, self.p.max_train_frames)
        va = select_frames(trajs, va_idx, self.p.frame_stride, self.p.max_val_frames)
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

    # ---- helpers of several stages ---------------------------------------------------------------------
    def _images(self, idx: np.ndarray) -> torch.Tensor:
        d = self._data()
        return torch.from_numpy(d.cache.rgb[idx].astype(np.float32) / 255.0)

    def _new_encoder(self) -> Encoder:
        torch.manual_seed(self.seed)
        return Encoder(3, self.p.width)

    @torch.no_grad()
    def _encode(self, enc: Encoder, frames: np.ndarray | None = None) -> np.ndarray:
        """128-d features of ``frames`` (cache indices; default all), row k for frames[k]."""
        enc.eval()
        frames = np.arange(len(self._data().cache)) if frames is None else np.asarray(frames)
        out = np.zeros((len(frames), 128), np.float32)
        for s in range(0, len(frames), 128):
            out[s : s + 128] = enc(self._images(frames[s : s + 128])).numpy()
        return out

    def _encoder(self, kind: str) -> Encoder:
        enc = self._new_encoder()
        if kind != "untrained":
            enc.load_state_dict(torch.load(self.work / f"{kind}_encoder.pt"))
        return enc

    def _new_waynet(self, variant: WayNetVariant) -> WayNet:
        return WayNet(variant, self.p.width, head=self.p.waynet_head, image_size=self.p.image_size)

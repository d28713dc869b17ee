"""Stage ``bc`` of `feudalnav train`: the behaviour-cloning baseline ("BC w/ ResNet + GRU", the paper's Table 1)
trained on the same demonstrations as FeudalNav.

Labelling (documented in agent_worker/README.md, "The BC baseline"):
- A trajectory is cut into legs, one per target the teleoperator heads for: the simulator's demonstrations record
  the target on every node (``target``, sim_worker/demos/lavn_writer.py), and a leg is a run of nodes with the same
  target. A leg is kept when the teleoperator reached its target: the next node has reason ``goal`` (the sim's
  teleoperator picks its next target once within 1 m of the current one, in sight). That next node, the pose at
  arrival, is the leg's goal: its image is the goal image and it ends the leg's sequence. Legs cut by a change of
  target for lack of progress, or by the frame cap, are dropped. Demonstrations without per-node targets (real
  LAVN) make one leg per trajectory whose goal is its last frame.
- Every frame of a leg whose floor position lies within 1 m (SUCCESS_DISTANCE_M, the success radius) of the goal's
  is labelled stop; every other frame keeps the teleoperator's action (forward, left, right).
Windows of ``bc_seq_len`` consecutive frames of a leg train the GRU from a zero state (truncated sequences); half
of the windows are mirrored (images, goal and left/right swapped). Class weights are the square root of inverse
class frequency (stop is rare). Held out: the validation houses of the index stage's split.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from agent_worker.data.lavn import GRAPH_FILE, FrameCache, FrameRef, Trajectory, read_demonstrations, split_envs
from agent_worker.nn.bcnet import BC_CONFIG, BC_FORMAT, BC_INPUTS, BC_WEIGHTS, N_ACTIONS, BCNet
from agent_worker.training.base import TrainerBase, fp16_state, optimizer_step, resume_epoch, save_epoch
from services.nav_types import SUCCESS_DISTANCE_M, Action

STOP = int(Action.STOP)
_SWAP_LR = torch.tensor([STOP, int(Action.MOVE_FORWARD), int(Action.TURN_RIGHT), int(Action.TURN_LEFT)])


@dataclass(frozen=True)
class Leg:
    """Frames of one trajectory heading for one goal: node indices (the last is the goal), stop/action labels."""

    traj: int
    nodes: tuple[int, ...]
    labels: tuple[int, ...]

    @property
    def goal(self) -> int:
        return self.nodes[-1]


def floor_xy(location: tuple[float, float, float]) -> tuple[float, float]:
    """World (x, y) of a LAVN location (habitat [x, y_up, z] = [x, 0, -y])."""
    return float(location[0]), -float(location[2])


def node_targets(traj: Trajectory) -> list[tuple[float, float] | None] | None:
    """The target the teleoperator headed for at each node (sim demonstrations), or None when none records one."""
    data = json.loads((traj.path / GRAPH_FILE).read_text())
    nodes = sorted((int(k[4:]), v) for k, v in data.items() if k.startswith("node") and k[4:].isdigit())
    targets = [tuple(v["target"][:2]) if isinstance(v, dict) and v.get("target") else None for _, v in nodes]
    return None if all(t is None for t in targets) else targets  # type: ignore[misc]


def _leg_bounds(traj: Trajectory, cap: int) -> list[tuple[int, int]]:
    """(first node, goal node) of each kept leg among the first `cap` nodes."""
    n = min(len(traj.frames), cap)
    targets = node_targets(traj)
    if targets is None:
        return [(0, n - 1)] if n >= 2 else []
    out, start = [], 0
    for k in range(1, n):
        if targets[k] != targets[start]:
            if traj.frames[k].reason == "goal" and k - start >= 1:
                out.append((start, k))  # node k: the pose at arrival
            start = k
    return out


def demo_legs(trajs: list[Trajectory], stride: int, cap: int) -> list[Leg]:
    legs = []
    for i, t in enumerate(trajs):
        for start, goal in _leg_bounds(t, cap):
            nodes = [*range(start, goal, stride), goal]
            gx, gy = floor_xy(t.frames[goal].location)
            labels = []
            for k in nodes:
                x, y = floor_xy(t.frames[k].location)
                near = np.hypot(x - gx, y - gy) <= SUCCESS_DISTANCE_M
                labels.append(STOP if near or k == goal else int(t.frames[k].action))
            legs.append(Leg(i, tuple(nodes), tuple(labels)))
    return legs


@dataclass
class BcData:
    cache: FrameCache
    legs: list[Leg]
    rows: list[np.ndarray]  # per leg: cache rows of its nodes
    is_val: np.ndarray  # per leg

    def windows(self, seq_len: int, val: bool) -> list[tuple[int, int, int]]:
        """(leg, start, end) chunks of seq_len frames of the train (or val) legs."""
        return [(j, s, min(s + seq_len, len(leg.nodes))) for j, leg in enumerate(self.legs) if bool(self.is_val[j]) == val
                for s in range(0, len(leg.nodes), seq_len)]

    def batch(self, wins: list[tuple[int, int, int]]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """views (B, T, 4, H, W) zero-padded, goals (B, 4, H, W), labels (B, T) padded with -1."""
        t = max(e - s for _, s, e in wins)
        h, w = self.cache.rgb.shape[2:]
        views = np.zeros((len(wins), t, 4, h, w), np.float32)
        labels = np.full((len(wins), t), -1, np.int64)
        goals = self.cache.rgbd([self.rows[j][-1] for j, _, _ in wins])
        for b, (j, s, e) in enumerate(wins):
            views[b, : e - s] = self.cache.rgbd(self.rows[j][s:e])
            labels[b, : e - s] = self.legs[j].labels[s:e]
        return torch.from_numpy(views), torch.from_numpy(goals), torch.from_numpy(labels)


def mirror(views: torch.Tensor, goals: torch.Tensor, labels: torch.Tensor, mask: torch.Tensor
           ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Mirror the masked windows left-right: every frame, the goal, and turn left <-> turn right."""
    views = torch.where(mask[:, None, None, None, None], views.flip(4), views)
    goals = torch.where(mask[:, None, None, None], goals.flip(3), goals)
    swapped = torch.where(labels >= 0, _SWAP_LR[labels.clamp(min=0)], labels)
    return views, goals, torch.where(mask[:, None], swapped, labels)


def class_weights(labels: np.ndarray) -> torch.Tensor:
    counts = np.bincount(labels[labels >= 0], minlength=N_ACTIONS).astype(np.float64)
    w = np.where(counts > 0, np.sqrt(counts.sum() / (N_ACTIONS * np.maximum(counts, 1))), 1.0)
    return torch.tensor(np.clip(w, 0.25, 8.0), dtype=torch.float32)


@torch.no_grad()
def evaluate_bc(net: BCNet, data: BcData, wins: list[tuple[int, int, int]], majority: int) -> dict[str, Any]:
    """Teacher-forced action accuracy over the windows' frames, stop precision and recall, the confusion matrix."""
    net.eval()
    preds, truth = [], []
    for s in range(0, len(wins), 16):
        views, goals, labels = data.batch(wins[s : s + 16])
        pred = net(views, goals).argmax(-1)
        keep = labels >= 0
        preds.append(pred[keep].numpy())
        truth.append(labels[keep].numpy())
    p = np.concatenate(preds) if preds else np.zeros(0, np.int64)
    y = np.concatenate(truth) if truth else np.zeros(0, np.int64)
    conf = np.zeros((N_ACTIONS, N_ACTIONS), np.int64)
    np.add.at(conf, (y, p), 1)
    stops_pred, stops_true = int((p == STOP).sum()), int((y == STOP).sum())
    hit = int(((p == STOP) & (y == STOP)).sum())
    nan = float("nan")
    return {"frames": int(len(y)), "accuracy": float((p == y).mean()) if len(y) else nan,
            "majority_accuracy": float((y == majority).mean()) if len(y) else nan,
            "stop_precision": hit / stops_pred if stops_pred else nan,
            "stop_recall": hit / stops_true if stops_true else nan,
            "stop_frames": stops_true, "confusion": conf.tolist()}


class BcStages(TrainerBase):
    """Stage ``bc``: its frames (``bc_frames.npz``), per-epoch checkpoints (``bc_<input>.ckpt``), bc.pt + bc.json."""

    def _bc_split(self, trajs: list[Trajectory]) -> tuple[list[str], list[str]]:
        split = self.work / "split.json"
        if split.is_file():
            s = json.loads(split.read_text())
            return list(s["train"]), list(s["val"])
        return split_envs(trajs)

    def bc_data(self) -> BcData:
        """The legs, labels and decoded frames (decoded once; later runs and resumes load them)."""
        trajs = read_demonstrations(self.demos)
        _, val_envs = self._bc_split(trajs)
        legs = demo_legs(trajs, self.p.bc_stride, self.p.bc_max_frames_per_traj)
        if not legs:
            raise ValueError(f"no demonstration legs in {self.demos}: BC cannot be trained")
        refs = sorted({FrameRef(leg.traj, k) for leg in legs for k in leg.nodes}, key=lambda r: (r.traj, r.frame))
        row = {(r.traj, r.frame): i for i, r in enumerate(refs)}
        path = self.work / "bc_frames.npz"
        cache = FrameCache.load(path) if path.is_file() else None
        if cache is None or [(r.traj, r.frame) for r in cache.refs] != [(r.traj, r.frame) for r in refs]:
            cache = FrameCache.decode(trajs, refs, self.p.bc_image_size, progress=self.progress)
            cache.save(path)
        rows = [np.asarray([row[(leg.traj, k)] for k in leg.nodes]) for leg in legs]
        is_val = np.asarray([trajs[leg.traj].env_name in val_envs for leg in legs])
        return BcData(cache, legs, rows, is_val)

    def stage_bc(self) -> None:
        metrics = self.train_bc(self.p.bc_input)
        self.state.metrics["bc"] = metrics
        self.state.metrics.setdefault("losses", {})["bc"] = metrics["losses"]
        self.export_bc(self.p.bc_input)
        if any(n.startswith("export") for n in self.state.done):  # a resumed run whose export is already done
            from agent_worker.training.report import write_report

            write_report(self.out, self.p, self.state)

    def _new_bc(self, input: str) -> BCNet:
        torch.manual_seed(self.seed)
        return BCNet(input, self.p.bc_width, self.p.bc_hidden)

    def train_bc(self, input: str) -> dict[str, Any]:
        """Train BC with goal input `input` (resumable per epoch); its held-out figures."""
        if input not in BC_INPUTS:
            raise ValueError(f"bc_input must be one of {BC_INPUTS}, got {input!r}")
        p, data = self.p, self.bc_data()
        train, val = data.windows(p.bc_seq_len, False), data.windows(p.bc_seq_len, True)
        if not train:
            raise ValueError("no training legs for BC (every leg is in a validation house)")
        train_labels = np.concatenate([np.asarray(data.legs[j].labels[s:e]) for j, s, e in train])
        weights = class_weights(train_labels)
        net = self._new_bc(input)
        opt = torch.optim.AdamW(net.parameters(), lr=p.bc_lr, weight_decay=1e-4)
        steps = -(-len(train) // p.bc_batch)
        sched = torch.optim.lr_scheduler.OneCycleLR(opt, p.bc_lr, total_steps=max(1, p.bc_epochs * steps), pct_start=0.15)
        ck = self.work / f"bc_{input}.ckpt"
        s = resume_epoch(ck, net, opt, sched)
        start, losses, curve = s["epoch"], s.get("losses", []), s.get("val_accuracy", [])
        majority = int(np.bincount(train_labels, minlength=N_ACTIONS).argmax())
        eval_wins = val or train
        for epoch in range(start, p.bc_epochs):
            self._check_time()
            losses.append(self._bc_epoch(net, opt, sched, data, train, weights, epoch))
            curve.append(evaluate_bc(net, data, eval_wins, majority)["accuracy"])
            save_epoch(ck, net, opt, sched, epoch + 1, losses=losses, val_accuracy=curve)
        torch.save(net.state_dict(), self.work / f"bc_{input}.pt")
        ev = evaluate_bc(net, data, eval_wins, majority)
        return {"input": input, "held_out": bool(val), "legs": len(data.legs), "legs_val": int(data.is_val.sum()),
                "windows_train": len(train), "train_frames": int(len(train_labels)),
                "train_stop_fraction": float((train_labels == STOP).mean()), "class_weights": weights.tolist(),
                "epochs": p.bc_epochs, "losses": losses, "val_accuracy_per_epoch": curve,
                "train": evaluate_bc(net, data, train[:: max(1, len(train) // 200)], majority), **ev}

    def _bc_epoch(self, net: BCNet, opt: torch.optim.Optimizer, sched: Any, data: BcData,
                  train: list[tuple[int, int, int]], weights: torch.Tensor, epoch: int) -> float:
        """One pass over the train windows in an order fixed by (seed, epoch), so a resumed run sees the same."""
        from tqdm import tqdm

        net.train()
        order = np.random.default_rng([self.seed, 17, epoch]).permutation(len(train))
        gen = torch.Generator().manual_seed(self.seed * 1000 + epoch)
        total, n = 0.0, 0
        for s in tqdm(range(0, len(order), self.p.bc_batch), desc=f"bc {epoch + 1}/{self.p.bc_epochs}",
                      disable=not self.progress, leave=False):
            wins = [train[k] for k in order[s : s + self.p.bc_batch]]
            views, goals, labels = data.batch(wins)
            views, goals, labels = mirror(views, goals, labels, torch.rand(len(wins), generator=gen) < 0.5)
            if sum(e - st for _, st, e in wins) < 2:
                continue  # BatchNorm needs two samples
            logits = net(views, goals)
            loss = F.cross_entropy(logits.reshape(-1, N_ACTIONS), labels.reshape(-1), weight=weights, ignore_index=-1)
            total += optimizer_step(loss, opt, sched)
            n += 1
        return total / max(n, 1)

    def export_bc(self, input: str) -> Path:
        net = self._new_bc(input)
        net.load_state_dict(torch.load(self.work / f"bc_{input}.pt"))
        torch.save(fp16_state(net), self.out / BC_WEIGHTS)
        config = {"format": BC_FORMAT, "preset": self.p.name, "input": input, "image_size": list(self.p.bc_image_size),
                  "width": self.p.bc_width, "hidden": self.p.bc_hidden, "stride": self.p.bc_stride,
                  "seq_len": self.p.bc_seq_len, "seed": self.seed}
        path = self.out / BC_CONFIG
        path.write_text(json.dumps(config, indent=2))
        return path

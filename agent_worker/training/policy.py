"""Training stages of the mid- and low-level policies: WayNet (one stage per variant), the low-level worker and,
for presets that train it from demonstration frames, the learned goal matcher."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from services.det_rule import det_action
from agent_worker.nn.waynet import WayNet, WayNetVariant
from agent_worker.nn.worker import WorkerNet, action_to_class
from agent_worker.training.base import TrainerBase, optimizer_step, resume_epoch, save_epoch
from agent_worker.training.config import versioned
from services.nav_types import DEPTH_MAX_M


def mirror_batch(x: torch.Tensor, y: torch.Tensor, widths: torch.Tensor,
                 mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Mirror the masked samples of a WayNet batch left-right: every image channel (RGB, depth, MPM crop) and the
    click x (pixel column c of a W-wide image -> W - 1 - c, i.e. x -> 1 - x - 1/W normalised)."""
    x = torch.where(mask[:, None, None, None], x.flip(3), x)
    y = y.clone()
    y[:, 0] = torch.where(mask, (1 - y[:, 0] - 1 / widths).clamp(0, 1), y[:, 0])
    return x, y


class PolicyStages(TrainerBase):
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

    def waynet_input(self, variant: WayNetVariant, idx: np.ndarray, crops: np.ndarray | None, hist: np.ndarray) -> torch.Tensor:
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
            if crops is None:
                raise ValueError(f"WayNet variant {variant.name} reads the memory proxy map, and no MPM crops were given")
            m = crops[idx].astype(np.float32) / 255.0
            m = np.stack([np.stack([cv2.resize(ch, (w, h), interpolation=cv2.INTER_LINEAR) for ch in x]) for x in m])
            parts.append(m)
        return torch.from_numpy(np.concatenate(parts, axis=1))

    def stage_waynet(self, variant: WayNetVariant) -> None:
        d = self._data()
        crops = np.load(self.work / "mpm_crops.npy") if variant.mpm else None  # no-MPM variants: no map needed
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
        s = resume_epoch(ck, net, opt, sched)
        start, losses, curve = s["epoch"], s.get("losses", []), s.get("val_median_px", [])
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
                    x, y = mirror_batch(x, y, widths[b], mask)
                loss = net.loss(net.logits(x), y)
                total += optimizer_step(loss, opt, sched)
                n += 1
            losses.append(total / max(n, 1))
            # tracked for the report only: the exported weights are the last epoch's, never picked on val
            curve.append(self._eval_waynet(net, variant, eval_idx, crops, hist, clicks, train)["median_px"])
            save_epoch(ck, net, opt, sched, epoch + 1, losses=losses, val_median_px=curve)
        torch.save(net.state_dict(), self.work / f"{versioned('waynet_' + variant.name)}.pt")
        ev = self._eval_waynet(net, variant, eval_idx, crops, hist, clicks, train)
        ev["median_px_per_epoch"] = curve
        ev["head"] = self.p.waynet_head
        self.state.metrics.setdefault("losses", {})[f"waynet_{variant.name}"] = losses
        self.state.metrics.setdefault("waynet", {})[variant.name] = ev

    @torch.no_grad()
    def _predict_waynet(self, net: WayNet, variant: WayNetVariant, idx: np.ndarray, crops: np.ndarray | None,
                        hist: np.ndarray) -> np.ndarray:
        net.eval()
        if len(idx) == 0:
            return np.zeros((0, 2), np.float32)
        return np.concatenate([net(self.waynet_input(variant, idx[s : s + 64], crops, hist)).numpy()
                               for s in range(0, len(idx), 64)])

    @torch.no_grad()
    def _eval_waynet(self, net: WayNet, variant: WayNetVariant, idx: np.ndarray, crops: np.ndarray | None,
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
                total += optimizer_step(loss, opt, sched)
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
        from agent_worker.nn.goalnet import save_goal_matcher
        from agent_worker.training.goal import (GoalTrainConfig, group_features, groups_from_frames, judge,
                                                lavn_floor_pose, make_pairs, train_goalnet)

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

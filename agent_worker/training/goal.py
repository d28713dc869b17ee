"""Training and judging the learned goal matcher (agent_worker.nn.goalnet) on views with known relative poses.

Two sources give (view, goal) pairs: the sim side's goal views (`feudalnav goal-views`: episode-like goals and
views around them at the evaluation camera; the default weights use these), and demonstration frames (poses from
the LAVN nodes; what `feudalnav train` uses when it has nothing else, e.g. the tiny preset of the tests). Either way
the encoder is frozen: its features are computed once per view and the head trains in a minute on the CPU.
"""

from __future__ import annotations

import hashlib
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from agent_worker.nn.inputs import rgbd_tensor_array
from agent_worker.nn.goalnet import GoalNet, ViewFeatures, encode_views
from agent_worker.nn.smog import Encoder
from agent_worker.training.base import optimizer_step
from services import metrics
from services.nav_types import tan_half_fov

log = logging.getLogger(__name__)

STOP_RADIUS_M, STOP_YAW_DEG = 1.0, 30.0
NEAR_RADIUS_M, NEAR_BEARING_DEG = 3.0, 55.0


@dataclass
class PairLabels:
    """Per (view, goal) pair of one group: Euclidean distance (m), heading difference and bearing (rad), line of sight."""

    euclid: np.ndarray
    dyaw: np.ndarray
    bearing: np.ndarray
    los: np.ndarray


@dataclass
class ViewGroup:
    """Views of one house (or environment) and the labels of every (view, goal) pair in it."""

    name: str
    rgbd: np.ndarray | None  # (N, 4, H, W) float32 network input (None once encoded)
    rgb: np.ndarray | None  # (N, h, w, 3) uint8 original images, for the ORB comparison
    goal_index: np.ndarray  # (G,) view index of each goal
    labels: PairLabels  # (N, G) matrices


def labels_from_poses(poses: np.ndarray, goal_index: np.ndarray, los: np.ndarray | None = None) -> PairLabels:
    """poses (N, 3) x, y, yaw -> PairLabels against the goals; without ``los``, line of sight is unknown (False)."""
    xy, yaw = poses[:, :2].astype(np.float64), poses[:, 2].astype(np.float64)
    d = xy[goal_index][None] - xy[:, None]
    euclid = np.hypot(d[..., 0], d[..., 1])
    dyaw = np.angle(np.exp(1j * (yaw[goal_index][None] - yaw[:, None])))
    bearing = np.angle(np.exp(1j * (np.arctan2(d[..., 1], d[..., 0]) - yaw[:, None])))
    los_m = np.zeros_like(euclid, bool) if los is None else los.astype(bool)
    return PairLabels(euclid.astype(np.float32), dyaw.astype(np.float32), bearing.astype(np.float32), los_m)


def mirrored(g: ViewGroup) -> ViewGroup:
    """The group seen in a mirror: every image flipped left-right, bearings and heading differences negated.

    Flipping both views of a pair is the same pair in a mirrored house, so it doubles the training pairs."""
    lab = g.labels
    return ViewGroup(g.name + "~flip", np.ascontiguousarray(g.rgbd[..., ::-1]),
                     None if g.rgb is None else np.ascontiguousarray(g.rgb[:, :, ::-1]), g.goal_index,
                     PairLabels(lab.euclid, -lab.dyaw, -lab.bearing, lab.los))


def _load_labels(f: Path) -> tuple[np.ndarray, PairLabels]:
    with np.load(f) as z:
        return z["goal_index"].astype(np.int64), PairLabels(z["euclid"], z["dyaw"], z["bearing"], z["los"])


def _load_one(f: Path, image_size: tuple[int, int], keep_rgb: bool) -> ViewGroup:
    with np.load(f) as z:
        missing = {"rgb", "depth", "goal_index", "euclid", "dyaw", "bearing", "los"} - set(z.files)
        if missing:
            raise ValueError(f"{f}: not a goal-views file, it lacks {sorted(missing)}")
        rgb, depth = z["rgb"], z["depth"].astype(np.float32)
        rgbd = np.stack([rgbd_tensor_array(rgb[i], depth[i], image_size) for i in range(len(rgb))])
        labels = PairLabels(z["euclid"], z["dyaw"], z["bearing"], z["los"])
        return ViewGroup(f.stem, rgbd, rgb if keep_rgb else None, z["goal_index"].astype(np.int64), labels)


def lavn_floor_pose(location: Sequence[float], orientation: float) -> tuple[float, float, float]:
    """A LAVN node (habitat, y up: position [x, y, z], heading about +y, 0 = looking along -z) -> floor x, y, yaw."""
    return float(location[0]), -float(location[2]), float(orientation) + math.pi / 2


def groups_from_frames(rgbd: np.ndarray, poses: np.ndarray, env: Sequence[str], traj: Sequence[int],
                       geodesic: Any = None, goal_every: int = 8) -> list[ViewGroup]:
    """Demonstration frames as view groups, one per environment: every ``goal_every``-th frame is also a goal.

    Line of sight is not recorded in demonstrations: a pair counts as in sight where the sim side's geodesic
    between the two frames (``geodesic(k, l)``, same trajectory only) is within 10 % + 0.2 m of the straight line.
    """
    env_arr = np.asarray(env)
    groups = []
    for name in sorted(set(env)):
        idx = np.flatnonzero(env_arr == name)
        if len(idx) < 2:
            continue
        goal_index = np.arange(0, len(idx), goal_every, dtype=np.int64)
        labels = labels_from_poses(poses[idx], goal_index)
        if geodesic is not None:
            for c, gi in enumerate(goal_index):
                for v in range(len(idx)):
                    if traj[idx[v]] == traj[idx[gi]]:
                        g = geodesic(int(idx[v]), int(idx[gi]))
                        labels.los[v, c] = g is not None and g <= 1.1 * labels.euclid[v, c] + 0.2
        groups.append(ViewGroup(name, rgbd[idx], None, goal_index, labels))
    return groups


def encoder_key(encoder: Encoder, image_size: tuple[int, int]) -> str:
    """A short digest of the encoder's weights and the input size: what cached view features depend on."""
    h = hashlib.sha256(repr(tuple(image_size)).encode())
    for name, t in sorted(encoder.state_dict().items()):
        h.update(name.encode())
        h.update(t.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


def _cached_features(f: Path, name: str, key: str) -> tuple[Path, ViewFeatures | None]:
    """The cache file of one view file's features (``.features/`` beside it) and its content if still valid: the
    encoder and the view file (size, mtime) it was computed from must be the same."""
    st = f.stat()
    path = f.parent / ".features" / f"{name}.{key}.pt"
    if path.is_file():
        try:
            blob = torch.load(path, map_location="cpu", weights_only=True)
            if blob.get("source") == [st.st_size, st.st_mtime_ns]:
                return path, ViewFeatures(blob["emb"], blob["cells"], blob["pooled"], blob["depth"])
        except (OSError, RuntimeError, KeyError, AttributeError):
            pass  # unreadable or of another layout: computed again
    return path, None


def _save_features(path: Path, f: Path, vf: ViewFeatures) -> None:
    st = f.stat()
    path.parent.mkdir(exist_ok=True)
    tmp = path.with_suffix(".tmp")
    torch.save({"emb": vf.emb, "cells": vf.cells, "pooled": vf.pooled, "depth": vf.depth,
                "source": [st.st_size, st.st_mtime_ns]}, tmp)
    tmp.replace(path)


def encode_goal_views(folder: Path, encoder: Encoder, image_size: tuple[int, int], *, mirror: bool = False,
                      keep_rgb: bool = False, cache: bool = True) -> tuple[ViewFeatures, list[int], list[ViewGroup]]:
    """The `feudalnav goal-views` files of ``folder`` encoded one house at a time (and its mirror image), keeping only
    the features: the network inputs of every view at once would not fit in memory at the full size. With ``cache``
    the features are kept in ``folder/.features/`` per encoder, so a second head trained on the same views and
    encoder does not encode them again."""
    feats, offsets, groups, n = [], [], [], 0
    key = encoder_key(encoder, image_size) if cache else ""
    for f in sorted(Path(folder).glob("*.npz")):
        g: ViewGroup | None = None
        for flip in ([False, True] if mirror else [False]):
            name = f.stem + ("~flip" if flip else "")
            path, vf = _cached_features(f, name, key) if cache else (None, None)
            if vf is None or (keep_rgb and g is None):
                g = g or _load_one(f, image_size, keep_rgb)
            h = (mirrored(g) if flip else g) if g is not None else None
            if vf is None:
                vf, _ = group_features(encoder, [h])  # type: ignore[list-item]
                if path is not None:
                    _save_features(path, f, vf)
            if h is None:
                goal_index, labels = _load_labels(f)
                if flip:
                    labels = PairLabels(labels.euclid, -labels.dyaw, -labels.bearing, labels.los)
                h = ViewGroup(name, None, None, goal_index, labels)
            feats.append(vf)
            offsets.append(n)
            n += len(vf.emb)
            groups.append(ViewGroup(h.name, None, h.rgb, h.goal_index, h.labels))
    if not groups:
        raise FileNotFoundError(f"no goal views (*.npz) in {folder}: run `feudalnav goal-views --out {folder}`")
    return ViewFeatures.cat(feats), offsets, groups


def concat_pairs(parts: Sequence["PairSet"]) -> "PairSet":
    return PairSet(**{k: np.concatenate([getattr(p, k) for p in parts]) for k in PairSet.__dataclass_fields__})


@dataclass
class TrainingViews:
    """The encoded training views of all folders and their pairs; ``mined`` marks the pairs of mined folders."""

    feats: ViewFeatures
    pairs: "PairSet"
    mined: np.ndarray  # (pairs,) bool
    groups: int


def encode_training_views(folders: Sequence[Path], mined_folders: Sequence[Path], encoder: Encoder,
                          image_size: tuple[int, int], *, mirror: bool = False, mined_weight: float = 1.0,
                          stop_radius_m: float = STOP_RADIUS_M, stop_yaw_deg: float = STOP_YAW_DEG,
                          near_radius_m: float = NEAR_RADIUS_M) -> TrainingViews:
    """Every folder's views encoded and paired within its houses; the stop loss of the pairs of ``mined_folders``
    (`feudalnav goal-views --from-runs`: the agent's own states) is weighted by ``mined_weight``."""
    if not (math.isfinite(mined_weight) and mined_weight > 0):
        raise ValueError(f"mined_weight must be a positive number, got {mined_weight!r}")
    feats: list[ViewFeatures] = []
    pairs: list[PairSet] = []
    mined: list[np.ndarray] = []
    n = groups = 0
    for folder, is_mined in [(f, False) for f in folders] + [(f, True) for f in mined_folders]:
        vf, off, gs = encode_goal_views(folder, encoder, image_size, mirror=mirror)
        ps = make_pairs(gs, [o + n for o in off], stop_radius_m, stop_yaw_deg, near_radius_m)
        if is_mined and mined_weight != 1.0:
            ps = replace(ps, stop_w=(ps.stop_w * mined_weight).astype(np.float32))
        feats.append(vf)
        pairs.append(ps)
        mined.append(np.full(len(ps), is_mined))
        n += len(vf.emb)
        groups += len(gs)
    if not feats:
        raise ValueError("no training views: give at least one goal-views folder")
    return TrainingViews(ViewFeatures.cat(feats), concat_pairs(pairs), np.concatenate(mined), groups)


# ---- features -----------------------------------------------------------------------------------------------
@torch.no_grad()
def group_features(encoder: Encoder, groups: Sequence[ViewGroup], batch: int = 128) -> tuple[ViewFeatures, list[int]]:
    """Every view's features, concatenated over the groups, and each group's offset into them."""
    encoder.eval()
    parts, offsets, n = [], [], 0
    for g in groups:
        offsets.append(n)
        for s in range(0, len(g.rgbd), batch):
            parts.append(encode_views(encoder, torch.from_numpy(np.ascontiguousarray(g.rgbd[s : s + batch]))))
        n += len(g.rgbd)
    return ViewFeatures.cat(parts), offsets


def x_of_bearing(bearing: np.ndarray) -> np.ndarray:
    """Normalised image column of a point at ``bearing`` (rad, + = left) for a pinhole camera of HFOV_DEG."""
    return 0.5 - np.tan(np.clip(bearing, -1.5, 1.5)) / (2.0 * tan_half_fov())


@dataclass
class PairSet:
    cur: np.ndarray  # global view index of the current view
    goal: np.ndarray  # global view index of the goal view
    stop: np.ndarray  # 0/1
    stop_w: np.ndarray  # weight (0 on the ambiguous band around the boundary)
    near: np.ndarray
    near_w: np.ndarray
    x: np.ndarray
    x_w: np.ndarray
    euclid: np.ndarray
    dyaw_deg: np.ndarray

    def __len__(self) -> int:
        return len(self.cur)


def make_pairs(groups: Sequence[ViewGroup], offsets: Sequence[int], stop_radius_m: float = STOP_RADIUS_M,
               stop_yaw_deg: float = STOP_YAW_DEG, near_radius_m: float = NEAR_RADIUS_M) -> PairSet:
    """Every (view, goal) pair of each group with its targets. ``stop_radius_m`` and ``stop_yaw_deg`` are where the
    stop label ends (then 0.25 m and 15 deg that count for nothing, then negatives), ``near_radius_m`` where the near
    label ends (then 0.5 m that count for nothing); the judging classes (pair_classes) stay at 1 m and 30 deg."""
    cols: dict[str, list[np.ndarray]] = {k: [] for k in PairSet.__dataclass_fields__}
    for g, off in zip(groups, offsets):
        lab = g.labels
        n, k = lab.euclid.shape
        v_idx, g_idx = np.meshgrid(np.arange(n), np.arange(k), indexing="ij")
        keep = v_idx != g.goal_index[g_idx]
        e, dy, b, los = lab.euclid[keep], np.degrees(np.abs(lab.dyaw[keep])), lab.bearing[keep], lab.los[keep]
        ab = np.degrees(np.abs(b))
        stop = (e <= stop_radius_m) & (dy <= stop_yaw_deg)
        stop_amb = ~stop & (e <= stop_radius_m + 0.25) & (dy <= stop_yaw_deg + 15)
        near = los & (e <= near_radius_m) & (ab <= NEAR_BEARING_DEG)
        near_amb = ~near & los & (e <= near_radius_m + 0.5) & (ab <= NEAR_BEARING_DEG + 5)
        cols["cur"].append(off + v_idx[keep])
        cols["goal"].append(off + g.goal_index[g_idx[keep]])
        cols["stop"].append(stop.astype(np.float32))
        cols["stop_w"].append((~stop_amb).astype(np.float32))
        cols["near"].append(near.astype(np.float32))
        cols["near_w"].append((~near_amb).astype(np.float32))
        cols["x"].append(np.clip(x_of_bearing(b), 0.0, 1.0).astype(np.float32))
        cols["x_w"].append((los & (e >= 0.3) & (e <= 5.0) & (ab <= NEAR_BEARING_DEG)).astype(np.float32))
        cols["euclid"].append(e.astype(np.float32))
        cols["dyaw_deg"].append(dy.astype(np.float32))
    return PairSet(**{k: np.concatenate(v) if v else np.zeros(0) for k, v in cols.items()})


# ---- training -----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class GoalTrainConfig:
    epochs: int = 12
    batch: int = 512
    lr: float = 2e-3
    weight_decay: float = 1e-4
    hidden: int = 256
    seed: int = 0
    # weight of the hard negatives (1-2 m away facing the same way) in the stop loss; a higher weight separates them
    # better offline but lowered closed-loop success on val (weights/REPORT.md), so 1
    hard_weight: float = 1.0
    # where the stop label ends (success: within 1 m); a smaller radius makes the agent stop deeper inside
    stop_radius_m: float = STOP_RADIUS_M
    # the heading difference within which P(stop) is trained positive (success asks for none: the goal pose within 1 m)
    stop_yaw_deg: float = STOP_YAW_DEG
    # where P(near) is trained positive (the goal point in sight and in view within this distance); a sighting
    # places the goal point for homing, so a longer radius starts homing from farther away
    near_radius_m: float = NEAR_RADIUS_M
    pairing: str = "basic"  # agent_worker.nn.goalnet.PAIRINGS

    def __post_init__(self) -> None:
        if not (math.isfinite(self.stop_radius_m) and 0.1 <= self.stop_radius_m <= 3.0):
            raise ValueError(f"stop_radius_m must be within 0.1-3.0 m, got {self.stop_radius_m!r}")
        if not (math.isfinite(self.stop_yaw_deg) and 5.0 <= self.stop_yaw_deg <= 180.0):
            raise ValueError(f"stop_yaw_deg must be within 5-180 deg, got {self.stop_yaw_deg!r}")
        if not (math.isfinite(self.near_radius_m) and 1.0 <= self.near_radius_m <= 8.0):
            raise ValueError(f"near_radius_m must be within 1-8 m, got {self.near_radius_m!r}")


def _loss(net: GoalNet, feats: ViewFeatures, ps: PairSet, idx: np.ndarray, pos_weight: float) -> torch.Tensor:
    t = lambda a: torch.from_numpy(a[idx])  # noqa: E731
    out = net(feats.index(t(ps.cur)), feats.index(t(ps.goal)))
    pw = torch.tensor(pos_weight)
    stop = F.binary_cross_entropy_with_logits(out[:, 0], t(ps.stop), weight=t(ps.stop_w), pos_weight=pw)
    near = F.binary_cross_entropy_with_logits(out[:, 1], t(ps.near), weight=t(ps.near_w))
    xw = t(ps.x_w)
    x = (F.binary_cross_entropy_with_logits(out[:, 2], t(ps.x), reduction="none") * xw).sum() / xw.sum().clamp_min(1)
    loss = stop + near + 2.0 * x
    if out.shape[1] > 3:  # log range to the goal point, on the pairs that train x (in sight, 0.3-5 m, in view)
        log_e = torch.log(t(ps.euclid).clamp_min(0.1))
        loss = loss + (F.smooth_l1_loss(out[:, 3], log_e, reduction="none", beta=0.2) * xw).sum() / xw.sum().clamp_min(1)
    return loss


def stop_weights(pairs: PairSet, hard_weight: float) -> np.ndarray:
    """The stop loss's per-pair weights with the hard negatives' (pair_classes) multiplied by ``hard_weight``."""
    if not (math.isfinite(hard_weight) and hard_weight > 0):
        raise ValueError(f"hard_weight must be a positive number, got {hard_weight!r}")
    return (pairs.stop_w * np.where(pair_classes(pairs)["hard"], hard_weight, 1.0)).astype(np.float32)


def train_goalnet(feats: ViewFeatures, pairs: PairSet, config: GoalTrainConfig = GoalTrainConfig(),
                  progress: bool = False) -> tuple[GoalNet, list[float]]:
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    net = GoalNet(feats.emb.shape[1], feats.cells.shape[2], config.hidden, pairing=config.pairing)
    opt = torch.optim.AdamW(net.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    steps_per_epoch = max(1, len(pairs) // config.batch)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=config.lr, total_steps=config.epochs * steps_per_epoch,
                                                pct_start=0.15)
    if config.hard_weight != 1.0:
        pairs = replace(pairs, stop_w=stop_weights(pairs, config.hard_weight))
    n_pos = float(pairs.stop.sum())
    pos_weight = float(np.clip((len(pairs) - n_pos) / max(n_pos, 1.0) / 4.0, 1.0, 20.0))
    losses = []
    for epoch in range(config.epochs):
        net.train()
        order = rng.permutation(len(pairs))
        total = 0.0
        for s in range(steps_per_epoch):
            idx = order[s * config.batch : (s + 1) * config.batch]
            loss = _loss(net, feats, pairs, idx, pos_weight)
            total += optimizer_step(loss, opt, sched)
        losses.append(total / steps_per_epoch)
        if progress:
            log.info("goal matcher epoch %d: loss %.4f", epoch + 1, losses[-1])
    net.eval()
    return net, losses


@torch.no_grad()
def predict(net: GoalNet, feats: ViewFeatures, pairs: PairSet, batch: int = 4096) -> dict[str, np.ndarray]:
    net.eval()
    out: dict[str, list[np.ndarray]] = {"stop": [], "near": [], "x": [], "range": []}
    for s in range(0, len(pairs), batch):
        cur = feats.index(torch.from_numpy(pairs.cur[s : s + batch]))
        goal = feats.index(torch.from_numpy(pairs.goal[s : s + batch]))
        for name, v in zip(("stop", "near", "x", "range"), GoalNet.decode(net(cur, goal))):
            out[name].append(v.numpy())
    return {k: np.concatenate(v) if v else np.zeros(0) for k, v in out.items()}


# ---- judging ------------------------------------------------------------------------------------------------
def roc_auc(scores_pos: np.ndarray, scores_neg: np.ndarray) -> float:
    """services.metrics.roc_auc of positives against negatives (ties count one half; NaN when a class is empty)."""
    return metrics.roc_auc(np.concatenate([scores_pos, scores_neg]),
                           np.r_[np.ones(len(scores_pos), bool), np.zeros(len(scores_neg), bool)])


def pair_classes(pairs: PairSet) -> dict[str, np.ndarray]:
    """The issue's ROC classes: positives within 1 m and 30 deg; far negatives 1.5-6 m at any heading; hard
    negatives 1-2 m away facing the same way (within 30 deg)."""
    e, dy = pairs.euclid, pairs.dyaw_deg
    return {"pos": (e <= STOP_RADIUS_M) & (dy <= STOP_YAW_DEG),
            "far": (e >= 1.5) & (e <= 6.0),
            "hard": (e > 1.0) & (e <= 2.0) & (dy <= STOP_YAW_DEG)}


def auc_table(scores: dict[str, np.ndarray], pairs: PairSet) -> dict[str, dict[str, float]]:
    cls = pair_classes(pairs)
    out = {}
    for name, s in scores.items():
        out[name] = {"far": roc_auc(s[cls["pos"]], s[cls["far"]]), "hard": roc_auc(s[cls["pos"]], s[cls["hard"]])}
    return out


def orb_scores(groups: Sequence[ViewGroup], offsets: Sequence[int], pairs: PairSet, subset: np.ndarray,
               calibration_path: Path | None, match_side: int) -> np.ndarray:
    """ORB's calibrated confidence (agent_worker.perception.matching) on the pairs ``subset``: the paper-shaped baseline."""
    from agent_worker.perception.matching import Calibration, Matcher

    cal = Calibration.load(calibration_path) if calibration_path and calibration_path.is_file() else Calibration()
    m = Matcher(cal, max_side=match_side)
    images: list[np.ndarray] = []
    for g in groups:
        if g.rgb is None:
            raise ValueError(f"group {g.name}: ORB needs the original images (load with keep_rgb=True)")
        images.extend(list(g.rgb))
    feats: dict[int, Any] = {}

    def f(i: int) -> Any:
        if i not in feats:
            feats[i] = m.features(images[i])
        return feats[i]

    return np.array([m.match_features(f(int(pairs.cur[k])), f(int(pairs.goal[k]))).confidence for k in subset])


def balanced_subset(pairs: PairSet, per_class: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    idx = []
    for mask in pair_classes(pairs).values():
        cand = np.flatnonzero(mask)
        idx.append(rng.choice(cand, size=min(per_class, len(cand)), replace=False) if len(cand) else cand)
    return np.unique(np.concatenate(idx))


def judge(net: GoalNet, feats: ViewFeatures, pairs: PairSet, alpha_m: float) -> dict[str, Any]:
    pred = predict(net, feats, pairs)
    cos = (feats.emb[torch.from_numpy(pairs.cur)] * feats.emb[torch.from_numpy(pairs.goal)]).sum(1).numpy()
    aucs = auc_table({"learned": pred["stop"], "smog_cosine": cos}, pairs)
    near_auc = roc_auc(pred["near"][pairs.near > 0.5], pred["near"][(pairs.near < 0.5) & (pairs.near_w > 0)])
    xm = pairs.x_w > 0
    x_px = float(np.median(np.abs(pred["x"][xm] - pairs.x[xm])) * 120) if xm.any() else float("nan")
    # range: median relative error on the pairs that train x (NaN for a head without the output)
    range_rel = (float(np.median(np.abs(pred["range"][xm] - pairs.euclid[xm]) / np.maximum(pairs.euclid[xm], 0.1)))
                 if xm.any() else float("nan"))
    bins = []
    edges = [0, 0.5, 1.0, 1.5, 2.0, 3.0, 5.0, np.inf]
    same_way = pairs.dyaw_deg <= STOP_YAW_DEG
    for lo, hi in zip(edges[:-1], edges[1:]):
        m = same_way & (pairs.euclid >= lo) & (pairs.euclid < hi)
        s = pred["stop"][m]
        bins.append((f"{lo:g}-{hi:g}", int(m.sum()), float(s.mean()) if len(s) else float("nan"),
                     float((s >= alpha_m).mean()) if len(s) else float("nan")))
    return {"pred": pred, "cos": cos, "auc": aucs, "near_auc": near_auc, "x_median_px": x_px,
            "range_median_rel_error": range_rel, "bins": bins}

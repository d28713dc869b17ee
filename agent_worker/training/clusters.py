"""The paper's per-environment cluster builder: positives for contrastive training are same-cluster images.

Frames of all trajectories of one environment are visited in order. The first starts a cluster centre; each next
frame is keypoint-matched against the bank of centres and joins the most confident one if that confidence is
>= alpha_c (0.7), else it becomes a new centre. The centre the previous frame joined is tried first, and the
rest of the bank only if it fails: consecutive frames usually share a cluster, which makes the build about one
match per frame instead of one per centre. With ``descriptors`` (``thumbnail_descriptor`` of each frame), "the
rest of the bank" is only the ``shortlist`` centres most similar in thumbnail cosine: the build then costs
O(frames x shortlist) matches instead of O(frames x centres), which is what lets it run on ~10K frames.

alpha_c is applied to a confidence calibrated for the clustering question (``CLUSTER_RADIUS_M`` and
``CLUSTER_MAX_YAW_DEG``), not the 1 m / 45 deg one of goal matching: a cluster of the paper groups about 14
consecutive LAVN frames (315 frames and 23 clusters per trajectory), i.e. a few metres of walk.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from agent_worker.perception.matching import Features, Matcher

ALPHA_C = 0.7
CLUSTER_RADIUS_M = 2.0
CLUSTER_MAX_YAW_DEG = 60.0
CLUSTER_SHORTLIST = 4  # centres keypoint-matched per frame, besides the previous frame's
THUMB_SIZE = (24, 18)


def thumbnail_descriptor(rgb: np.ndarray) -> np.ndarray:
    """A cheap global descriptor: the grey image at 24x18, zero-mean, unit-norm (cosine = dot product)."""
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY) if rgb.ndim == 3 else rgb
    v = cv2.resize(grey, THUMB_SIZE, interpolation=cv2.INTER_AREA).astype(np.float32).ravel()
    v -= v.mean()
    n = float(np.linalg.norm(v))
    return v / n if n > 0 else v


@dataclass
class ClusterResult:
    labels: np.ndarray  # (N,) global cluster id per frame (ids unique across environments)
    centres: list[int]  # frame index (into the input order) of each cluster's centre
    env_of_cluster: list[str]
    per_trajectory: dict[str, int] = field(default_factory=dict)  # trajectory name -> distinct clusters

    @property
    def n_clusters(self) -> int:
        return len(self.centres)

    def summary(self) -> dict[str, float]:
        v = np.asarray(list(self.per_trajectory.values()) or [0])
        return {"clusters": float(self.n_clusters), "per_traj_mean": float(v.mean()),
                "per_traj_median": float(np.median(v))}


def build_clusters(
    features: Sequence[Features],
    envs: Sequence[str],
    trajectories: Sequence[str],
    matcher: Matcher,
    *,
    alpha_c: float = ALPHA_C,
    descriptors: np.ndarray | None = None,
    shortlist: int = 8,
    progress: Callable[[int], None] | None = None,
) -> ClusterResult:
    """``features[i]`` of frame i, with its environment and trajectory name; frames in trajectory order.

    ``descriptors`` (N, D) unit rows, optional: restrict the bank search to the ``shortlist`` most similar centres.
    """
    if not (len(features) == len(envs) == len(trajectories)):
        raise ValueError("features, envs and trajectories must have the same length")
    if descriptors is not None and len(descriptors) != len(features):
        raise ValueError(f"descriptors: {len(descriptors)} rows for {len(features)} frames")
    if shortlist < 1:
        raise ValueError(f"shortlist must be >= 1, got {shortlist}")
    labels = np.full(len(features), -1, dtype=np.int64)
    centres: list[int] = []
    env_of: list[str] = []
    bank: dict[str, list[int]] = {}  # env -> cluster ids
    last: dict[str, int] = {}  # trajectory -> cluster of its previous frame
    for i, f in enumerate(features):
        env, traj = envs[i], trajectories[i]
        ids = bank.setdefault(env, [])
        chosen = -1
        prev = last.get(traj)
        if prev is not None and matcher.match_features(f, features[centres[prev]]).confidence >= alpha_c:
            chosen = prev
        else:
            best, best_c = -1, -1.0
            candidates = [c for c in ids if c != prev]
            if descriptors is not None and len(candidates) > shortlist:
                sims = descriptors[[centres[c] for c in candidates]] @ descriptors[i]
                candidates = [candidates[j] for j in np.argsort(-sims, kind="stable")[:shortlist]]
            for c in candidates:
                conf = matcher.match_features(f, features[centres[c]]).confidence
                if conf > best_c:
                    best, best_c = c, conf
            if best >= 0 and best_c >= alpha_c:
                chosen = best
        if chosen < 0:
            chosen = len(centres)
            centres.append(i)
            env_of.append(env)
            ids.append(chosen)
        labels[i] = chosen
        last[traj] = chosen
        if progress is not None:
            progress(1)
    per_traj: dict[str, int] = {}
    trajs = np.asarray(trajectories)
    for t in dict.fromkeys(trajectories):
        per_traj[t] = int(len(np.unique(labels[trajs == t])))
    return ClusterResult(labels, centres, env_of, per_traj)

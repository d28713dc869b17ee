"""The paper's per-environment cluster builder: positives for contrastive training are same-cluster images.

Frames of all trajectories of one environment are visited in order. The first starts a cluster centre; each next
frame is keypoint-matched against the bank of centres and joins the most confident one if that confidence is
>= alpha_c (0.7), else it becomes a new centre. The centre the previous frame joined is tried first, and the
rest of the bank only if it fails: consecutive frames usually share a cluster, which makes the build about one
match per frame instead of one per centre.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from agent_worker.matching import Features, Matcher

ALPHA_C = 0.7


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
    progress: Callable[[int], None] | None = None,
) -> ClusterResult:
    """``features[i]`` of frame i, with its environment and trajectory name; frames in trajectory order."""
    if not (len(features) == len(envs) == len(trajectories)):
        raise ValueError("features, envs and trajectories must have the same length")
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
            for c in ids:
                if c == prev:
                    continue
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

"""Keypoint matching with OpenCV in place of SuperGlue, and the calibrated confidence used for alpha_c/k/m.

Pipeline: ORB keypoints (on a grey copy resized so that its longest side is ``max_side`` px, at most 2x up) -> brute-force Hamming kNN with
Lowe's ratio test -> RANSAC homography (OpenCV USAC_FAST: much faster than plain RANSAC at low inlier ratios, and
deterministic); its inliers are the matches.

Confidence: ``sigmoid(w0 + w1 * log1p(inliers) + w2 * inlier_ratio)`` where inlier_ratio = inliers / ratio-test
matches. Meaning: once calibrated (``fit_calibration`` on ``sample_calibration_pairs``), it estimates the probability that the two views show the same
place, i.e. were taken within ``radius_m`` metres and ``max_yaw_deg`` degrees of heading of each other in the
demonstrations. The default weights (before calibration) put 0.7 at about 45 inliers at a 0.6 ratio.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np

MIN_INLIERS = 8  # fewer RANSAC inliers than this is treated as no match at all


@dataclass(frozen=True)
class Calibration:
    w0: float = -8.0
    w1: float = 1.5
    w2: float = 5.0  # a strong ratio weight: unrelated views still reach 10-18 spurious inliers, at low ratios
    radius_m: float = 1.0
    max_yaw_deg: float = 45.0
    n_pairs: int = 0  # pairs used to fit; 0 = defaults, not fitted

    def confidence(self, inliers: int, ratio: float) -> float:
        if inliers < MIN_INLIERS:
            return 0.0
        z = self.w0 + self.w1 * math.log1p(inliers) + self.w2 * ratio
        return float(1.0 / (1.0 + math.exp(-z)))

    def save(self, path: Path) -> None:
        Path(path).write_text(json.dumps(asdict(self), indent=2))

    @classmethod
    def load(cls, path: Path) -> "Calibration":
        try:
            return cls(**json.loads(Path(path).read_text()))
        except (TypeError, json.JSONDecodeError) as err:
            raise ValueError(f"{path}: not a matcher calibration: {err}") from None


@dataclass(frozen=True)
class Features:
    """Keypoints (N, 2) in the original image's pixels, ORB descriptors (N, 32) uint8, the image size (W, H)."""

    keypoints: np.ndarray
    descriptors: np.ndarray | None
    image_size: tuple[int, int]


@dataclass(frozen=True)
class MatchResult:
    confidence: float  # in [0, 1]; see the module docstring
    keypoints_a: np.ndarray  # (M, 2) matched points in image a, original pixels
    keypoints_b: np.ndarray  # (M, 2) the corresponding points in image b
    inliers: np.ndarray  # (M,) bool, RANSAC inliers
    matched_area_fraction: float  # convex hull of the inliers in a / area of a
    n_inliers: int = 0
    inlier_ratio: float = 0.0

    def mean_inlier_a(self) -> tuple[float, float] | None:
        if self.n_inliers == 0:
            return None
        p = self.keypoints_a[self.inliers].mean(axis=0)
        return float(p[0]), float(p[1])


@dataclass
class Matcher:
    calibration: Calibration = field(default_factory=Calibration)
    max_side: int = 320  # images are resized so that their longest side is this (at most 2x up)
    n_features: int = 1000
    ratio: float = 0.8

    def __post_init__(self) -> None:
        # on the simulator's small frames, 2x upsampling, 8 pyramid levels and 15 px patches give far more inliers
        # between views one step apart than 500 features, 4 levels, no upsampling, and no more between unrelated
        # views (agent README, "Matcher confidence")
        self._orb = cv2.ORB_create(nfeatures=self.n_features, scaleFactor=1.2, nlevels=8,
                                   edgeThreshold=15, patchSize=15, fastThreshold=7)
        self._bf = cv2.BFMatcher(cv2.NORM_HAMMING)

    def features(self, rgb: np.ndarray) -> Features:
        h, w = rgb.shape[:2]
        grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY) if rgb.ndim == 3 else rgb
        scale = min(2.0, self.max_side / max(h, w))
        if scale != 1.0:
            interp = cv2.INTER_AREA if scale < 1.0 else cv2.INTER_LINEAR
            grey = cv2.resize(grey, (round(w * scale), round(h * scale)), interpolation=interp)
        kps, desc = self._orb.detectAndCompute(grey, None)
        pts = np.asarray([k.pt for k in kps], dtype=np.float32).reshape(-1, 2) / scale
        return Features(pts, desc, (w, h))

    def match_features(self, fa: Features, fb: Features) -> MatchResult:
        empty = np.zeros((0, 2), np.float32)
        none = MatchResult(0.0, empty, empty, np.zeros(0, bool), 0.0)
        if fa.descriptors is None or fb.descriptors is None or len(fa.keypoints) < 2 or len(fb.keypoints) < 2:
            return none
        pairs = self._bf.knnMatch(fa.descriptors, fb.descriptors, k=2)
        good = [p[0] for p in pairs if len(p) == 2 and p[0].distance < self.ratio * p[1].distance]
        if len(good) < MIN_INLIERS:  # cannot reach MIN_INLIERS: skip RANSAC
            return none
        pa = fa.keypoints[[m.queryIdx for m in good]]
        pb = fb.keypoints[[m.trainIdx for m in good]]
        hom, mask = cv2.findHomography(pa, pb, cv2.USAC_FAST, ransacReprojThreshold=0.02 * max(fa.image_size))
        inl = np.zeros(len(good), bool) if mask is None else mask.ravel().astype(bool)
        if hom is None or not _plausible(hom, pa[inl], pb[inl]):
            inl[:] = False
        n = int(inl.sum())
        ratio = n / len(good)
        area = 0.0
        if n >= 3:
            hull = cv2.convexHull(pa[inl].astype(np.float32))
            area = float(cv2.contourArea(hull)) / float(fa.image_size[0] * fa.image_size[1])
        return MatchResult(self.calibration.confidence(n, ratio), pa, pb, inl, min(1.0, area), n, ratio)

    def match(self, img_a: np.ndarray, img_b: np.ndarray) -> MatchResult:
        return self.match_features(self.features(img_a), self.features(img_b))


def _plausible(hom: np.ndarray, pa: np.ndarray, pb: np.ndarray) -> bool:
    """Reject degenerate fits: a collapsing or exploding map, or inliers piled on a few points (seen on noise)."""
    det = float(np.linalg.det(hom[:2, :2]))
    if not 1 / 8 <= det <= 8:
        return False
    return min(len(np.unique(pa.round(), axis=0)), len(np.unique(pb.round(), axis=0))) >= MIN_INLIERS


@dataclass(frozen=True)
class CalibrationReport:
    calibration: Calibration
    # rows: (distance bin upper edge m, pairs, mean confidence, fraction >= 0.7)
    table: list[dict[str, float]]
    positive_rate: float


def _yaw_diff_deg(a: float, b: float) -> float:
    d = (a - b + math.pi) % (2 * math.pi) - math.pi
    return abs(math.degrees(d))


@dataclass(frozen=True)
class CalibrationPairs:
    """Matched frame pairs with their ground truth, sampled once and fitted for any notion of "same place"."""

    n_inliers: np.ndarray  # (P,) int
    inlier_ratio: np.ndarray  # (P,) float
    dist_m: np.ndarray  # (P,) true distance between the two views
    yaw_diff_deg: np.ndarray  # (P,) absolute heading difference


def sample_calibration_pairs(
    features: Sequence[Features],
    locations: np.ndarray,
    yaws: np.ndarray,
    groups: Sequence[int],
    matcher: Matcher,
    *,
    n_pairs: int = 2000,
    seed: int = 0,
) -> CalibrationPairs:
    """Pairs are sampled half near in time (where positives are) and half uniformly, within a group (a trajectory
    or environment: locations of different houses are not comparable)."""
    rng = np.random.default_rng(seed)
    groups_arr = np.asarray(groups)
    by_group: dict[int, np.ndarray] = {g: np.flatnonzero(groups_arr == g) for g in np.unique(groups_arr)}
    usable = [g for g, idx in by_group.items() if len(idx) >= 2]
    if not usable:
        raise ValueError("calibration needs at least one group with two frames")
    rows = []
    for k in range(n_pairs):
        idx = by_group[usable[int(rng.integers(len(usable)))]]
        i = int(rng.integers(len(idx)))
        if k % 2 == 0:
            j = int(np.clip(i + rng.integers(-12, 13), 0, len(idx) - 1))
        else:
            j = int(rng.integers(len(idx)))
        if i == j:
            continue
        a, b = int(idx[i]), int(idx[j])
        m = matcher.match_features(features[a], features[b])
        rows.append((m.n_inliers, m.inlier_ratio, float(np.linalg.norm(locations[a] - locations[b])),
                     _yaw_diff_deg(float(yaws[a]), float(yaws[b]))))
    arr = np.asarray(rows, dtype=np.float64).reshape(-1, 4)
    return CalibrationPairs(arr[:, 0].astype(np.int64), arr[:, 1], arr[:, 2], arr[:, 3])


def fit_calibration(pairs: CalibrationPairs, *, radius_m: float = 1.0, max_yaw_deg: float = 45.0) -> CalibrationReport:
    """Fit the logistic weights so that confidence ~ P(views within radius_m and max_yaw_deg of each other)."""
    from sklearn.linear_model import LogisticRegression

    ok = pairs.n_inliers >= MIN_INLIERS
    x = np.stack([np.where(ok, np.log1p(pairs.n_inliers), 0.0), np.where(ok, pairs.inlier_ratio, 0.0)], axis=1)
    y = ((pairs.dist_m <= radius_m) & (pairs.yaw_diff_deg <= max_yaw_deg)).astype(int)
    if len(y) == 0 or y.min() == y.max():
        kind = "no" if len(y) == 0 else ("all positive" if y[0] else "all negative")
        raise ValueError(f"calibration pairs: {kind} pairs within {radius_m} m / {max_yaw_deg} deg: need both kinds")
    lr = LogisticRegression(C=10.0).fit(x, y)
    if lr.coef_[0, 0] <= 0 or lr.coef_[0, 1] < 0:
        # confidence must grow with evidence; anything else means the labels do not follow the matches
        raise ValueError(f"degenerate calibration fit (weights {lr.coef_[0].tolist()}): keeping the defaults")
    cal = Calibration(float(lr.intercept_[0]), float(lr.coef_[0, 0]), float(lr.coef_[0, 1]),
                      radius_m, max_yaw_deg, len(y))
    conf = np.asarray([cal.confidence(int(n), float(r)) for n, r in zip(pairs.n_inliers, pairs.inlier_ratio)])
    table = []
    edges = [0.25, 0.5, 1.0, 1.5, 2.0, 3.0, 5.0, float("inf")]
    lo = 0.0
    for hi in edges:
        sel = (pairs.dist_m > lo) & (pairs.dist_m <= hi) if lo > 0 else (pairs.dist_m <= hi)
        if sel.any():
            table.append({"dist_lo": lo, "dist_hi": hi, "pairs": int(sel.sum()),
                          "mean_conf": float(conf[sel].mean()), "frac_ge_0.7": float((conf[sel] >= 0.7).mean())})
        lo = hi
    return CalibrationReport(cal, table, float(y.mean()))

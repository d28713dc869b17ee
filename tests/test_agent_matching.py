import numpy as np
import pytest

from agent_worker.training.clusters import build_clusters, thumbnail_descriptor
from agent_worker.data.lavn import read_demonstrations
from agent_worker.perception.matching import Calibration, CalibrationPairs, Matcher, fit_calibration, sample_calibration_pairs
from agent_worker.data.synthetic_lavn import SyntheticSpec, write_synthetic_lavn


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    root = tmp_path_factory.mktemp("lavn")
    write_synthetic_lavn(root, SyntheticSpec(n_envs=2, trajs_per_env=2, frames_per_traj=30, seed=1))
    return read_demonstrations(root)


def test_identical_high_unrelated_low(demos):
    m = Matcher()
    a = demos[0].frames[0].load_rgb()
    other_env = next(t for t in demos if t.env_name != demos[0].env_name)
    same = m.match(a, a)
    unrelated = m.match(a, other_env.frames[0].load_rgb())
    noise = m.match(a, np.random.default_rng(0).integers(0, 256, a.shape, dtype=np.uint8))
    assert same.confidence > 0.9 and same.n_inliers >= 50
    assert unrelated.confidence < 0.2 and noise.confidence < 0.2
    for r in (same, unrelated, noise):
        assert 0.0 <= r.confidence <= 1.0 and 0.0 <= r.matched_area_fraction <= 1.0
        assert len(r.keypoints_a) == len(r.keypoints_b) == len(r.inliers)
    assert same.mean_inlier_a() is not None
    flat = np.full_like(a, 128)
    assert m.match(flat, flat).confidence == 0.0  # no keypoints at all


def test_confidence_is_monotone_and_bounded():
    cal = Calibration()
    values = [cal.confidence(n, 0.6) for n in range(0, 400, 10)]
    assert all(0.0 <= v <= 1.0 for v in values)
    assert values == sorted(values)
    assert cal.confidence(45, 0.6) == pytest.approx(0.7, abs=0.05)  # the documented default operating point


def test_calibration_confidence_falls_with_distance(demos, tmp_path):
    m = Matcher(max_side=160)
    frames = [(ti, f) for ti, t in enumerate(demos) for f in t.frames]
    feats = [m.features(f.load_rgb()) for _, f in frames]
    locs = np.asarray([f.location for _, f in frames])
    yaws = np.asarray([f.yaw for _, f in frames])
    rep = fit_calibration(sample_calibration_pairs(feats, locs, yaws, [ti for ti, _ in frames], m, n_pairs=300))
    assert rep.calibration.n_pairs > 200 and 0 < rep.positive_rate < 1
    def pooled(rows):
        return sum(r["mean_conf"] * r["pairs"] for r in rows) / sum(r["pairs"] for r in rows)

    near = [r for r in rep.table if r["dist_hi"] <= 1.0]
    far = [r for r in rep.table if r["dist_lo"] >= 2.0]
    assert near and far and pooled(near) > 1.5 * pooled(far)
    rep.calibration.save(tmp_path / "cal.json")
    assert Calibration.load(tmp_path / "cal.json") == rep.calibration


def test_clusters_per_environment(demos):
    m = Matcher(max_side=160)
    frames = [(t, f) for t in demos for f in t.frames]
    feats = [m.features(f.load_rgb()) for _, f in frames]
    res = build_clusters(feats, [t.env_name for t, _ in frames], [t.name for t, _ in frames], m)
    assert res.labels.shape == (len(frames),) and res.labels.min() == 0
    assert res.labels[0] == 0 and res.centres[0] == 0  # the first image starts the first centre
    # a cluster never spans two environments, and every centre belongs to its own cluster
    for c, centre in enumerate(res.centres):
        assert res.labels[centre] == c
        members = np.flatnonzero(res.labels == c)
        assert {frames[k][0].env_name for k in members} == {res.env_of_cluster[c]}
    assert 1 < res.n_clusters < len(frames)  # consecutive views group together, distant ones do not
    assert set(res.per_trajectory) == {t.name for t in demos}
    assert all(1 <= v <= 30 for v in res.per_trajectory.values())


def test_cluster_threshold_extremes(demos):
    m = Matcher(max_side=160)
    t = demos[0]
    feats = [m.features(f.load_rgb()) for f in t.frames]
    envs, names = [t.env_name] * len(feats), [t.name] * len(feats)
    assert build_clusters(feats, envs, names, m, alpha_c=1.01).n_clusters == len(feats)
    assert build_clusters(feats, envs, names, m, alpha_c=0.0).n_clusters == 1


class CountingMatcher(Matcher):
    calls = 0

    def match_features(self, fa, fb):
        CountingMatcher.calls += 1
        return super().match_features(fa, fb)


def test_shortlist_bounds_matches_per_frame(demos):
    m = CountingMatcher(max_side=160)
    frames = [(t, f) for t in demos for f in t.frames]
    imgs = [f.load_rgb() for _, f in frames]
    feats = [m.features(x) for x in imgs]
    desc = np.stack([thumbnail_descriptor(x) for x in imgs])
    assert np.allclose(np.linalg.norm(desc, axis=1), 1.0)
    envs, names = [t.env_name for t, _ in frames], [t.name for t, _ in frames]
    CountingMatcher.calls = 0
    # alpha_c above 1: every frame fails and becomes a centre, the worst case for the bank search
    res = build_clusters(feats, envs, names, m, alpha_c=1.01, descriptors=desc, shortlist=2)
    assert res.n_clusters == len(frames)
    assert CountingMatcher.calls <= 3 * len(frames)  # the previous frame's centre + 2 shortlisted
    CountingMatcher.calls = 0
    build_clusters(feats, envs, names, m, alpha_c=1.01)
    assert CountingMatcher.calls > 3 * len(frames)  # without descriptors the whole bank is searched
    with pytest.raises(ValueError, match="descriptors"):
        build_clusters(feats, envs, names, m, descriptors=desc[:3])
    with pytest.raises(ValueError, match="shortlist"):
        build_clusters(feats, envs, names, m, descriptors=desc, shortlist=0)


def test_fit_calibration_radius_changes_the_question():
    rng = np.random.default_rng(0)
    dist = rng.uniform(0, 6, 2000)
    ratio = np.clip(0.9 - 0.15 * dist + rng.normal(0, 0.05, dist.size), 0, 1)  # evidence fades with distance
    inliers = (10 + 90 * ratio + rng.normal(0, 5, dist.size)).round().clip(0).astype(int)
    pairs = CalibrationPairs(inliers, ratio, dist, np.zeros(dist.size))
    tight = fit_calibration(pairs, radius_m=1.0).calibration
    loose = fit_calibration(pairs, radius_m=3.0).calibration
    assert tight.radius_m == 1.0 and loose.radius_m == 3.0 and tight.n_pairs == 2000
    # the same match is more likely to be "within 3 m" than "within 1 m"
    assert loose.confidence(60, 0.5) > tight.confidence(60, 0.5)
    with pytest.raises(ValueError, match="within 100.0 m"):
        fit_calibration(pairs, radius_m=100.0)

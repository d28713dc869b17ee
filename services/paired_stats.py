"""Paired comparisons of two evaluations on the same episodes: the difference of their averages with a 95 %
interval from a paired bootstrap over episodes.

The tables average a metric over cells (a curvature's three difficulty cells, or Table 3's difficulties), each
cell the mean of its episodes. The difference of two rows is then the mean over cells of each cell's mean
per-episode difference, and the bootstrap resamples episodes within each cell (stratified), keeping each episode's
two outcomes together: what the rows share (the episode's hardness) cancels, so the interval is much narrower than
two independent intervals would say.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

DEFAULT_RESAMPLES = 10_000


@dataclass(frozen=True)
class PairedDifference:
    """b - a, averaged over the strata; `low`/`high`: the percentile interval; `better`/`worse`: episodes where b's
    value is above / below a's."""

    difference: float
    low: float
    high: float
    episodes: int
    better: int
    worse: int

    def verdict(self, expected_sign: int) -> str:
        """'holds' when the interval excludes 0 on the side of `expected_sign` (+1: b above a), 'reversed' when it
        excludes 0 on the other side, 'cannot tell' when it holds 0. Expected sign 0 (no difference expected):
        'holds' when the interval holds 0, else 'differs'."""
        if expected_sign not in (-1, 0, 1):
            raise ValueError(f"expected_sign must be -1, 0 or +1, not {expected_sign}")
        if expected_sign == 0:
            return "holds" if self.low <= 0 <= self.high else "differs"
        if self.low > 0 or self.high < 0:
            return "holds" if (self.low > 0) == (expected_sign > 0) else "reversed"
        return "cannot tell"


def paired_bootstrap(strata: Mapping[str, Sequence[tuple[float, float]]], resamples: int = DEFAULT_RESAMPLES,
                     level: float = 0.95, seed: int = 0) -> PairedDifference:
    """The difference b - a of the mean over strata of each stratum's mean, with its paired, stratified percentile
    bootstrap interval. `strata` maps a stratum (a cell) to its episodes' (a, b) values; empty strata are left out.
    Raises ValueError when no stratum has an episode, or for a level outside (0, 1) or fewer than 100 resamples."""
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), not {level}")
    if resamples < 100:
        raise ValueError(f"resamples must be at least 100, not {resamples}")
    diffs = [np.asarray([b - a for a, b in pairs], dtype=np.float64) for pairs in strata.values() if len(pairs)]
    if not diffs:
        raise ValueError("no paired episodes to compare")
    if any(not np.all(np.isfinite(d)) for d in diffs):
        raise ValueError("paired values must be finite numbers")
    rng = np.random.default_rng(seed)
    boot = np.zeros(resamples)
    for d in diffs:  # each stratum resampled on its own, with replacement, at its own size
        boot += d[rng.integers(0, d.size, size=(resamples, d.size))].mean(axis=1)
    boot /= len(diffs)
    tail = (1.0 - level) / 2.0
    low, high = np.quantile(boot, [tail, 1.0 - tail])
    every = np.concatenate(diffs)
    return PairedDifference(difference=float(np.mean([d.mean() for d in diffs])), low=float(low), high=float(high),
                            episodes=int(every.size), better=int((every > 0).sum()), worse=int((every < 0).sum()))


def pair_by_key(a: Mapping[str, tuple[str, float]], b: Mapping[str, tuple[str, float]]) -> dict[str, list[tuple[float, float]]]:
    """Two evaluations' per-episode (stratum, value) joined on the episode key, by stratum; only the episodes both
    have. Raises ValueError when an episode is in different strata in the two."""
    out: dict[str, list[tuple[float, float]]] = {}
    for key in sorted(a.keys() & b.keys()):
        (sa, va), (sb, vb) = a[key], b[key]
        if sa != sb:
            raise ValueError(f"episode {key!r} is in stratum {sa!r} in one evaluation and {sb!r} in the other")
        out.setdefault(sa, []).append((float(va), float(vb)))
    return out
